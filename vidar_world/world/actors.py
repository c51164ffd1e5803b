"""Moving cars: scripted lane-following motion, a fixed function of time, independent of the ego.

Car m drives its own random route. Its wished speed varies slowly,
`v_m (1 + 0.3 sin(w_m t + phi_m))`; the cars follow each other (a car slows for
one ahead in its corridor, the lower index goes first when two block each
other), simulated once per town at 5 Hz over the whole horizon and stored as a
table of arc lengths `s_m(t)`. The ego never enters that simulation: nothing it
does can change where a car is at time t, which makes counterfactual futures well defined.
"""
from __future__ import annotations

import numpy as np

from vidar_world.world.routes import random_route
from vidar_world.world.town import CAR_LENGTH, CAR_PALETTE, CAR_WIDTH, Town, car_mesh


class MovingCars:
    def __init__(self, town: Town, seed: int, horizon: float):
        """`horizon`: the latest time (s) a car must still be on its route."""
        n = town.cfg.moving_cars
        rng = np.random.default_rng([int(seed), 7002])
        self.speed = rng.uniform(4.0, 11.0, n)
        self.omega = rng.uniform(0.1, 0.4, n)
        self.phase = rng.uniform(0, 2 * np.pi, n)
        self.color = CAR_PALETTE[rng.integers(len(CAR_PALETTE), size=n)] if n else np.zeros((0, 3))
        self.horizon = float(horizon)
        self.routes = [random_route(town, rng, 1.3 * self.speed[m] * horizon + 50.0, turn_probs=(0.3, 0.4, 0.3)) for m in range(n)]
        # Resample every route at a uniform 0.25 m so all cars are looked up in one vectorised gather.
        self.step = 0.25
        K = max([int(np.ceil(r.length / self.step)) + 1 for r in self.routes], default=1)
        self.table = np.zeros((n, K, 2))
        self.table_len = np.zeros(n, np.int64)
        for m, r in enumerate(self.routes):
            ss = np.arange(0.0, r.length, self.step)
            xy, _ = r.at(ss)
            self.table[m, : len(ss)] = xy
            self.table[m, len(ss) :] = xy[-1]  # park at the route's end (never reached within the horizon)
            self.table_len[m] = len(ss)
        self.s_table = self._simulate()

    SIM_DT = 0.2

    def _lookup(self, s: np.ndarray) -> np.ndarray:
        """Arc lengths `[M]` -> (x, y, yaw) `[M, 3]` from the uniform route tables."""
        u = np.clip(s / self.step, 0.0, self.table_len - 1.0)
        i0 = np.minimum(np.floor(u).astype(np.int64), self.table_len - 1)
        f = (u - i0)[:, None]
        rows = np.arange(len(self))
        get = lambda i: self.table[rows, np.clip(i, 0, self.table.shape[1] - 1)]
        xy = get(i0) * (1 - f) + get(i0 + 1) * f
        # heading from a +-1 m chord: smooth through the turn curves
        ahead, behind = get(i0 + 4), get(i0 - 4)
        yaw = np.arctan2(ahead[:, 1] - behind[:, 1], ahead[:, 0] - behind[:, 0])
        return np.concatenate([xy, yaw[:, None]], 1)

    def _simulate(self) -> np.ndarray:
        """Car-following simulation of all cars together -> arc lengths `[T, M]` at `SIM_DT` steps from t = 0."""
        n = len(self)
        steps = int(np.ceil(self.horizon / self.SIM_DT)) + 2
        s_tab = np.zeros((steps, n))
        if n == 0:
            return s_tab
        s = np.zeros(n)
        v = self.speed.copy()
        lower = np.tril(np.ones((n, n), bool), -1)  # [m, k]: k < m
        for k in range(1, steps):
            t = (k - 1) * self.SIM_DT
            p = self._lookup(s)
            c, sn = np.cos(p[:, 2]), np.sin(p[:, 2])
            rel = p[None, :, :2] - p[:, None, :2]  # [m, k, 2]: car k seen from car m
            fx = rel[..., 0] * c[:, None] + rel[..., 1] * sn[:, None]
            fy = -rel[..., 0] * sn[:, None] + rel[..., 1] * c[:, None]
            ahead = (fx > 0.5) & (fx < 25.0) & (np.abs(fy) < 1.7)
            np.fill_diagonal(ahead, False)
            # two cars blocking each other (crossing at an intersection): the lower index goes first
            mutual = ahead & ahead.T
            ahead &= ~(mutual & ~lower)
            gap = np.where(ahead, fx, np.inf).min(axis=1) - CAR_LENGTH
            wish = self.speed * (1.0 + 0.3 * np.sin(self.omega * t + self.phase))
            v = np.minimum(np.minimum(wish, v + 2.0 * self.SIM_DT), np.maximum(0.0, (gap - 2.0) / 1.2))
            s = s + v * self.SIM_DT
            s_tab[k] = s
        return s_tab

    def __len__(self) -> int:
        return len(self.routes)

    def poses(self, time: float) -> np.ndarray:
        """`[M, 3]` (x, y, yaw) of every moving car at `time` seconds.

        The simulation covers [0, horizon] (horizon = time_span + 60 s for a SynthTown); outside it
        the cars stand at their first / last simulated position.
        """
        if not len(self):
            return np.zeros((0, 3))
        # linear interpolation of the simulated arc lengths; before 0 / after the horizon: clamped
        u = float(np.clip(time / self.SIM_DT, 0.0, len(self.s_table) - 1.0))
        k = min(int(np.floor(u)), len(self.s_table) - 2)
        f = u - k
        s = self.s_table[k] * (1 - f) + self.s_table[k + 1] * f
        return self._lookup(s)

    def mesh(self, time: float, near=None, radius: float = np.inf):
        """Triangles of the cars at `time` (optionally only those within `radius` of `near` [2]).

        Returns (vertices [V, 3], faces [F, 3], face colours [F, 3]); empty arrays when no car qualifies.
        """
        p = self.poses(time)
        if near is not None and len(p):
            p_sel = np.linalg.norm(p[:, :2] - np.asarray(near)[:2], axis=1) < radius
        else:
            p_sel = np.ones(len(p), bool)
        vs, fs, cs = [], [], []
        n = 0
        for m in np.flatnonzero(p_sel):
            v, f = car_mesh(*p[m])
            vs.append(v)
            fs.append(f + n)
            cs.append(np.tile(self.color[m], (len(f), 1)))
            n += len(v)
        if not vs:
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32)
        return np.concatenate(vs), np.concatenate(fs), np.concatenate(cs).astype(np.float32)

    def footprints(self, time: float):
        """Collision rectangles at `time`: centre [M, 2], half extents [M, 2], yaw [M]."""
        p = self.poses(time)
        return p[:, :2], np.tile([CAR_LENGTH / 2, CAR_WIDTH / 2], (len(p), 1)), p[:, 2]

"""Moving cars: scripted lane-following motion, a closed-form function of time, independent of the ego.

Car m drives its own random route at arc length
`s_m(t) = v_m * t + a_m * sin(w_m * t + phi_m)` (with `a_m * w_m < v_m`, so it never
reverses). Nothing the ego does can change where a car is at time t, which is
what makes counterfactual futures well defined.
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
        self.amp = rng.uniform(0.0, 4.0, n)
        self.omega = rng.uniform(0.1, 0.4, n)
        self.amp = np.minimum(self.amp, 0.8 * self.speed / self.omega)
        self.phase = rng.uniform(0, 2 * np.pi, n)
        self.color = CAR_PALETTE[rng.integers(len(CAR_PALETTE), size=n)] if n else np.zeros((0, 3))
        self.routes = [random_route(town, rng, self.speed[m] * horizon + 50.0, turn_probs=(0.3, 0.4, 0.3)) for m in range(n)]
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

    def __len__(self) -> int:
        return len(self.routes)

    def poses(self, time: float) -> np.ndarray:
        """`[M, 3]` (x, y, yaw) of every moving car at `time` seconds."""
        if not len(self):
            return np.zeros((0, 3))
        s = self.speed * time + self.amp * (np.sin(self.omega * time + self.phase) - np.sin(self.phase))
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

"""Lane-level routes on the town's road graph: dense polylines that ego and moving cars follow.

A route is a sequence of intersections; on each road segment the vehicle keeps
a lane (right-hand traffic, offset to the right of the driving direction),
optionally changing lanes on the straight part, and crosses intersections on a
quadratic Bezier curve from the incoming to the outgoing lane.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vidar_world.world.town import Town

LEFT, STRAIGHT, RIGHT = "left", "straight", "right"
ROUTE_TABLE_STEP = 0.25  # metres


@dataclass
class Route:
    points: np.ndarray  # [K, 2] polyline, about 0.5 m spacing
    s: np.ndarray  # [K] cumulative arc length, s[0] = 0
    turns: list  # [(s_at_intersection_entry, "left"|"straight"|"right")]

    def __post_init__(self):
        # Uniform 0.25 m tables of position and unit tangent (from a +-0.75 m chord): `at` becomes a
        # gather + lerp, cheap enough for the 20 Hz ego controller.
        ss = np.arange(0.0, self.s[-1] + 1e-9, ROUTE_TABLE_STEP)
        xy = np.stack([np.interp(ss, self.s, self.points[:, 0]), np.interp(ss, self.s, self.points[:, 1])], -1)
        a = np.stack([np.interp(ss + 0.75, self.s, self.points[:, 0]), np.interp(ss + 0.75, self.s, self.points[:, 1])], -1)
        b = np.stack([np.interp(ss - 0.75, self.s, self.points[:, 0]), np.interp(ss - 0.75, self.s, self.points[:, 1])], -1)
        tan = a - b
        self._xy = xy
        self._tan = tan / np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Arc length `[...]` -> (xy `[..., 2]`, yaw `[...]`); clamped to the route's ends."""
        u = np.clip(np.asarray(s, np.float64) / ROUTE_TABLE_STEP, 0.0, len(self._xy) - 1.0)
        i0 = np.minimum(u.astype(np.int64), len(self._xy) - 2) if len(self._xy) > 1 else np.zeros_like(u, np.int64)
        f = (u - i0)[..., None]
        i1 = np.minimum(i0 + 1, len(self._xy) - 1)
        xy = self._xy[i0] * (1 - f) + self._xy[i1] * f
        tg = self._tan[i0] * (1 - f) + self._tan[i1] * f
        return xy, np.arctan2(tg[..., 1], tg[..., 0])

    def curvature(self, s0: float, s1: float) -> float:
        """Largest |curvature| (1/m) on [s0, s1], from heading changes over 2 m."""
        ss = np.arange(s0, max(s1, s0 + 2.0), 1.0)
        _, yaw = self.at(ss)
        if len(yaw) < 3:
            return 0.0
        dyaw = np.abs(np.angle(np.exp(1j * (yaw[2:] - yaw[:-2]))))
        return float(dyaw.max() / 2.0)


def turn_kind(d_in: np.ndarray, d_out: np.ndarray) -> str:
    cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
    return LEFT if cross > 0.5 else RIGHT if cross < -0.5 else STRAIGHT


def _right(d: np.ndarray) -> np.ndarray:
    return np.array([d[1], -d[0]])


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def random_route(
    town: Town,
    rng: np.random.Generator,
    length: float,
    turn_probs=(0.4, 0.2, 0.4),
    lane_change_prob: float = 0.0,
    start_frac: float | None = None,
    start_gap: float | None = None,
    first_lane_change: float | None = None,
) -> Route:
    """A random route of at least `length` metres, starting on a random lane of a random segment.

    `turn_probs` = (left, straight, right) weights at each intersection, renormalised over the exits
    that exist (no U-turns). `start_frac` in [0, 1) places the start along the first straight part;
    `start_gap` instead starts that many metres before the first intersection's turn entry.
    `first_lane_change`: begin a lane change this many metres after the start (first segment only).
    """
    G, lanes = town.grid, town.cfg.lanes
    e = town.half_width + 1.0  # turns start a metre before the crossing road's curb line
    a = (int(rng.integers(G)), int(rng.integers(G)))
    nb = town.neighbours(a)
    b = nb[int(rng.integers(len(nb)))]
    lane = int(rng.integers(lanes))
    frac = rng.uniform(0.0, 0.95) if start_frac is None else float(start_frac)
    pts: list[np.ndarray] = []
    turns = []
    first = True
    total = 0.0
    while total < length:
        pa, pb = town.node_xy(a), town.node_xy(b)
        seg = np.linalg.norm(pb - pa)
        d = (pb - pa) / seg
        r = _right(d)
        straight1 = seg - e
        straight0 = e
        if first:
            straight0 = e + frac * (seg - 2 * e) if start_gap is None else max(e, straight1 - float(start_gap))
        lane_out = lane
        forced = first and first_lane_change is not None and straight1 - straight0 > first_lane_change + 22
        if lanes > 1 and (forced or (rng.random() < lane_change_prob and straight1 - straight0 > 30)):
            lane_out = lane + (1 if lane == 0 else -1 if lane == lanes - 1 else int(rng.choice([-1, 1])))
        ss = np.arange(straight0, straight1, 0.5)
        o_in, o_out = town.lane_offset(lane), town.lane_offset(lane_out)
        if lane_out != lane:
            span = rng.uniform(20.0, 30.0) if not forced else min(rng.uniform(12.0, 20.0), straight1 - straight0 - first_lane_change - 2)
            t0 = straight0 + first_lane_change if forced else rng.uniform(straight0, max(straight0, straight1 - span - 2.0))
            off = o_in + (o_out - o_in) * _smoothstep((ss - t0) / span)
        else:
            off = np.full(len(ss), o_in)
        pts.append(pa + ss[:, None] * d + off[:, None] * r)
        total += straight1 - straight0
        lane = lane_out
        # choose the exit at b
        exits = [c for c in town.neighbours(b) if c != a]
        dirs = [(town.node_xy(c) - pb) / np.linalg.norm(town.node_xy(c) - pb) for c in exits]
        kinds = [turn_kind(d, dc) for dc in dirs]
        w = np.array([turn_probs[(LEFT, STRAIGHT, RIGHT).index(k)] for k in kinds], np.float64)
        w = w / w.sum() if w.sum() > 0 else np.full(len(exits), 1.0 / len(exits))
        pick = int(rng.choice(len(exits), p=w))
        c, dout, kind = exits[pick], dirs[pick], kinds[pick]
        o = town.lane_offset(lane)
        p0 = pb - e * d + o * r
        p2 = pb + e * dout + o * _right(dout)
        if kind == STRAIGHT:
            p1 = (p0 + p2) / 2
        else:  # intersection of the incoming and outgoing lane lines
            A = np.stack([d, -dout], 1)
            t = np.linalg.solve(A, p2 - p0)
            p1 = p0 + t[0] * d
        u = np.linspace(0, 1, 24, endpoint=False)[:, None]
        pts.append((1 - u) ** 2 * p0 + 2 * (1 - u) * u * p1 + u**2 * p2)
        turns.append((sum(len(q) for q in pts) - len(u), kind))  # index of the turn's first point
        total += np.linalg.norm(p2 - p0) * (1.0 if kind == STRAIGHT else 1.2)
        a, b, first = b, c, False
    # final point so the polyline ends on the next straight part
    pts.append(p2[None])
    P = np.concatenate(pts)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    turns = [(float(s[i]), k) for i, k in turns]
    keep = np.concatenate([[True], np.diff(s) > 1e-6])  # drop duplicate points
    return Route(P[keep], s[keep], turns)

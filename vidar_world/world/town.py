"""The static town: a jittered grid road graph and one triangle mesh of everything that never moves.

Layout: `G x G` intersections at `(xs[i], ys[j])`; a straight two-way road along
every grid line between the outermost intersections, `lanes` driving lanes per
direction plus a parking strip at each curb (right-hand traffic). Between the
roads sit raised blocks (curb + sidewalk + lots) with buildings, parks, trees
and poles; an outer ring of blocks keeps the horizon from being empty.

Everything is drawn from `np.random.default_rng` seeded by the town seed, so a
seed fixes the town bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from vidar_world.world.config import TownConfig

# Face materials (drive the procedural textures in `shading`).
GROUND, BLOCK, BUILDING, CAR, POLE, TRUNK, CROWN = range(7)

_BOX = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
BOX_V = np.asarray(_BOX.vertices, dtype=np.float64)  # [8, 3] unit cube centred at 0
BOX_F = np.asarray(_BOX.faces, dtype=np.int64)  # [12, 3]
_ICO = trimesh.creation.icosphere(subdivisions=1)
ICO_V = np.asarray(_ICO.vertices, dtype=np.float64)  # [42, 3] unit sphere
ICO_F = np.asarray(_ICO.faces, dtype=np.int64)  # [80, 3]

BUILDING_PALETTE = np.array(
    [[0.78, 0.72, 0.62], [0.62, 0.36, 0.30], [0.55, 0.58, 0.62], [0.85, 0.83, 0.78], [0.45, 0.42, 0.40],
     [0.72, 0.60, 0.45], [0.40, 0.47, 0.55], [0.88, 0.76, 0.58]]
)
CAR_PALETTE = np.array(
    [[0.75, 0.08, 0.08], [0.10, 0.20, 0.65], [0.90, 0.90, 0.90], [0.08, 0.08, 0.08], [0.55, 0.57, 0.60],
     [0.85, 0.65, 0.10], [0.12, 0.45, 0.18], [0.35, 0.22, 0.15]]
)
CAR_LENGTH, CAR_WIDTH = 4.4, 1.8
# Collision half extents of the thin street furniture (its meshes are a little narrower: 0.35 m trunks, 0.22 m poles).
TRUNK_HALF, POLE_HALF = 0.25, 0.15


def box_mesh(center, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Oriented box: center `(x, y, z)`, size `(lx, ly, lz)`, yaw about z -> (vertices [8, 3], faces [12, 3])."""
    v = BOX_V * np.asarray(size, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    v = v @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) + np.asarray(center, dtype=np.float64)
    return v, BOX_F


def car_mesh(x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """A car: lower body box + cabin box, ground clearance 0.2 m -> (vertices [16, 3], faces [24, 3])."""
    c, s = np.cos(yaw), np.sin(yaw)
    v1, f1 = box_mesh((x, y, 0.6), (CAR_LENGTH, CAR_WIDTH, 0.8), yaw)
    v2, f2 = box_mesh((x - 0.3 * c, y - 0.3 * s, 1.25), (2.4, 1.6, 0.5), yaw)
    return np.concatenate([v1, v2]), np.concatenate([f1, f2 + 8])


class MeshBuilder:
    """Accumulates triangles with a material id and a base colour per face."""

    def __init__(self):
        self.v, self.f, self.mat, self.col = [], [], [], []
        self.n = 0

    def add(self, vertices, faces, material: int, color) -> None:
        self.v.append(np.asarray(vertices, np.float64))
        self.f.append(np.asarray(faces, np.int64) + self.n)
        self.mat.append(np.full(len(faces), material, np.int8))
        self.col.append(np.tile(np.asarray(color, np.float32), (len(faces), 1)))
        self.n += len(vertices)

    def build(self):
        return (np.concatenate(self.v), np.concatenate(self.f), np.concatenate(self.mat), np.concatenate(self.col))


@dataclass
class Obstacles:
    """2-D oriented rectangles for collision checks: centre `[M, 2]`, half extents `[M, 2]`, yaw `[M]`."""

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray

    @staticmethod
    def from_lists(rows: list[tuple]) -> "Obstacles":
        a = np.asarray(rows, np.float64).reshape(-1, 5)
        return Obstacles(a[:, :2].copy(), a[:, 2:4].copy(), a[:, 4].copy())


def obstacle_kinds(half: np.ndarray) -> np.ndarray:
    """Collision half extents `[M, 2]` (`Obstacles.half`) -> what each box is, `[M]` of "pole", "trunk",
    "parked car" or "building" (every other box: the buildings of the lots). `build_town` gives each kind
    its own size, so the size says which it is."""
    half = np.asarray(half, np.float64).reshape(-1, 2)
    kind = np.full(len(half), "building", dtype=object)
    kind[np.isclose(half, [CAR_LENGTH / 2, CAR_WIDTH / 2]).all(1)] = "parked car"
    kind[np.isclose(half, TRUNK_HALF).all(1)] = "trunk"
    kind[np.isclose(half, POLE_HALF).all(1)] = "pole"
    return kind


@dataclass
class Town:
    """Static town of one seed. Node `(i, j)` is the intersection at `(xs[i], ys[j])`."""

    cfg: TownConfig
    xs: np.ndarray  # [G] x of the north-south roads
    ys: np.ndarray  # [G] y of the east-west roads
    vertices: np.ndarray  # [V, 3] static mesh
    faces: np.ndarray  # [F, 3]
    face_material: np.ndarray  # [F] int8
    face_color: np.ndarray  # [F, 3] float32 base albedo
    obstacles: Obstacles  # buildings, poles, trunks, parked cars
    parked: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # [P, 3] (x, y, yaw)

    @property
    def half_width(self) -> float:
        """Road half width: lanes plus parking strip, centreline to curb."""
        return self.cfg.lanes * self.cfg.lane_width + self.cfg.parking_width

    @property
    def grid(self) -> int:
        return len(self.xs)

    def node_xy(self, node) -> np.ndarray:
        return np.array([self.xs[node[0]], self.ys[node[1]]])

    def neighbours(self, node) -> list[tuple[int, int]]:
        i, j = node
        out = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))]
        return [(a, b) for a, b in out if 0 <= a < self.grid and 0 <= b < self.grid]

    def lane_offset(self, lane: int) -> float:
        """Lateral offset (to the right of the driving direction) of lane `lane` (0 = next to the centreline)."""
        return (lane + 0.5) * self.cfg.lane_width

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x0, x1, y0, y1) of the road network including half widths."""
        hw = self.half_width
        return self.xs[0] - hw, self.xs[-1] + hw, self.ys[0] - hw, self.ys[-1] + hw

    def road_frame(self, xy: np.ndarray):
        """Locate ground points `[N, 2]` on the road network.

        Returns dict of `[N]` arrays: `on_ns` / `on_ew` (inside a north-south / east-west road),
        `lat_ns` (x - nearest road x), `lat_ew`, and the nearest road indices.
        """
        x, y = xy[:, 0], xy[:, 1]
        x0, x1, y0, y1 = self.extent
        hw = self.half_width
        i = np.clip(np.searchsorted(self.xs, x), 1, self.grid - 1)
        i = np.where(np.abs(x - self.xs[i - 1]) < np.abs(x - self.xs[i]), i - 1, i)
        j = np.clip(np.searchsorted(self.ys, y), 1, self.grid - 1)
        j = np.where(np.abs(y - self.ys[j - 1]) < np.abs(y - self.ys[j]), j - 1, j)
        lat_ns, lat_ew = x - self.xs[i], y - self.ys[j]
        on_ns = (np.abs(lat_ns) < hw) & (y >= y0) & (y <= y1)
        on_ew = (np.abs(lat_ew) < hw) & (x >= x0) & (x <= x1)
        return dict(on_ns=on_ns, on_ew=on_ew, lat_ns=lat_ns, lat_ew=lat_ew, i=i, j=j)


def _split(lo: float, hi: float, rng, min_len: float, max_len: float) -> list[tuple[float, float]]:
    """Split [lo, hi] into consecutive pieces of random length in about [min_len, max_len]."""
    cuts, a = [], lo
    while hi - a > max_len:
        b = a + rng.uniform(min_len, max_len)
        cuts.append((a, b))
        a = b
    cuts.append((a, hi))
    return cuts


def build_town(seed: int, cfg: TownConfig) -> Town:
    """Procedural town of `seed`: road grid, blocks, buildings, trees, poles, parked cars."""
    rng = np.random.default_rng([int(seed), 7001])
    G = cfg.grid
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(cfg.block_min, cfg.block_max, G - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(cfg.block_min, cfg.block_max, G - 1))])
    xs, ys = xs - xs.mean(), ys - ys.mean()  # centre the town at the origin (float32 precision in embree)
    hw = cfg.lanes * cfg.lane_width + cfg.parking_width
    ch, sw = cfg.curb_height, cfg.sidewalk_width
    mb = MeshBuilder()
    obstacles: list[tuple] = []

    # Ground: one large quad; road vs. grass is decided by the texture from the hit position.
    big = 600.0 + max(xs[-1], ys[-1])
    gv = np.array([[-big, -big, 0], [big, -big, 0], [big, big, 0], [-big, big, 0]], np.float64)
    mb.add(gv, np.array([[0, 1, 2], [0, 2, 3]]), GROUND, (0.3, 0.3, 0.3))

    # Blocks between the roads plus four outer slabs around the network.
    outer = 45.0
    blocks = []
    for a in range(G - 1):
        for b in range(G - 1):
            blocks.append((xs[a] + hw, xs[a + 1] - hw, ys[b] + hw, ys[b + 1] - hw))
    X0, X1, Y0, Y1 = xs[0] - hw, xs[-1] + hw, ys[0] - hw, ys[-1] + hw
    blocks += [
        (X0 - outer, X0, Y0 - outer, Y1 + outer),
        (X1, X1 + outer, Y0 - outer, Y1 + outer),
        (X0, X1, Y0 - outer, Y0),
        (X0, X1, Y1, Y1 + outer),
    ]

    def add_tree(x, y, scale=1.0):
        h = rng.uniform(2.2, 3.2) * scale
        v, f = box_mesh((x, y, h / 2), (0.35, 0.35, h))
        mb.add(v, f, TRUNK, (0.35, 0.24, 0.14))
        r = rng.uniform(1.3, 2.3) * scale
        cv = ICO_V * np.array([r, r, r * rng.uniform(0.9, 1.3)]) + (x, y, h + r * 0.7)
        mb.add(cv, ICO_F, CROWN, (0.18, 0.42, 0.15) * rng.uniform(0.8, 1.2, 3))
        obstacles.append((x, y, TRUNK_HALF, TRUNK_HALF, 0.0))

    def add_pole(x, y):
        h = rng.uniform(5.0, 8.0)
        v, f = box_mesh((x, y, h / 2), (0.22, 0.22, h))
        mb.add(v, f, POLE, (0.5, 0.5, 0.52))
        obstacles.append((x, y, POLE_HALF, POLE_HALF, 0.0))

    for (bx0, bx1, by0, by1) in blocks:
        v, f = box_mesh(((bx0 + bx1) / 2, (by0 + by1) / 2, ch / 2), (bx1 - bx0, by1 - by0, ch))
        mb.add(v, f, BLOCK, (0.62, 0.62, 0.60))
        # Lots inside the sidewalk ring: split along the long side, and in two along the short side if deep.
        lx0, lx1, ly0, ly1 = bx0 + sw + 1.0, bx1 - sw - 1.0, by0 + sw + 1.0, by1 - sw - 1.0
        if lx1 - lx0 < 8 or ly1 - ly0 < 8:
            continue
        long_x = (lx1 - lx0) >= (ly1 - ly0)
        along = _split(lx0, lx1, rng, 12, 30) if long_x else _split(ly0, ly1, rng, 12, 30)
        short = (ly0, ly1) if long_x else (lx0, lx1)
        across = [short] if short[1] - short[0] < 42 else [(short[0], (short[0] + short[1]) / 2), ((short[0] + short[1]) / 2, short[1])]
        for a0, a1 in along:
            for c0, c1 in across:
                px0, px1, py0, py1 = (a0, a1, c0, c1) if long_x else (c0, c1, a0, a1)
                if rng.random() < 0.82:
                    m = rng.uniform(0.3, 3.0, 4)
                    fx0, fx1, fy0, fy1 = px0 + m[0], px1 - m[1], py0 + m[2], py1 - m[3]
                    if fx1 - fx0 < 5 or fy1 - fy0 < 5:
                        continue
                    height = rng.uniform(5.0, 16.0) if rng.random() < 0.6 else rng.uniform(16.0, 40.0)
                    color = np.clip(BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE))] * rng.uniform(0.85, 1.12, 3), 0, 1)
                    parts = [(fx0, fx1, fy0, fy1, height)]
                    if rng.random() < 0.3 and fx1 - fx0 > 14 and fy1 - fy0 > 14:
                        # L-shaped footprint: cut one corner away, the wing gets its own height
                        cx, cy = rng.uniform(0.35, 0.65) * (fx1 - fx0), rng.uniform(0.35, 0.65) * (fy1 - fy0)
                        left, low = rng.random() < 0.5, rng.random() < 0.5
                        ya, yb = (fy0, fy0 + cy) if low else (fy1 - cy, fy1)
                        yc, yd = (fy0 + cy, fy1) if low else (fy0, fy1 - cy)
                        xc, xd = (fx0, fx0 + cx) if left else (fx1 - cx, fx1)
                        parts = [(fx0, fx1, ya, yb, height), (xc, xd, yc, yd, height * rng.uniform(0.5, 1.2))]
                    for (qx0, qx1, qy0, qy1, qh) in parts:
                        v, f = box_mesh(((qx0 + qx1) / 2, (qy0 + qy1) / 2, ch + qh / 2), (qx1 - qx0, qy1 - qy0, qh))
                        mb.add(v, f, BUILDING, color)
                        obstacles.append(((qx0 + qx1) / 2, (qy0 + qy1) / 2, (qx1 - qx0) / 2, (qy1 - qy0) / 2, 0.0))
                    if len(parts) == 1 and rng.random() < 0.3 and fx1 - fx0 > 10 and fy1 - fy0 > 10:
                        # a setback tower on top: varied silhouettes
                        s = rng.uniform(0.4, 0.7)
                        h2 = rng.uniform(4.0, 15.0)
                        v, f = box_mesh(((fx0 + fx1) / 2, (fy0 + fy1) / 2, ch + height + h2 / 2), ((fx1 - fx0) * s, (fy1 - fy0) * s, h2))
                        mb.add(v, f, BUILDING, np.clip(color * 0.9, 0, 1))
                else:  # a small park
                    for _ in range(rng.integers(1, 4)):
                        tx = rng.uniform(px0 + 2, px1 - 2) if px1 - px0 > 4 else (px0 + px1) / 2
                        ty = rng.uniform(py0 + 2, py1 - 2) if py1 - py0 > 4 else (py0 + py1) / 2
                        add_tree(tx, ty, scale=rng.uniform(1.0, 1.5))

    # Street furniture and parked cars along every road segment, both curbs.
    parked = []
    for horizontal in (False, True):
        for k in range(G):  # road index
            for seg in range(G - 1):
                lo = (xs if horizontal else ys)[seg] + hw
                hi = (xs if horizontal else ys)[seg + 1] - hw
                c = (ys if horizontal else xs)[k]
                for side in (-1.0, 1.0):
                    def at(s, lat):
                        return (s, c + side * lat) if horizontal else (c + side * lat, s)

                    for s in np.sort(rng.uniform(lo + 1, hi - 1, rng.poisson(cfg.poles_per_100m * (hi - lo) / 100))):
                        add_pole(*at(s, hw + 0.5))
                    for s in np.sort(rng.uniform(lo + 1, hi - 1, rng.poisson(cfg.trees_per_100m * (hi - lo) / 100))):
                        add_tree(*at(s, hw + sw - 1.0))
                    if cfg.parking_width > 0:
                        for s in np.arange(lo + 6.0, hi - 6.0, 6.5):
                            if rng.random() < cfg.parked_car_prob:
                                # traffic on this side drives with +s (horizontal: right of +x is -y)
                                heading = (0.0 if side < 0 else np.pi) if horizontal else (np.pi / 2 if side > 0 else -np.pi / 2)
                                heading += rng.normal(0, 0.03)
                                px, py = at(s + rng.normal(0, 0.3), cfg.lanes * cfg.lane_width + cfg.parking_width / 2)
                                v, f = car_mesh(px, py, heading)
                                mb.add(v, f, CAR, CAR_PALETTE[rng.integers(len(CAR_PALETTE))])
                                obstacles.append((px, py, CAR_LENGTH / 2, CAR_WIDTH / 2, heading))
                                parked.append((px, py, heading))
    # Traffic-light poles at the corners of every intersection.
    for x in xs:
        for y in ys:
            for sx in (-1, 1):
                for sy in (-1, 1):
                    if rng.random() < 0.5:
                        add_pole(x + sx * (hw + 0.6), y + sy * (hw + 0.6))

    V, F, M, C = mb.build()
    return Town(cfg, xs, ys, V, F, M, C, Obstacles.from_lists(obstacles), np.asarray(parked, np.float64).reshape(-1, 3))

"""Camera shading with depth cues: Lambert + ambient, procedural textures from hit positions, fog, sky.

Textures are pure functions of the world hit position (lane lines, crosswalks,
asphalt noise, sidewalk tiles, facade windows), so the same surface point looks
the same from every camera and every frame: the model can match it across views.
"""
from __future__ import annotations

import numpy as np

from vidar_world.world.town import BLOCK, BUILDING, CAR, CROWN, GROUND, POLE, TRUNK, Town

SUN = np.array([0.55, 0.35, 0.70]) / np.linalg.norm([0.55, 0.35, 0.70])  # about 45 deg elevation: visible shadows
SKY_TOP = np.array([0.35, 0.55, 0.85])
SKY_HORIZON = np.array([0.78, 0.85, 0.93])
FOG_DISTANCE = 220.0  # metres: e-folding distance of the haze


def hash01(ix: np.ndarray, iy: np.ndarray, salt: int = 0) -> np.ndarray:
    """Deterministic integer hash of lattice cells -> [0, 1) (no platform-dependent float tricks)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float64) / 65536.0


def value_noise(x: np.ndarray, y: np.ndarray, scale: float, salt: int = 0) -> np.ndarray:
    """Bilinear value noise in [0, 1) with cells of `scale` metres."""
    x, y = x / scale, y / scale
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b = hash01(ix, iy, salt), hash01(ix + 1, iy, salt)
    c, d = hash01(ix, iy + 1, salt), hash01(ix + 1, iy + 1, salt)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def face_forward(normal: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Unit normals `[N, 3]` flipped to face against the rays `[N, 3]`."""
    n = normal.astype(np.float64)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n * -np.sign(np.sum(n * directions, axis=1, keepdims=True) + 1e-12)


def sky(directions: np.ndarray) -> np.ndarray:
    """Sky colour `[N, 3]` for unit world directions `[N, 3]`: a vertical gradient."""
    up = np.clip(directions[:, 2], 0.0, 1.0)[:, None] ** 0.6
    return SKY_HORIZON * (1 - up) + SKY_TOP * up


def _road_albedo(town: Town, p: np.ndarray) -> np.ndarray:
    """Ground hits `[N, 3]` -> albedo `[N, 3]`: asphalt with markings on roads, grass elsewhere."""
    cfg = town.cfg
    x, y = p[:, 0], p[:, 1]
    rf = town.road_frame(p[:, :2])
    on_road = rf["on_ns"] | rf["on_ew"]
    crossing = rf["on_ns"] & rf["on_ew"]
    n = 0.75 + 0.35 * value_noise(x, y, 0.6, 1) + 0.15 * value_noise(x, y, 0.15, 2)
    col = np.where(on_road[:, None], np.array([0.26, 0.26, 0.27]) * n[:, None], np.array([0.25, 0.42, 0.18]) * n[:, None])
    hw, lw, lanes = town.half_width, cfg.lane_width, cfg.lanes
    white = np.zeros(len(p), bool)
    yellow = np.zeros(len(p), bool)
    for lat, along, on, other_lat in ((rf["lat_ns"], y, rf["on_ns"], rf["lat_ew"]), (rf["lat_ew"], x, rf["on_ew"], rf["lat_ns"])):
        seg = on & ~crossing
        l = np.abs(lat)
        yellow |= seg & (l > 0.08) & (l < 0.22)  # double yellow centre line
        for k in range(1, lanes):
            white |= seg & (np.abs(l - k * lw) < 0.08) & (np.mod(along, 9.0) < 3.0)  # dashed lane separators
        white |= seg & (np.abs(l - lanes * lw) < 0.09)  # solid edge line before the parking strip
        # zebra crosswalk just before each intersection
        near = seg & (np.abs(other_lat) > hw + 0.6) & (np.abs(other_lat) < hw + 3.6) & (l < hw)
        white |= near & (np.mod(lat, 1.2) < 0.6)
    col[white] = 0.85
    col[yellow] = (0.85, 0.70, 0.15)
    return col


def _block_albedo(town: Town, p: np.ndarray, normal: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Raised blocks: concrete curb sides, tiled sidewalk ring, grass lots."""
    x, y = p[:, 0], p[:, 1]
    rf = town.road_frame(p[:, :2])
    x0, x1, y0, y1 = town.extent  # roads end at the outermost intersections: no sidewalk beyond them
    d_ns = np.where((y >= y0) & (y <= y1), np.abs(rf["lat_ns"]), np.inf)
    d_ew = np.where((x >= x0) & (x <= x1), np.abs(rf["lat_ew"]), np.inf)
    dist_to_curb = np.minimum(d_ns, d_ew) - town.half_width
    top = np.abs(normal[:, 2]) > 0.5
    sidewalk = dist_to_curb < town.cfg.sidewalk_width
    tiles = ((np.mod(x, 1.5) < 0.05) | (np.mod(y, 1.5) < 0.05))
    n = 0.85 + 0.2 * value_noise(x, y, 0.5, 3)
    side = np.array([0.70, 0.70, 0.68])
    walk = np.where(tiles[:, None], 0.45, 0.66) * np.array([1.0, 1.0, 0.97]) * n[:, None]
    grass = np.array([0.22, 0.45, 0.16]) * (0.7 + 0.5 * value_noise(x, y, 1.5, 4))[:, None]
    return np.where(~top[:, None], side, np.where(sidewalk[:, None], walk, grass))


def _building_albedo(p: np.ndarray, normal: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Facades with a window grid (3.2 m floors, 2.6 m bays); darker roofs."""
    z = p[:, 2]
    roof = np.abs(normal[:, 2]) > 0.5
    u = np.where(np.abs(normal[:, 0]) > np.abs(normal[:, 1]), p[:, 1], p[:, 0])
    fu, fz = np.mod(u, 2.6) / 2.6, np.mod(z - 0.15, 3.2) / 3.2
    window = (fu > 0.22) & (fu < 0.78) & (fz > 0.3) & (fz < 0.8) & (z > 1.2)
    lit = hash01(np.floor(u / 2.6), np.floor(z / 3.2), 5) > 0.8
    win_col = np.where(lit[:, None], np.array([0.85, 0.80, 0.55]), np.array([0.16, 0.20, 0.28]))
    col = np.where(window[:, None], win_col, base)
    return np.where(roof[:, None], base * 0.55, col)


def _car_albedo(p: np.ndarray, normal: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Car paint, dark glass on the cabin's sides (z > 1.0 m), dark bumpers low down."""
    z = p[:, 2]
    glass = (z > 1.02) & (np.abs(normal[:, 2]) < 0.5)
    low = z < 0.35
    col = np.where(glass[:, None], np.array([0.12, 0.14, 0.18]), base)
    return np.where(low[:, None], np.array([0.1, 0.1, 0.1]), col)


def shade(
    town: Town,
    directions: np.ndarray,
    dist: np.ndarray,
    hit_pos: np.ndarray,
    normal: np.ndarray,
    material: np.ndarray,
    base: np.ndarray,
    sunlit: np.ndarray | None = None,
) -> np.ndarray:
    """Colour of camera rays.

    directions `[N, 3]` unit (world), dist `[N]` (inf = sky), hit_pos `[N, 3]`, normal `[N, 3]`
    (any length/sign), material `[N]` int, base `[N, 3]` albedo, sunlit `[N]` bool (False = in shadow;
    None = all lit) -> rgb `[N, 3]` float in [0, 1].
    """
    out = sky(directions)
    hit = np.isfinite(dist)
    if not hit.any():
        return out
    d, p, m, b = directions[hit], hit_pos[hit], material[hit], base[hit].astype(np.float64)
    nrm = face_forward(normal[hit], d)
    alb = b.copy()
    for mat, fn in ((GROUND, lambda s: _road_albedo(town, p[s])), (BLOCK, lambda s: _block_albedo(town, p[s], nrm[s], b[s])),
                    (BUILDING, lambda s: _building_albedo(p[s], nrm[s], b[s])), (CAR, lambda s: _car_albedo(p[s], nrm[s], b[s]))):
        s = m == mat
        if s.any():
            alb[s] = fn(s)
    for mat, scale, salt in ((CROWN, 0.7, 6), (TRUNK, 0.3, 7), (POLE, 0.5, 8)):
        s = m == mat
        if s.any():
            alb[s] *= (0.75 + 0.5 * value_noise(p[s, 0] + p[s, 2], p[s, 1] - p[s, 2], scale, salt))[:, None]
    lambert = np.clip(nrm @ SUN, 0.0, 1.0)
    if sunlit is not None:
        lambert = lambert * sunlit[hit]
    col = alb * (0.45 + 0.65 * lambert)[:, None]
    fog = 1.0 - np.exp(-dist[hit] / FOG_DISTANCE)
    out[hit] = col * (1 - fog[:, None]) + SKY_HORIZON * fog[:, None]
    return np.clip(out, 0.0, 1.0)

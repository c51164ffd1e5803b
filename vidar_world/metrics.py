"""Point-cloud forecasting metrics (DESIGN.md section 6).

- Chamfer distance, squared, symmetric and averaged:
  `CD = 1/2 (mean_p min_g |p - g|^2 + mean_g min_p |g - p|^2)`, in m^2, with
  both clouds cropped to the forecast volume first. Nearest neighbours come
  from a KD-tree (scipy `cKDTree`), never a dense N x M matrix: a LiDAR frame
  has ~30k points and the dense matrix would be ~7 GB in float64.
- Ray depth errors (4D-Occ): L1 `mean |d_pred - d_gt|` in metres and AbsRel
  `mean |d_pred - d_gt| / d_gt`, over rays whose ground truth is valid.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from vidar_world.geometry import ForecastGrid


def _as_points(points, name: str) -> np.ndarray:
    if hasattr(points, "detach"):  # torch tensor
        points = points.detach().cpu().numpy()
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected points of shape [N, 3], got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return p


def crop_to_grid(points, grid: ForecastGrid | None = None, valid=None) -> np.ndarray:
    """Keep the points `[N, 3]` inside the forecast volume (and, if given, `valid [N]`).

    Returns `[M, 3]` float64, M <= N. Half-open upper bound, as `ForecastGrid.contains`.
    """
    grid = grid or ForecastGrid()
    if hasattr(points, "detach"):
        points = points.detach().cpu().numpy()
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"crop_to_grid: expected points of shape [N, 3], got {p.shape}")
    keep = grid.contains(p) & np.all(np.isfinite(p), axis=-1)
    if valid is not None:
        if hasattr(valid, "detach"):
            valid = valid.detach().cpu().numpy()
        v = np.asarray(valid, dtype=bool)
        if v.shape != (p.shape[0],):
            raise ValueError(f"crop_to_grid: valid must have shape ({p.shape[0]},), got {v.shape}")
        keep &= v
    return p[keep]


def chamfer_distance(pred, gt, grid: ForecastGrid | None = None, crop: bool = True) -> float:
    """Squared Chamfer distance in m^2 between `pred [N, 3]` and `gt [M, 3]`.

    With `crop=True` (the evaluation protocol) both clouds are first cropped to
    `grid` (default `ForecastGrid()`: +-51.2 m in x, y and [-5, 3) m in z).
    Both empty -> 0.0. Exactly one empty -> NaN: the distance is undefined and
    the caller must count it (evaluation reports how many frames had it).
    """
    p, g = _as_points(pred, "chamfer_distance pred"), _as_points(gt, "chamfer_distance gt")
    if crop:
        p, g = crop_to_grid(p, grid), crop_to_grid(g, grid)
    if len(p) == 0 and len(g) == 0:
        return 0.0
    if len(p) == 0 or len(g) == 0:
        return float("nan")
    d_pg, _ = cKDTree(g).query(p, k=1)  # for each predicted point, the nearest GT point
    d_gp, _ = cKDTree(p).query(g, k=1)
    return float(0.5 * (np.mean(d_pg**2) + np.mean(d_gp**2)))


def chamfer_terms_by_range(pred, gt, edges, grid: ForecastGrid | None = None) -> dict[str, np.ndarray]:
    """Where a Chamfer distance comes from: its two terms split by the horizontal range of the point
    each nearest-neighbour distance is charged to.

    `pred [N, 3]`, `gt [M, 3]` (sensor frame, cropped to `grid` as `chamfer_distance` does), `edges [K + 1]`
    increasing range bin edges in metres (`sqrt(x^2 + y^2)`; a point outside every bin counts in none).
    Returns `{"pred_to_gt": [K], "gt_to_pred": [K], "pred_count": [K], "gt_count": [K]}`: bin k's share of
    `0.5 mean_p min_g |p - g|^2` (over its predicted points p) and of `0.5 mean_g min_p |g - p|^2` (over its
    true points g), so that with bins covering the volume the sum of both terms over the bins is
    `chamfer_distance(pred, gt, grid)`. As there: both clouds empty -> zeros; one empty -> NaN terms (counts
    still given).
    """
    p, g = _as_points(pred, "chamfer_terms_by_range pred"), _as_points(gt, "chamfer_terms_by_range gt")
    p, g = crop_to_grid(p, grid), crop_to_grid(g, grid)
    e = np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or len(e) < 2 or np.any(np.diff(e) <= 0):
        raise ValueError(f"chamfer_terms_by_range: edges must be increasing, at least two, got {e.tolist()}")
    K = len(e) - 1

    def split(points, d2, n_norm):
        b = np.digitize(np.hypot(points[:, 0], points[:, 1]), e) - 1
        inside = (b >= 0) & (b < K)
        sums = np.bincount(b[inside], weights=d2[inside], minlength=K)
        return 0.5 * sums / n_norm, np.bincount(b[inside], minlength=K).astype(np.int64)

    if len(p) == 0 or len(g) == 0:
        nan = np.full(K, 0.0 if len(p) == len(g) else np.nan)
        return {"pred_to_gt": nan, "gt_to_pred": nan.copy(),
                "pred_count": split(p, np.zeros(len(p)), 1)[1], "gt_count": split(g, np.zeros(len(g)), 1)[1]}
    d_pg = cKDTree(g).query(p, k=1)[0] ** 2
    d_gp = cKDTree(p).query(g, k=1)[0] ** 2
    pg, pc = split(p, d_pg, len(p))
    gp, gc = split(g, d_gp, len(g))
    return {"pred_to_gt": pg, "gt_to_pred": gp, "pred_count": pc, "gt_count": gc}


def depth_errors(pred_depth, gt_depth, valid=None) -> dict[str, float]:
    """Ray depth errors over rays `[N]` (any shape, flattened) where `valid` and `gt_depth > 0`.

    Returns `{"l1": metres, "absrel": unitless, "num_rays": count}`; NaN errors when no ray counts.
    """
    def arr(x):
        if hasattr(x, "detach"):
            x = x.detach().cpu().numpy()
        return np.asarray(x, dtype=np.float64).reshape(-1)

    d, g = arr(pred_depth), arr(gt_depth)
    if d.shape != g.shape:
        raise ValueError(f"depth_errors: pred_depth has {d.size} rays, gt_depth {g.size}")
    keep = np.isfinite(g) & (g > 0) & np.isfinite(d)
    if valid is not None:
        v = np.asarray(valid.detach().cpu().numpy() if hasattr(valid, "detach") else valid, dtype=bool).reshape(-1)
        if v.shape != g.shape:
            raise ValueError(f"depth_errors: valid has {v.size} entries, gt_depth {g.size}")
        keep &= v
    if not keep.any():
        return {"l1": float("nan"), "absrel": float("nan"), "num_rays": 0}
    err = np.abs(d[keep] - g[keep])
    return {"l1": float(err.mean()), "absrel": float((err / g[keep]).mean()), "num_rays": int(keep.sum())}


def ray_depths_from_points(points, directions, max_angle: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Depth along each ray of a point cloud that was not produced on those rays.

    For baselines that output a cloud rather than per-ray depths (LiDAR copy):
    ray i takes the range of the point whose direction is nearest to
    `directions[i]` (unit, `[R, 3]`), if that angle is below `max_angle`
    radians. Returns `(depth [R], hit [R] bool)`; depth is 0 where there is no hit.
    """
    p = _as_points(points, "ray_depths_from_points points")
    d = _as_points(directions, "ray_depths_from_points directions")
    depth, hit = np.zeros(len(d)), np.zeros(len(d), bool)
    rng = np.linalg.norm(p, axis=1)
    ok = rng > 1e-6
    if not ok.any() or len(d) == 0:
        return depth, hit
    p, rng = p[ok], rng[ok]
    unit = p / rng[:, None]
    dist, idx = cKDTree(unit).query(d / np.linalg.norm(d, axis=1, keepdims=True), k=1)
    # chord length on the unit sphere -> angle
    hit = 2.0 * np.arcsin(np.clip(dist / 2.0, 0.0, 1.0)) < max_angle
    depth[hit] = rng[idx[hit]]
    return depth, hit

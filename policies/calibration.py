"""Calibrated occupancy: the model's logits as probabilities a planner can threshold.

The model is trained with a ray-wise cross-entropy, so a voxel's logit only says
where along a ray the return is likely; its level is not a probability, and voxels
behind the first return (never supervised) read as free. Three steps make it one:

1. Score of a BEV column at step t: `s = max over the obstacle band of the logits`
   (the logits minus the model's null logit, as `branch_rollout` returns them; 0
   reads "as likely as no return"). `column_scores`.
2. Occlusion `o = 1 - v`: `v` is the transmittance of the 2-D ray from the LiDAR to
   the cell centre through the score-only probability map `p0 = sigmoid(a0 s + b0)`,
   `v = prod over the cells the ray crosses before it of (1 - p0)`. `visibility`.
3. Per horizon t, Platt scaling with the occlusion as a second feature:
   `p = sigmoid(a_t s + b_t + c_t o)`, fitted by Newton's method on the binary
   cross-entropy against the true obstacle map of validation clips (cells within
   `near` m). An occluded cell then reads as likely as occluded cells were on
   validation clips (behind a facade is inside the building), never as free.

`OccupancyCalibration` holds the fitted coefficients (a JSON file beside the
checkpoint); `reliability`, `expected_calibration_error` and `auroc` measure it.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from vidar_world.atomic import atomic_write_text
from vidar_world.geometry import OBSTACLE_BAND, ForecastGrid

from .costs import CostConfig, obstacle_bins


def column_scores(logits: torch.Tensor, grid: ForecastGrid, lidar_to_ego, cfg: CostConfig | None = None) -> torch.Tensor:
    """`logits [..., Z, H, W]` (minus the null logit) -> column scores `[..., H, W]`: the max over the obstacle band."""
    if logits.ndim < 3 or tuple(logits.shape[-3:]) != (grid.z_bins, grid.bev_size, grid.bev_size):
        raise ValueError(f"column_scores: expected [..., {grid.z_bins}, {grid.bev_size}, {grid.bev_size}], got {tuple(logits.shape)}")
    sel = obstacle_bins(grid, lidar_to_ego, cfg or CostConfig()).to(logits.device)
    return logits[..., sel, :, :].amax(dim=-3).float()


def _segment_box_overlap(p1: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Length share of the segments 0 -> p1 `[A, 2]` inside boxes `[B, 2]` (Liang-Barsky) -> `[A, B]` in [0, 1]."""
    t0 = np.zeros((len(p1), len(lo)))
    t1 = np.ones((len(p1), len(lo)))
    for k in range(2):
        d = p1[:, k : k + 1]  # [A, 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = lo[None, :, k] / d, hi[None, :, k] / d
        lo_t, hi_t = np.minimum(ta, tb), np.maximum(ta, tb)
        flat = np.abs(d) < 1e-12  # the segment is parallel to this axis: inside the slab or not at all
        inside = (lo[None, :, k] <= 0) & (hi[None, :, k] >= 0)
        lo_t = np.where(flat, np.where(inside, -np.inf, np.inf), lo_t)
        hi_t = np.where(flat, np.where(inside, np.inf, -np.inf), hi_t)
        t0, t1 = np.maximum(t0, lo_t), np.minimum(t1, hi_t)
    return np.clip(t1 - t0, 0.0, 1.0)


@lru_cache(maxsize=4)
def ray_matrix(grid: ForecastGrid, min_share: float = 1e-3) -> torch.Tensor:
    """Sparse `[H*W, H*W]` (COO, float32): row c has a 1 at every other cell the segment from the LiDAR
    (the grid's centre) to c's centre crosses (by more than `min_share` of the segment's length)."""
    C, cell = grid.bev_size, grid.cell_xy
    xs = -grid.xy_range + (np.arange(C) + 0.5) * cell
    cx, cy = np.meshgrid(xs, xs, indexing="ij")
    centres = np.stack([cx.ravel(), cy.ravel()], -1)  # [HW, 2]
    lo, hi = centres - cell / 2, centres + cell / 2
    rows, cols = [], []
    for start in range(0, len(centres), 256):  # [256, HW] chunks keep memory small
        share = _segment_box_overlap(centres[start : start + 256], lo, hi)
        r, c = np.nonzero(share > min_share)
        keep = r + start != c
        rows.append(r[keep] + start)
        cols.append(c[keep])
    r, c = np.concatenate(rows), np.concatenate(cols)
    idx = torch.from_numpy(np.stack([r, c]).astype(np.int64))
    return torch.sparse_coo_tensor(idx, torch.ones(len(r)), (C * C, C * C), check_invariants=False).coalesce()


def visibility(prob: torch.Tensor, grid: ForecastGrid) -> torch.Tensor:
    """`prob [..., H, W]` obstacle probabilities -> transmittance `[..., H, W]` from the LiDAR to each cell centre."""
    C = grid.bev_size
    if tuple(prob.shape[-2:]) != (C, C):
        raise ValueError(f"visibility: expected [..., {C}, {C}], got {tuple(prob.shape)}")
    lead = prob.shape[:-2]
    log_free = torch.log1p(-prob.float().clamp(0.0, 1.0 - 1e-6)).reshape(-1, C * C).T  # [HW, B]
    return torch.exp(torch.sparse.mm(ray_matrix(grid), log_free)).T.reshape(*lead, C, C)


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -60, 60)))


def fit_logistic(X: np.ndarray, y: np.ndarray, ridge: float = 1e-4, iters: int = 50) -> np.ndarray:
    """Logistic regression `p = sigmoid(X @ w)` by Newton's method (float64, `ridge` on w) -> `w [d]`."""
    X, y = np.asarray(X, np.float64), np.asarray(y, np.float64)
    w = np.zeros(X.shape[1])
    for _ in range(iters):
        p = _sigmoid(X @ w)
        g = X.T @ (p - y) + ridge * w
        H = (X * (p * (1 - p))[:, None]).T @ X + ridge * np.eye(X.shape[1])
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return w


def near_mask(grid: ForecastGrid, near: float) -> torch.Tensor:
    """Bool `[H, W]`: cells whose centre is within `near` m of the LiDAR."""
    c = -grid.xy_range + (torch.arange(grid.bev_size) + 0.5) * grid.cell_xy
    return (c[:, None] ** 2 + c[None, :] ** 2).sqrt() < near


@dataclass
class OccupancyCalibration:
    """Per-horizon coefficients: `score_only [T][2]` = (a0, b0), `full [T][3]` = (a, b, c) (module docstring).

    Horizons past the last fitted one use the last coefficients.
    """

    score_only: list
    full: list
    near: float = 12.0
    obstacle_z: tuple = OBSTACLE_BAND
    fitted_on: str = ""  # what data (towns, clips) the fit saw
    checkpoint: str = ""  # `checkpoint_id` of the checkpoint the scores came from ("" unknown)

    def __post_init__(self):
        so, fu = np.asarray(self.score_only, np.float64), np.asarray(self.full, np.float64)
        if so.ndim != 2 or so.shape[1] != 2 or fu.shape != (len(so), 3) or len(so) == 0:
            raise ValueError(f"OccupancyCalibration: score_only must be [T, 2] and full [T, 3], got {so.shape}, {fu.shape}")
        if not (np.isfinite(so).all() and np.isfinite(fu).all()):
            raise ValueError("OccupancyCalibration: coefficients must be finite")
        self.obstacle_z = tuple(float(z) for z in self.obstacle_z)

    @property
    def horizons(self) -> int:
        return len(self.score_only)

    def _coef(self, table, T: int) -> torch.Tensor:
        rows = [table[min(t, self.horizons - 1)] for t in range(T)]
        return torch.tensor(rows, dtype=torch.float32)  # [T, d]

    def probability(self, scores: torch.Tensor, grid: ForecastGrid, with_occlusion: bool = False):
        """`scores [..., T, H, W]` (step t = horizon t + 1) -> calibrated `p [..., T, H, W]`
        (and the occlusion `[..., T, H, W]` with `with_occlusion`)."""
        if scores.ndim < 3:
            raise ValueError(f"OccupancyCalibration.probability: expected [..., T, H, W], got {tuple(scores.shape)}")
        T = scores.shape[-3]
        a0, a = self._coef(self.score_only, T).to(scores.device), self._coef(self.full, T).to(scores.device)
        view = lambda v: v.view(T, 1, 1)
        p0 = torch.sigmoid(view(a0[:, 0]) * scores + view(a0[:, 1]))
        occ = 1.0 - visibility(p0, grid).to(scores.device)
        p = torch.sigmoid(view(a[:, 0]) * scores + view(a[:, 1]) + view(a[:, 2]) * occ)
        return (p, occ) if with_occlusion else p

    def cost_config(self, **kw) -> CostConfig:
        """A `CostConfig` whose obstacle band is the one the scores were fitted on."""
        return CostConfig(obstacle_z=self.obstacle_z, **kw)

    def to_dict(self) -> dict:
        return asdict(self)

    def save(self, path) -> None:
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=1) + "\n")

    def check_checkpoint(self, path) -> None:
        """ValueError unless this calibration was fitted on the weights of the checkpoint at `path` (when it
        records them; an older calibration records the file's sha256 and is checked against that)."""
        if not self.checkpoint:
            return
        have = checkpoint_id(path) if self.checkpoint.startswith("weights:") else _file_id(path)
        if self.checkpoint != have:
            raise ValueError(f"occupancy calibration fitted on checkpoint {self.checkpoint}, but {path} is "
                             f"{have}: refit it (python examples/calibrate_occupancy.py --checkpoint {path} --save ...)")

    @classmethod
    def load(cls, path) -> "OccupancyCalibration":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"occupancy calibration {path} not found (fit one: python examples/calibrate_occupancy.py)")
        try:
            d = json.loads(path.read_text())
            return cls(**d)
        except (json.JSONDecodeError, TypeError, ValueError) as e:
            raise ValueError(f"occupancy calibration {path} is not a valid calibration file: {e}") from e


def checkpoint_id(path) -> str:
    """What a calibration is tied to: `"weights:"` + sha256 (first 16 hex digits) of the checkpoint's weights
    and of its model config less the read-out settings (`checkpoints.READOUT_KEYS`). The calibration maps
    logits, which a read-out change (a re-export with another return offset) leaves as they are."""
    import hashlib

    from vidar_world.checkpoints import READOUT_KEYS, load_checkpoint
    from vidar_world.config_utils import to_dict

    ckpt = load_checkpoint(path)
    h = hashlib.sha256()
    for name, t in sorted(ckpt["model"].items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    cfg = {k: v for k, v in to_dict(ckpt["model_config"]).items() if k not in READOUT_KEYS}
    # Keys added to ModelConfig after calibrations were first tied to checkpoints count only where they differ from
    # their default, so a config that predates them hashes as it did (its shipped calibration stays valid).
    defaults = to_dict(type(ckpt["model_config"])())
    cfg = {k: v for k, v in cfg.items() if k not in _LATER_KEYS or v != defaults[k]}
    h.update(json.dumps(cfg, sort_keys=True, default=str).encode())
    return "weights:" + h.hexdigest()[:16]


_LATER_KEYS = ("occupancy_weight", "occupancy_range", "moving_weight", "motion_features")


def _file_id(path) -> str:
    """sha256 (first 16 hex digits) of the file: how calibrations were tied to checkpoints before `checkpoint_id`."""
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def fit_calibration(scores: torch.Tensor, truth: torch.Tensor, grid: ForecastGrid, near: float = 12.0,
                    obstacle_z=OBSTACLE_BAND, fitted_on: str = "", checkpoint: str = "") -> OccupancyCalibration:
    """`scores [N, T, H, W]`, true obstacle maps `truth [N, T, H, W]` (bool) -> `OccupancyCalibration`
    fitted on the cells within `near` m, one pair of fits per horizon."""
    if scores.shape != truth.shape or scores.ndim != 4:
        raise ValueError(f"fit_calibration: scores and truth must both be [N, T, H, W], got {tuple(scores.shape)}, {tuple(truth.shape)}")
    m = near_mask(grid, near)
    s_all, y_all = scores.float(), truth.bool()
    score_only, full = [], []
    for t in range(scores.shape[1]):
        s, y = s_all[:, t][:, m].numpy().ravel(), y_all[:, t][:, m].numpy().ravel()
        score_only.append(fit_logistic(np.stack([s, np.ones_like(s)], 1), y).tolist())
    partial = OccupancyCalibration(score_only, [[*w, 0.0] for w in score_only], near, obstacle_z)
    _, occ = partial.probability(s_all, grid, with_occlusion=True)
    for t in range(scores.shape[1]):
        s, y, o = s_all[:, t][:, m].numpy().ravel(), y_all[:, t][:, m].numpy().ravel(), occ[:, t][:, m].numpy().ravel()
        full.append(fit_logistic(np.stack([s, np.ones_like(s), o], 1), y).tolist())
    return OccupancyCalibration(score_only, full, near, tuple(obstacle_z), fitted_on, checkpoint)


def reliability(prob, label, bins: int = 10):
    """Equal-width bins of `prob` -> `(mean prob [bins], observed frequency [bins], count [bins])` (NaN where empty)."""
    p, y = np.asarray(prob, np.float64).ravel(), np.asarray(label, np.float64).ravel()
    if p.shape != y.shape:
        raise ValueError(f"reliability: prob and label differ in size, {p.shape} vs {y.shape}")
    b = np.clip((p * bins).astype(int), 0, bins - 1)
    count = np.bincount(b, minlength=bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(b, weights=p, minlength=bins) / count
        freq = np.bincount(b, weights=y, minlength=bins) / count
    return conf, freq, count


def expected_calibration_error(prob, label, bins: int = 10) -> float:
    """ECE: the count-weighted mean over equal-width bins of |observed frequency - mean probability|."""
    conf, freq, count = reliability(prob, label, bins)
    ok = count > 0
    return float((count[ok] * np.abs(freq[ok] - conf[ok])).sum() / max(count.sum(), 1))


def auroc(score, label) -> float:
    """Area under the ROC curve of `score` for a binary `label` (Mann-Whitney U, ties count half); NaN if one class is empty."""
    s, y = np.asarray(score, np.float64).ravel(), np.asarray(label).astype(bool).ravel()
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # average ranks over ties
    _, first, counts = np.unique(sorted_s, return_index=True, return_counts=True)
    avg = first + (counts - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, counts)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def binary_entropy(p: torch.Tensor) -> torch.Tensor:
    """Entropy (bits) of a Bernoulli(p), elementwise."""
    p = p.clamp(1e-7, 1 - 1e-7)
    return -(p * torch.log2(p) + (1 - p) * torch.log2(1 - p))


__all__ = ["checkpoint_id", "column_scores", "ray_matrix", "visibility", "fit_logistic", "near_mask", "OccupancyCalibration",
           "fit_calibration", "reliability", "expected_calibration_error", "auroc", "binary_entropy"]

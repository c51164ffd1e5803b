"""Planning cost from a predicted (or true) BEV obstacle map.

Everything here works on one intermediate: a BEV obstacle map `occ [K, T, H, W]`
in [0, 1] on the `ForecastGrid`, expressed in *each step's own LiDAR frame*
(as the model predicts and as SynthTown renders). Because the ego sits at the
same place in its own frame at every step, the ego footprint and the clearance
band are two fixed `[H, W]` masks, and the cost of a whole batch of K action
sequences is a couple of masked maxima: cheap next to the rollout that made it.

Two producers of `occ`:
- `occupancy_from_logits(logits [K, T, Z, H, W])`: the model's occupancy head.
  A column is an obstacle where any height bin inside the obstacle band
  (ego-frame z in `obstacle_z`) has a logit above `logit_threshold`;
  the soft version is `sigmoid((max_z logit - threshold) / temperature)`.
  The logits come from a ray-wise cross-entropy, so their absolute level is
  not a calibrated probability: the threshold is a config value, chosen by
  comparing against true clouds (docs/readme/planners.md).
- `occupancy_from_points(points [K, T, N, 3], valid [K, T, N])`: any point
  cloud (the model's read-out or SynthTown's true ray casts) binned into the
  grid, points within the obstacle band only (the ground is not an obstacle).

Cost of one sequence (lower is better), per step t with discount `gamma^t`:
    collision_t = max over footprint cells of occ            (0..1)
                  (with `swept`, the footprint is stretched back to where the ego was
                  at t-1, so a 10 m step cannot jump over a 2 m obstacle)
    clearance_t = max over band cells of occ * (1 - d / margin)   d: cell centre to footprint
    alive_t     = prod_{s <= t} (1 - collision_s)            progress stops at a crash
    cost = sum_t gamma^t [ w_col collision_t + w_clear clearance_t
                           + w_lat |dy_t| + w_yaw |dyaw_t| - w_prog alive_t dx_t ]
An exact collision flag from a simulator (`collision [K, T]`) is or-ed into
collision_t.

Risk-aware variant, for calibrated probabilities `p` (policies/calibration.py):
    collision_t = 1 - prod over footprint cells of (1 - p)    (`footprint_union`: cells independent)
    P_crash     = 1 - prod_t (1 - collision_t)                 (the sequence ever collides)
    risk="cvar": the collision terms become one charge w_col * min(1, P_crash / alpha).
For a crash loss that is w_col with probability P_crash and 0 otherwise, that is
its CVaR at level alpha (the mean of the worst alpha share of outcomes): alpha = 1
is the expected loss, a small alpha charges a 2% risk like a certain crash once
P_crash > alpha. With `risk_steps = k`, P_crash covers the first k steps (what a
receding-horizon planner commits to before it re-plans from a new history) and the
later steps pay the expected cost. `chance_delta` adds the chance constraint P_crash <= delta as a
penalty `chance_penalty` on sequences that break it (a planner whose samples all
break it still picks the least risky one).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vidar_world.geometry import OBSTACLE_BAND, ForecastGrid


@dataclass(frozen=True)
class Footprint:
    """Ego footprint rectangle in the ego frame (x forward, y left), metres.

    `center_x` is the rectangle centre ahead of the ego origin (the rear axle in
    SynthTown's kinematic model).
    """

    length: float = 4.5  # SynthTown's ego box (world/ego.py FOOTPRINT_HALF, FOOTPRINT_CENTER_X)
    width: float = 1.9
    center_x: float = 1.3

    def __post_init__(self):
        if self.length <= 0 or self.width <= 0:
            raise ValueError(f"Footprint: length and width must be positive, got {self.length}, {self.width}")


@dataclass
class CostConfig:
    """Weights and thresholds of the occupancy cost (see the module docstring)."""

    collision: float = 100.0  # per step with the footprint occupied
    clearance: float = 4.0  # per step, times the closeness of the nearest obstacle inside the margin
    margin: float = 2.5  # metres around the footprint where clearance is charged
    progress: float = 1.0  # per metre of forward motion (dx) before the first collision
    lateral: float = 1.0  # per metre of |dy| (weaving costs: the cloud shows no lanes, so keep to the heading)
    yaw: float = 4.0  # per radian of |dyaw|
    discount: float = 0.95
    obstacle_z: tuple[float, float] = OBSTACLE_BAND  # ego-frame heights that block the ego
    min_overlap: float = 0.25  # share of a cell's area inside the footprint for it to count as footprint
    logit_threshold: float = 0.0
    logit_temperature: float = 0.0  # 0: hard threshold; > 0: sigmoid((logit - threshold) / temperature)
    min_points: int = 1  # points in a cell for it to be occupied (occupancy_from_points)
    swept: bool = True  # collision over the area swept since the previous step, not just the end pose
    footprint_union: bool = False  # collision_t = 1 - prod(1 - p) over the footprint (calibrated p), not the max
    risk: str = "expected"  # "expected": sum_t gamma^t w_col collision_t; "cvar": w_col * min(1, P_crash / cvar_alpha)
    cvar_alpha: float = 0.1
    risk_steps: int | None = None  # cvar: the first this many steps carry the CVaR charge, later ones the expected cost
    chance_delta: float | None = None  # P_crash above this costs chance_penalty more (None: no constraint)
    chance_penalty: float = 1000.0

    def __post_init__(self):
        for name in ("collision", "clearance", "progress", "lateral", "yaw", "logit_temperature"):
            if getattr(self, name) < 0:
                raise ValueError(f"CostConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.margin <= 0:
            raise ValueError(f"CostConfig.margin must be > 0, got {self.margin}")
        if not 0 < self.discount <= 1:
            raise ValueError(f"CostConfig.discount must be in (0, 1], got {self.discount}")
        if len(self.obstacle_z) != 2 or self.obstacle_z[1] <= self.obstacle_z[0]:
            raise ValueError(f"CostConfig.obstacle_z must be (low, high) with low < high, got {self.obstacle_z}")
        if not 0 <= self.min_overlap <= 1:
            raise ValueError(f"CostConfig.min_overlap must be in [0, 1], got {self.min_overlap}")
        if self.risk not in ("expected", "cvar"):
            raise ValueError(f"CostConfig.risk must be 'expected' or 'cvar', got {self.risk!r}")
        if not 0 < self.cvar_alpha <= 1:
            raise ValueError(f"CostConfig.cvar_alpha must be in (0, 1], got {self.cvar_alpha}")
        if self.risk_steps is not None and (isinstance(self.risk_steps, bool) or not isinstance(self.risk_steps, int)
                                            or self.risk_steps < 1):
            raise ValueError(f"CostConfig.risk_steps must be a positive integer or None, got {self.risk_steps!r}")
        if self.chance_delta is not None and not 0 <= self.chance_delta < 1:
            raise ValueError(f"CostConfig.chance_delta must be in [0, 1) or None, got {self.chance_delta}")
        if self.min_points < 1:
            raise ValueError(f"CostConfig.min_points must be >= 1, got {self.min_points}")


def _lidar_offset(lidar_to_ego) -> np.ndarray:
    """LiDAR origin in the ego frame `(x, y, z)`; the LiDAR axes are the ego's (clip.py)."""
    L = np.asarray(lidar_to_ego, dtype=np.float64)
    if L.shape != (4, 4):
        raise ValueError(f"lidar_to_ego: expected [4, 4], got {L.shape}")
    return L[:3, 3]


def cell_centres(grid: ForecastGrid) -> tuple[np.ndarray, np.ndarray]:
    """x of rows `[H]` and y of columns `[W]` (LiDAR frame), metres."""
    c = grid.bev_size
    centres = -grid.xy_range + (np.arange(c) + 0.5) * grid.cell_xy
    return centres, centres.copy()


def footprint_masks(grid: ForecastGrid, footprint: Footprint, lidar_to_ego, cfg: CostConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The fixed `[H, W]` masks of the cost in the LiDAR-frame grid.

    Returns `(collision_mask, clearance_weight)`, both float32 `[H, W]`:
    collision_mask is 1 on cells whose area overlaps the footprint by at least
    `cfg.min_overlap` (of the cell or of the footprint, whichever is smaller, so
    a footprint smaller than a cell still owns the cell it sits in);
    clearance_weight is `max(0, 1 - d / margin)` on the other cells, d the
    distance from the cell centre to the footprint rectangle.
    """
    off = _lidar_offset(lidar_to_ego)
    xs, ys = cell_centres(grid)
    # footprint rectangle in the LiDAR frame
    cx, cy = footprint.center_x - off[0], -off[1]
    hl, hw, hc = footprint.length / 2, footprint.width / 2, grid.cell_xy / 2
    ox = np.clip(np.minimum(xs + hc, cx + hl) - np.maximum(xs - hc, cx - hl), 0, None)  # [H] overlap lengths
    oy = np.clip(np.minimum(ys + hc, cy + hw) - np.maximum(ys - hc, cy - hw), 0, None)  # [W]
    overlap = ox[:, None] * oy[None, :]
    denom = min(grid.cell_xy**2, footprint.length * footprint.width)
    coll = (overlap / denom >= max(cfg.min_overlap, 1e-9)).astype(np.float32)
    dx = np.clip(np.abs(xs - cx) - hl, 0, None)
    dy = np.clip(np.abs(ys - cy) - hw, 0, None)
    d = np.sqrt(dx[:, None] ** 2 + dy[None, :] ** 2)
    clear = np.clip(1.0 - d / cfg.margin, 0, None).astype(np.float32) * (1.0 - coll)
    return torch.from_numpy(coll), torch.from_numpy(clear)


def obstacle_bins(grid: ForecastGrid, lidar_to_ego, cfg: CostConfig) -> torch.Tensor:
    """Bool `[Z]`: height bins whose centre (ego frame) lies in `cfg.obstacle_z`."""
    zc = grid.z_min + (np.arange(grid.z_bins) + 0.5) * grid.cell_z + _lidar_offset(lidar_to_ego)[2]
    sel = (zc >= cfg.obstacle_z[0]) & (zc <= cfg.obstacle_z[1])
    if not sel.any():
        raise ValueError(f"CostConfig.obstacle_z={cfg.obstacle_z}: no height bin of the grid (centres {zc.round(2).tolist()}) falls inside")
    return torch.from_numpy(sel)


def occupancy_from_logits(logits: torch.Tensor, grid: ForecastGrid, lidar_to_ego, cfg: CostConfig) -> torch.Tensor:
    """`logits [K, T, Z, H, W]` -> obstacle map `[K, T, H, W]` in [0, 1] (see module docstring)."""
    if logits.ndim != 5 or logits.shape[-3:] != (grid.z_bins, grid.bev_size, grid.bev_size):
        raise ValueError(f"occupancy_from_logits: expected [K, T, {grid.z_bins}, {grid.bev_size}, {grid.bev_size}], got {tuple(logits.shape)}")
    sel = obstacle_bins(grid, lidar_to_ego, cfg).to(logits.device)
    top = logits[:, :, sel].amax(dim=2).float()
    if cfg.logit_temperature > 0:
        return torch.sigmoid((top - cfg.logit_threshold) / cfg.logit_temperature)
    return (top > cfg.logit_threshold).float()


def occupancy_from_points(points: torch.Tensor, valid: torch.Tensor, grid: ForecastGrid, lidar_to_ego, cfg: CostConfig) -> torch.Tensor:
    """`points [K, T, N, 3]` (each step's LiDAR frame), `valid [K, T, N]` -> obstacle map `[K, T, H, W]` in {0, 1}."""
    points = torch.as_tensor(points)
    valid = torch.as_tensor(valid).bool()
    if points.ndim != 4 or points.shape[-1] != 3 or valid.shape != points.shape[:-1]:
        raise ValueError(f"occupancy_from_points: expected points [K, T, N, 3] and valid [K, T, N], got {tuple(points.shape)}, {tuple(valid.shape)}")
    K, T, N, _ = points.shape
    C = grid.bev_size
    z_ego = points[..., 2] + float(_lidar_offset(lidar_to_ego)[2])
    i = torch.floor((points[..., 0] + grid.xy_range) / grid.cell_xy).long()
    j = torch.floor((points[..., 1] + grid.xy_range) / grid.cell_xy).long()
    keep = valid & (z_ego >= cfg.obstacle_z[0]) & (z_ego <= cfg.obstacle_z[1]) & (i >= 0) & (i < C) & (j >= 0) & (j < C)
    flat = (torch.arange(K * T).view(K, T, 1) * (C * C) + i * C + j)[keep]
    counts = torch.bincount(flat, minlength=K * T * C * C).view(K, T, C, C)
    return (counts >= cfg.min_points).float()


class OccupancyCost:
    """Cost of K action sequences from their obstacle maps (module docstring has the formula).

    `cost(actions [K, T, 3], occ [K, T, H, W], collision [K, T] | None)` ->
    `(costs [K], terms)` where `terms` holds the per-sequence parts
    (`collision`, `clearance`, `progress`, `control`, each `[K]`, undiscounted
    sums over steps for collision/progress so they read as counts and metres).
    """

    def __init__(self, grid: ForecastGrid, lidar_to_ego, cfg: CostConfig | None = None, footprint: Footprint | None = None):
        self.grid, self.cfg, self.footprint = grid, cfg or CostConfig(), footprint or Footprint()
        self.lidar_to_ego = np.asarray(lidar_to_ego, dtype=np.float64)
        self.collision_mask, self.clearance_weight = footprint_masks(grid, self.footprint, self.lidar_to_ego, self.cfg)
        if self.collision_mask.sum() == 0:
            raise ValueError(f"OccupancyCost: footprint {self.footprint} covers no cell of the grid (cell {grid.cell_xy} m)")

    def swept_masks(self, actions: torch.Tensor) -> torch.Tensor:
        """`actions [K, T, 3]` -> collision masks `[K, T, H, W]` of the footprint swept over each step.

        In frame t the ego of frame t-1 sits about `(-dx, -dy)` away (the yaw of
        one step is ignored here), so the footprint box is stretched by that
        offset; cells count by the same overlap rule as `footprint_masks`.
        """
        g, f = self.grid, self.footprint
        off = _lidar_offset(self.lidar_to_ego)
        cx, cy, hl, hw, hc = f.center_x - off[0], -off[1], f.length / 2, f.width / 2, g.cell_xy / 2
        xs = torch.from_numpy(cell_centres(g)[0]).float()
        dx, dy = actions[..., 0:1], actions[..., 1:2]  # [K, T, 1]
        x0, x1 = cx - hl - dx.clamp(min=0), cx + hl + (-dx).clamp(min=0)
        y0, y1 = cy - hw - dy.clamp(min=0), cy + hw + (-dy).clamp(min=0)
        ox = (torch.minimum(xs + hc, x1) - torch.maximum(xs - hc, x0)).clamp(min=0)  # [K, T, H]
        oy = (torch.minimum(xs + hc, y1) - torch.maximum(xs - hc, y0)).clamp(min=0)  # [K, T, W]
        denom = min(g.cell_xy**2, f.length * f.width)
        frac = ox[..., :, None] * oy[..., None, :] / denom
        return (frac >= max(self.cfg.min_overlap, 1e-9)).float()

    def step_terms(self, occ: torch.Tensor, collision: torch.Tensor | None = None, actions: torch.Tensor | None = None):
        """`occ [K, T, H, W]` -> `(collision_t, clearance_t)`, each `[K, T]` in [0, 1].

        With `actions [K, T, 3]` and `cfg.swept`, collision uses the swept footprint.
        """
        C = self.grid.bev_size
        if occ.ndim != 4 or occ.shape[-2:] != (C, C):
            raise ValueError(f"OccupancyCost: expected occupancy [K, T, {C}, {C}], got {tuple(occ.shape)}")
        occ = occ.float()
        mask = self.swept_masks(actions) if (actions is not None and self.cfg.swept) else self.collision_mask
        if self.cfg.footprint_union:
            coll = 1.0 - torch.exp((torch.log1p(-occ.clamp(0.0, 1.0 - 1e-6)) * mask).sum(dim=(-2, -1)))
        else:
            coll = (occ * mask).amax(dim=(-2, -1))
        clear = (occ * self.clearance_weight).amax(dim=(-2, -1))
        if collision is not None:
            coll = torch.maximum(coll, torch.as_tensor(collision, dtype=coll.dtype))
        return coll, clear

    def crash_probability(self, occ: torch.Tensor, actions: torch.Tensor | None = None) -> torch.Tensor:
        """`occ [K, T, H, W]` -> `P_crash [K]` = 1 - prod_t (1 - collision_t) over all T steps (module docstring)."""
        coll, _ = self.step_terms(occ, None, actions)
        return 1.0 - torch.prod(1.0 - coll, dim=1)

    def __call__(self, actions: torch.Tensor, occ: torch.Tensor, collision: torch.Tensor | None = None):
        actions = torch.as_tensor(actions, dtype=torch.float32)
        if actions.ndim != 3 or actions.shape[-1] != 3 or actions.shape[:2] != occ.shape[:2]:
            raise ValueError(f"OccupancyCost: actions must be [K, T, 3] matching occupancy [K, T, ...]; got {tuple(actions.shape)}, {tuple(occ.shape)}")
        cfg = self.cfg
        coll, clear = self.step_terms(occ, collision, actions)
        T = actions.shape[1]
        disc = cfg.discount ** torch.arange(T, dtype=torch.float32)
        alive = torch.cumprod(1.0 - coll, dim=1)
        dx = actions[..., 0]
        progress = alive * dx
        control = cfg.lateral * actions[..., 1].abs() + cfg.yaw * actions[..., 2].abs()
        k = T if cfg.risk_steps is None else min(cfg.risk_steps, T)  # steps under the CVaR charge
        p_crash = 1.0 - alive[:, k - 1]
        per_step = cfg.clearance * clear + control - cfg.progress * progress
        if cfg.risk == "expected":
            per_step = per_step + cfg.collision * coll
        elif k < T:  # past the committed steps: the expected cost (they are re-planned from a new history)
            per_step = per_step + cfg.collision * coll * (torch.arange(T) >= k).float()
        costs = (disc * per_step).sum(dim=1)
        if cfg.risk == "cvar":
            costs = costs + cfg.collision * (p_crash / cfg.cvar_alpha).clamp(max=1.0)
        if cfg.chance_delta is not None:
            costs = costs + cfg.chance_penalty * (p_crash > cfg.chance_delta).float()
        terms = {
            "crash_prob": p_crash,
            "collision": coll.sum(1),
            "clearance": clear.sum(1),
            "progress": progress.sum(1),
            "control": control.sum(1),
        }
        return costs, terms

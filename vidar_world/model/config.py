"""ModelConfig: every size of the ViDAR model, plus the presets "tiny", "cpu", "gpu".

Plain dataclass (no registry). `from_dict(ModelConfig, d)` / `to_dict(cfg)` from
`vidar_world.config_utils` round-trip it; checkpoints store `to_dict(cfg)`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from vidar_world.config_utils import from_dict
from vidar_world.geometry import ForecastGrid


@dataclass
class ModelConfig:
    # Forecast volume: BEV [H, W] = [bev_size, bev_size] over +-xy_range, Z height bins over [z_min, z_max).
    grid: ForecastGrid = field(default_factory=lambda: ForecastGrid(bev_size=64, z_bins=16))
    image_size: tuple = (64, 112)  # (h, w) of every camera image the model accepts
    num_cameras: int = 6
    embed_dim: int = 64  # C, BEV feature channels
    # Image backbone: ResNet-style stages (channels, each stage halves the resolution after a stride-2 stem).
    backbone_channels: tuple = (16, 32, 64)
    # History encoder (BEVFormer-style).
    encoder_layers: int = 3
    pillar_points: int = 4  # heights per BEV pillar projected into the cameras
    num_heads: int = 4  # heads of every deformable attention
    sca_points: int = 1  # sampling points per pillar point and head in spatial cross-attention
    tsa_points: int = 2  # sampling points per head and value map in temporal self-attention
    ffn_ratio: int = 2
    history_grad: bool = False  # earlier history frames encoded without grad (BEVFormer's obtain_history_bev)
    # Latent rendering.
    render_groups: int = 16
    render_placement: str = "encoder"  # "encoder": after layer `render_after_layer` (official); "between": after the encoder (paper figure)
    render_after_layer: int = 2
    # Future decoder.
    decoder_layers: int = 3
    decoder_points: int = 2
    # Loss / rays.
    loss: str = "ray_ce"  # "ray_ce" (ViDAR) | "dvr" (4D-Occ differentiable ray casting, L1 depth)
    rays_per_future: int = 4096  # GT points subsampled per supervised future
    ray_step: float = 1.0  # waypoint spacing along a ray, in voxel units (1 voxel = one cell in every axis)
    readout_min_logit: float | None = None  # read-out: rays whose max logit is below this are invalid (None: off)
    readout_window: int = 0  # read-out: soft-argmax over +-this many waypoints around the argmax (0: hard argmax)
    readout_null_offset: float | tuple[float, ...] = 0.0  # read-out (null_logit models): a ray returns iff its
    #   peak beats null + this; a tuple gives one offset per future step since the history was encoded (0.5 s,
    #   1 s, ...; the last one holds beyond). A choice of the read-out, tuned on validation clips (docs/fidelity.md)
    collision_threshold: float = 0.5  # the envs' predicted collision: footprint probability above this. A choice of
    #   the read-out, tuned per checkpoint on validation starts (examples/collision_agreement.py --seed 1000)
    observed_collision_threshold: float | None = None  # the same, for envs made with observed_collisions="still" (the
    #   flag is also raised by the ego's own standing-still returns, so its best threshold differs; None: as above)
    observed_moving_collision_threshold: float | None = None  # the same for observed_collisions=True / "moving" (also
    #   the objects that moved between the history's sweeps, carried on; None: observed_collision_threshold's rule)
    # v2 recipe (defaults reproduce v1; see docs/fidelity.md for the matched comparisons):
    null_logit: bool = False  # a learned "no return inside the volume" logit: rays whose true point lies outside
    #                           the volume are trained towards it, and a ray returns iff its peak beats it
    ray_sampling: str = "uniform"  # "uniform": GT rays drawn from raw points; "voxel": one point per ray_voxel cube first;
    # "mixed": half the rays from the raw points, the rest one per cube that half does not hold
    ray_voxel: float = 1.0  # metres (the official code voxel-downsamples the truth at 1 m)
    current_frame_weight: float = 0.0  # ray CE on the encoder's BEV of the current sweep (official: always on)
    decoder_residual: bool = False  # F_t = LN(Dec(F_{t-1}, a_t) + warp(F_{t-1}, a_t)): the ego-warped state carries on
    motion_features: bool = False  # the current BEV plus a small conv of [BEV, ego-warped previous frame's BEV]
    #   (zero-initialised: starts as the model without it), so that what moved between the last two frames reaches
    #   the decoder (encoder.MotionFeatures; docs/fidelity.md, "Motion into the decoder")
    supervise_all_futures: bool = False  # the paper's ablation: every training future supervised (mean), all with graph
    occupancy_weight: float = 0.0  # + this x a BCE of each BEV column's obstacle-band score (logit - null; logit alone
    #   without a null logit, as the env reads v1) against what the true sweep saw there (occupied / seen free /
    #   unknown), on every supervised BEV (losses.seen_obstacle_map)
    occupancy_range: float = 20.0  # metres from the LiDAR within which that BCE labels columns
    moving_weight: float = 0.0  # that BCE weighs by 1 + this the columns of a future whose state differs from the
    #   current sweep's (both saw them; losses.changed_columns): where moving cars arrive and the places they leave
    readout_chunk: int = 65536  # (batch x rays) per chunk in read_out: bounds memory at batch 64 x 16384 rays
    # encode()/step() without grad run the batch in chunks of this size: bounds memory at batch 64 and
    # keeps the working set in cache (measured, decoder step at batch 64: chunk 64 -> 4.1 s, chunk 2 -> ~1.7 s).
    inference_chunk: int = 2

    def __post_init__(self):
        if isinstance(self.grid, dict):
            self.grid = from_dict(ForecastGrid, self.grid, "ModelConfig.grid")
        self.image_size = tuple(int(v) for v in self.image_size)
        self.backbone_channels = tuple(int(v) for v in self.backbone_channels)
        pos = ["num_cameras", "embed_dim", "encoder_layers", "pillar_points", "num_heads", "sca_points",
               "tsa_points", "ffn_ratio", "render_groups", "decoder_layers", "decoder_points", "rays_per_future",
               "readout_chunk", "inference_chunk"]
        for name in pos:
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"ModelConfig.image_size must be (h, w) > 0, got {self.image_size}")
        if not self.backbone_channels:
            raise ValueError("ModelConfig.backbone_channels must not be empty")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"ModelConfig.embed_dim={self.embed_dim} must be divisible by num_heads={self.num_heads}")
        if self.embed_dim % 2:
            raise ValueError(f"ModelConfig.embed_dim must be even (row/col positional embedding), got {self.embed_dim}")
        if self.render_placement not in ("encoder", "between"):
            raise ValueError(f"ModelConfig.render_placement must be 'encoder' or 'between', got {self.render_placement!r}")
        if self.render_placement == "encoder" and not 1 <= self.render_after_layer <= self.encoder_layers:
            raise ValueError(
                f"ModelConfig.render_after_layer={self.render_after_layer} must be in [1, encoder_layers={self.encoder_layers}]"
            )
        if self.loss not in ("ray_ce", "dvr"):
            raise ValueError(f"ModelConfig.loss must be 'ray_ce' or 'dvr', got {self.loss!r}")
        if self.ray_sampling not in ("uniform", "voxel", "mixed"):
            raise ValueError(f"ModelConfig.ray_sampling must be 'uniform', 'voxel' or 'mixed', got {self.ray_sampling!r}")
        if self.ray_voxel <= 0 or self.current_frame_weight < 0 or int(self.readout_window) < 0:
            raise ValueError("ModelConfig: ray_voxel must be > 0, current_frame_weight and readout_window >= 0")
        if self.null_logit and self.loss != "ray_ce":
            raise ValueError("ModelConfig.null_logit needs loss='ray_ce' (the DVR loss has no return class)")
        if not (self.occupancy_weight >= 0 and self.occupancy_range > 0):  # NaN fails too
            raise ValueError(f"ModelConfig: occupancy_weight must be >= 0 and occupancy_range > 0, got "
                             f"{self.occupancy_weight}, {self.occupancy_range}")
        if self.motion_features and self.render_placement != "encoder":
            raise ValueError("ModelConfig.motion_features compares two encoder outputs: it needs render_placement='encoder' "
                             "(with 'between' the current BEV is rendered and the previous one not)")
        if not (self.moving_weight >= 0 and math.isfinite(self.moving_weight)):
            raise ValueError(f"ModelConfig.moving_weight must be finite and >= 0, got {self.moving_weight}")
        if self.moving_weight > 0 and self.occupancy_weight <= 0:
            raise ValueError("ModelConfig.moving_weight weighs the column BCE: it needs occupancy_weight > 0")
        if self.occupancy_weight > 0 and self.loss != "ray_ce":
            raise ValueError("ModelConfig.occupancy_weight needs loss='ray_ce' (DVR reads its logits as densities)")
        if self.ray_step <= 0:
            raise ValueError(f"ModelConfig.ray_step must be positive, got {self.ray_step}")
        th = self.collision_threshold
        if isinstance(th, bool) or not isinstance(th, (int, float)) or not 0.0 < th < 1.0:  # NaN fails too
            raise ValueError(f"ModelConfig.collision_threshold must lie in (0, 1), got {self.collision_threshold}")
        for name in ("observed_collision_threshold", "observed_moving_collision_threshold"):
            oth = getattr(self, name)
            if oth is not None and (isinstance(oth, bool) or not isinstance(oth, (int, float)) or not 0.0 < oth < 1.0):
                raise ValueError(f"ModelConfig.{name} must lie in (0, 1) or be None, got {oth}")
        off = self.readout_null_offset
        try:
            values = [float(v) for v in (off if isinstance(off, (list, tuple)) else (off,))]
        except (TypeError, ValueError):
            values = [math.nan]
        if not values or not all(math.isfinite(v) for v in values):
            raise ValueError(f"ModelConfig.readout_null_offset must be finite (a number, or a non-empty tuple of "
                             f"numbers, one per future step), got {off}")
        if isinstance(off, (list, tuple)):  # a config read back from JSON holds a list
            self.readout_null_offset = tuple(values)


def preset(name: str, **overrides) -> ModelConfig:
    """Named sizes. "tiny": CI tests (a training step in a few ms); "cpu": the default,
    trained on 2 CPU cores; "gpu": a larger model for one GPU. `overrides` replace fields."""
    presets = {
        "tiny": dict(
            grid=ForecastGrid(bev_size=16, z_bins=4),
            image_size=(32, 48),
            embed_dim=16,
            backbone_channels=(8, 16),
            encoder_layers=2,
            render_after_layer=1,
            pillar_points=2,
            num_heads=2,
            tsa_points=2,
            render_groups=4,
            decoder_layers=1,
            decoder_points=2,
            rays_per_future=256,
        ),
        "cpu": dict(),
        "gpu": dict(
            grid=ForecastGrid(bev_size=128, z_bins=16),
            image_size=(128, 224),
            embed_dim=128,
            backbone_channels=(32, 64, 128, 256),
            encoder_layers=6,
            pillar_points=8,
            num_heads=8,
            tsa_points=4,
            render_after_layer=2,
            decoder_layers=6,
            rays_per_future=16384,
        ),
    }
    if name not in presets:
        raise ValueError(f"unknown ModelConfig preset {name!r}; known: {sorted(presets)}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"preset({name!r}): unknown ModelConfig field(s) {bad}")
    return ModelConfig(**{**presets[name], **overrides})

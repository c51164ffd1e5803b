"""ViDAR: History Encoder (+ Latent Rendering) -> Future Decoder -> occupancy head -> ray read-out.

    model = ViDAR(preset("cpu"))
    state = model.encode(images, intrinsics, cam_to_ego, lidar_to_ego, history_actions)
    state = model.step(state, action)              # one 0.5 s step, [B, 3] (dx, dy, dyaw)
    logits = model.occupancy(state)                # [B, Z, H, W]
    points, depth, valid = model.read_out(logits, directions)
    loss, stats = model.loss(batch)                # training
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from vidar_world import raycast
from vidar_world.model.attention import warp_bev
from vidar_world.model.backbone import Backbone
from vidar_world.model.config import ModelConfig
from vidar_world.model.decoder import FutureDecoder
from vidar_world.model.encoder import HistoryEncoder, MotionFeatures
from vidar_world.model.head import OccupancyHead
from vidar_world.model.losses import band_bins, changed_columns, column_bce_loss, dvr_loss, ray_ce_loss, sample_gt_rays, seen_obstacle_map


@dataclass
class BEVState:
    """The world model's state: the BEV features of the current frame, in its LiDAR coordinates.

    bev: `[B, C, H, W]` float32; lidar_to_ego: `[B, 4, 4]` (needed to warp by the next action).
    """

    bev: torch.Tensor
    lidar_to_ego: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.bev.shape[0])

    def repeat_interleave(self, k: int) -> "BEVState":
        """Each element k times in a row: `[B, ...]` -> `[B*k, ...]` (branching K futures per state)."""
        return BEVState(self.bev.repeat_interleave(k, 0), self.lidar_to_ego.repeat_interleave(k, 0))

    def index_select(self, idx) -> "BEVState":
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.bev.device)
        return BEVState(self.bev.index_select(0, idx), self.lidar_to_ego.index_select(0, idx))

    @staticmethod
    def cat(states: list) -> "BEVState":
        if not states:
            raise ValueError("BEVState.cat: empty list")
        return BEVState(torch.cat([s.bev for s in states], 0), torch.cat([s.lidar_to_ego for s in states], 0))

    def detach(self) -> "BEVState":
        return BEVState(self.bev.detach(), self.lidar_to_ego.detach())

    def to(self, device) -> "BEVState":
        return BEVState(self.bev.to(device), self.lidar_to_ego.to(device))


def _check_finite(name: str, t: torch.Tensor):
    if not torch.isfinite(t).all():
        raise ValueError(f"{name}: contains NaN or infinite values")


class ViDAR(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        self.config = cfg
        self.backbone = Backbone(cfg.backbone_channels, cfg.embed_dim)
        self.encoder = HistoryEncoder(cfg)
        self.decoder = FutureDecoder(cfg)
        self.head = OccupancyHead(cfg.embed_dim, cfg.grid.z_bins)
        self.motion = MotionFeatures(cfg.embed_dim) if cfg.motion_features else None
        if cfg.null_logit:
            self.null = nn.Parameter(torch.zeros(()))  # "no return inside the volume" (a ray's extra class)

    # ---------------------------------------------------------------- inputs
    def _check_history(self, images, intrinsics, cam_to_ego, lidar_to_ego, history_actions):
        cfg = self.config
        if images.dim() != 6 or images.shape[3] != 3:
            raise ValueError(f"encode: images must be [B, H, {cfg.num_cameras}, 3, h, w], got {tuple(images.shape)}")
        B, H, Ncam = images.shape[:3]
        if Ncam != cfg.num_cameras:
            raise ValueError(f"encode: expected {cfg.num_cameras} cameras, images have {Ncam} (shape {tuple(images.shape)})")
        if tuple(images.shape[-2:]) != cfg.image_size:
            raise ValueError(f"encode: images are {tuple(images.shape[-2:])}, the model expects image_size {cfg.image_size}")
        if tuple(intrinsics.shape) != (B, Ncam, 3, 3):
            raise ValueError(f"encode: intrinsics must be [B={B}, {Ncam}, 3, 3], got {tuple(intrinsics.shape)}")
        if tuple(cam_to_ego.shape) != (B, Ncam, 4, 4):
            raise ValueError(f"encode: cam_to_ego must be [B={B}, {Ncam}, 4, 4], got {tuple(cam_to_ego.shape)}")
        if tuple(lidar_to_ego.shape) != (B, 4, 4):
            raise ValueError(f"encode: lidar_to_ego must be [B={B}, 4, 4], got {tuple(lidar_to_ego.shape)}")
        if tuple(history_actions.shape) != (B, H - 1, 3):
            raise ValueError(f"encode: history_actions must be [B={B}, H-1={H - 1}, 3], got {tuple(history_actions.shape)}")
        for name, t in (("images", images), ("intrinsics", intrinsics), ("cam_to_ego", cam_to_ego),
                        ("lidar_to_ego", lidar_to_ego), ("history_actions", history_actions)):
            _check_finite(f"encode: {name}", t)

    # ---------------------------------------------------------------- API
    def encode(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
               lidar_to_ego: torch.Tensor, history_actions: torch.Tensor) -> BEVState:
        """History -> state of the current (last history) frame.

        `images [B, H, 6, 3, h, w]` float in [0, 1], `intrinsics [B, 6, 3, 3]`, `cam_to_ego [B, 6, 4, 4]`,
        `lidar_to_ego [B, 4, 4]`, `history_actions [B, H-1, 3]` (action k: ego-motion frame k -> k+1).
        Frames are encoded oldest first, each attending to the previous frame's BEV aligned by the
        action between them. Earlier frames run without grad unless `config.history_grad`
        (BEVFormer's recipe: the gradient reaches the backbone through the current frame).
        """
        self._check_history(images, intrinsics, cam_to_ego, lidar_to_ego, history_actions)
        n = self.config.inference_chunk
        if not torch.is_grad_enabled() and images.shape[0] > n:
            # Inference at large batch (the env at 64): chunks bound the attention temporaries.
            parts = [self._encode(images[s:s + n], intrinsics[s:s + n], cam_to_ego[s:s + n], lidar_to_ego[s:s + n],
                                  history_actions[s:s + n]) for s in range(0, images.shape[0], n)]
            return BEVState.cat(parts)
        return self._encode(images, intrinsics, cam_to_ego, lidar_to_ego, history_actions)

    def _encode(self, images, intrinsics, cam_to_ego, lidar_to_ego, history_actions) -> BEVState:
        # collate's permute leaves images channels-last in memory; convs would then return
        # channels-last features, so make them plain contiguous once here.
        images = images.contiguous()
        B, H = images.shape[:2]
        hw = tuple(images.shape[-2:])
        prev = before = None
        for h in range(H):
            last = h == H - 1
            with torch.set_grad_enabled(torch.is_grad_enabled() and (last or self.config.history_grad)):
                feats = self.backbone(images[:, h].flatten(0, 1))
                feats = feats.reshape(B, self.config.num_cameras, *feats.shape[1:])
                action = history_actions[:, h - 1] if h > 0 else None
                before, prev = prev, self.encoder(feats, intrinsics, cam_to_ego, lidar_to_ego, hw, prev, action)
        if self.config.render_placement == "between":
            prev = self.encoder.render(prev)
        if self.motion is not None:
            warped = torch.zeros_like(prev) if before is None else warp_bev(before, history_actions[:, -1], lidar_to_ego,
                                                                            self.config.grid)
            prev = self.motion(prev, warped)
        return BEVState(prev, lidar_to_ego)

    def encode_batch(self, batch) -> BEVState:
        """`encode` on a `vidar_world.clip.Batch`."""
        return self.encode(batch.images, batch.intrinsics, batch.cam_to_ego, batch.lidar_to_ego, batch.history_actions)

    def step(self, state: BEVState, action: torch.Tensor) -> BEVState:
        """One 0.5 s decoder step. `action [B, 3]` = ego-motion (dx, dy, dyaw) from the state's frame
        to the next, in the state's ego frame. Returns the next frame's state."""
        action = torch.as_tensor(action, dtype=state.bev.dtype, device=state.bev.device)
        if tuple(action.shape) != (state.batch_size, 3):
            raise ValueError(f"step: action must be [B={state.batch_size}, 3], got {tuple(action.shape)}")
        _check_finite("step: action", action)
        n = self.config.inference_chunk
        if not torch.is_grad_enabled() and state.batch_size > n:
            bev = torch.cat([self.decoder(state.bev[s:s + n], action[s:s + n], state.lidar_to_ego[s:s + n])
                             for s in range(0, state.batch_size, n)], 0)
        else:
            bev = self.decoder(state.bev, action, state.lidar_to_ego)
        return BEVState(bev, state.lidar_to_ego)

    def occupancy(self, state: BEVState) -> torch.Tensor:
        """State -> occupancy logits `[B, Z, H, W]` over the forecast volume."""
        return self.head(state.bev)

    def readout_threshold(self, step: int | None = None) -> float | None:
        """The peak logit a ray needs to return at future `step` (1 = the first decoder step after the history
        was encoded): the learned null logit plus `config.readout_null_offset` (its entry for `step` where it
        is per step) if the model has one, and/or `config.readout_min_logit`, whichever is higher; None when
        neither is set. `step` may be left out only where the offset is one number."""
        ts = []
        if self.config.null_logit:
            off = self.config.readout_null_offset
            if isinstance(off, tuple):
                if step is None or int(step) < 1:
                    raise ValueError(f"readout_threshold: the read-out offset is per future step {off}; pass step >= 1, "
                                     f"got {step}")
                off = off[min(int(step), len(off)) - 1]
            ts.append(float(self.null.detach()) + float(off))
        if self.config.readout_min_logit is not None:
            ts.append(float(self.config.readout_min_logit))
        return max(ts) if ts else None

    def read_out(self, logits: torch.Tensor, directions: torch.Tensor, step: int | None = None):
        """Argmax along rays from the LiDAR at the origin -> `(points [B, N, 3], depth [B, N], valid [B, N])`.
        `directions [B, N, 3]` or `[N, 3]`; `step`: the future step the logits are of (see `readout_threshold`).
        Validity rule: see `vidar_world.raycast.read_out`, with `readout_threshold(step)` as its `min_logit`
        and `config.readout_window` as its soft-argmax window."""
        cfg = self.config
        return raycast.read_out(logits, torch.as_tensor(directions, device=logits.device), cfg.grid, cfg.ray_step,
                                self.readout_threshold(step), cfg.readout_chunk, cfg.readout_window)

    # ---------------------------------------------------------------- training
    def loss(self, batch, num_train_futures: int = 3, generator: torch.Generator | None = None,
             log_futures: bool = False):
        """Training loss on a `Batch` -> `(loss scalar, stats dict of floats)`.

        Rolls out the logged future actions up to future s, drawn uniformly from the first
        `num_train_futures` (from `generator`), and supervises F_s alone. Steps 1..s keep their
        graph (F_s depends on the encoder through F_1..F_{s-1}, so the gradient of the supervised
        future reaches the decoder at every step, the encoder and the image backbone). That is
        the paper's memory trick without cutting the autoregressive chain.

        `log_futures=True` also scores the other futures without grad (`loss_t{k}` in stats),
        rolling on past s: that costs up to a third of a step, so the training loop asks for it
        on logging steps only. The random draws are the same either way (the GT rays of every
        future are drawn), so a run's numbers do not depend on how often it logs.
        """
        cfg = self.config
        F_avail = batch.future_actions.shape[1]
        T = min(int(num_train_futures), F_avail)
        if T < 1:
            raise ValueError(f"loss: need >= 1 future, batch has {F_avail}, num_train_futures={num_train_futures}")
        _check_finite("loss: future_actions", batch.future_actions)
        s = int(torch.randint(T, (1,), generator=generator).item())
        draw = lambda pts, val: sample_gt_rays(pts, val, cfg.grid, cfg.rays_per_future, generator, cfg.ray_sampling,
                                               cfg.ray_voxel, outside=cfg.null_logit)
        gt = [draw(batch.future_points[:, t], batch.future_valid[:, t]) for t in range(T)]
        state = self.encode_batch(batch)
        loss_fn = ray_ce_loss if cfg.loss == "ray_ce" else dvr_loss
        null = self.null if cfg.null_logit else None
        stats, aux = {"supervised_future": float(s + 1)}, None
        bins = band_bins(cfg.grid, batch.lidar_to_ego) if cfg.occupancy_weight > 0 else None
        offset = null.detach() if null is not None else 0.0  # the BCE moves the logits, not the return decision

        seen0 = None
        if bins is not None and cfg.moving_weight > 0:  # the current sweep's map, against which a future's changes show
            seen0 = seen_obstacle_map(batch.history_points[:, -1], batch.history_valid[:, -1], batch.lidar_to_ego,
                                      cfg.grid, max_range=cfg.occupancy_range)

        def supervise(logits, points, valid, rays, mask, inside, name, t=0):
            term = loss_fn(logits, rays, mask, cfg.grid, cfg.ray_step, null, inside)
            stats[name] = float(term.detach())
            if bins is not None:
                target, labeled = seen_obstacle_map(points, valid, batch.lidar_to_ego, cfg.grid, max_range=cfg.occupancy_range)
                weight = None
                if seen0 is not None and t > 0:  # moving traffic: where cars arrive and the places they leave
                    changed = changed_columns(*seen0, target, labeled, batch.future_actions[:, :t], batch.lidar_to_ego, cfg.grid)
                    weight = 1.0 + cfg.moving_weight * changed.float()
                    stats[name.replace("loss", "changed")] = float(changed.sum() / labeled.sum().clamp_min(1))
                occ = column_bce_loss(logits, target, labeled, bins, offset, weight)
                stats[name.replace("loss", "occ")] = float(occ.detach())
                term = term + cfg.occupancy_weight * occ
            return term

        if cfg.current_frame_weight > 0:
            # The official recipe's auxiliary supervision on the current frame: the encoder's BEV read
            # out against the current sweep, so geometry reaches the encoder directly.
            pts, val = batch.history_points[:, -1], batch.history_valid[:, -1]
            aux = supervise(self.occupancy(state), pts, val, *draw(pts, val), "loss_t0")
        if cfg.supervise_all_futures:
            s = T - 1  # every future keeps its graph and joins the loss (the paper's costlier alternative)
            stats["supervised_future"] = 0.0
        terms = []
        for t in range(T if log_futures else s + 1):
            with torch.set_grad_enabled(torch.is_grad_enabled() and t <= s):
                state = self.step(state, batch.future_actions[:, t])
            rays, mask, inside = gt[t]
            if t == s or cfg.supervise_all_futures:
                terms.append(supervise(self.occupancy(state), batch.future_points[:, t], batch.future_valid[:, t],
                                       rays, mask, inside, f"loss_t{t + 1}", t + 1))
                stats["rays"] = float(mask.sum())
            elif log_futures:
                with torch.no_grad():
                    stats[f"loss_t{t + 1}"] = float(loss_fn(self.occupancy(state.detach()), rays, mask, cfg.grid,
                                                            cfg.ray_step, null, inside))
        loss = terms[0] if len(terms) == 1 else torch.stack(terms).mean()
        if aux is not None:
            loss = loss + cfg.current_frame_weight * aux
        stats["loss"] = float(loss.detach())
        return loss, stats

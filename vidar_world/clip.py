"""The clip: what every data source produces and every consumer reads.

A clip is H history frames (6 camera images each, with calibration and ego
poses) followed by F future frames (LiDAR only, plus the logged actions).
SynthTown and the nuScenes reader both produce `Clip`; `collate` turns a list
of clips into a torch `Batch` for the model.

Frames are indexed 0 .. H+F-1; frame H-1 is "now". `actions[k]` is the
ego-motion from frame k to frame k+1 (see `geometry`), so
`actions[:H-1]` are the history actions and `actions[H-1:]` the future ones.
LiDAR points of each frame are in that frame's own LiDAR coordinates; rays with
no return are kept as padding with `valid = False`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from .geometry import KEYFRAME_DT

NUM_CAMERAS = 6
PER_FRAME_META = ("sample_tokens", "timestamps_us")  # meta lists with one entry per frame (nuScenes clips)
CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


@dataclass
class Clip:
    images: np.ndarray  # [H, 6, h, w, 3] uint8
    intrinsics: np.ndarray  # [6, 3, 3] float32, pixel units; pixel (row i, col j) has its centre at (u, v) = (j + 0.5, i + 0.5)
    cam_to_ego: np.ndarray  # [6, 4, 4] float32, camera frame is OpenCV (x right, y down, z forward)
    lidar_to_ego: np.ndarray  # [4, 4] float32, LiDAR frame axes as ego (x fwd, y left, z up)
    ego_poses: np.ndarray  # [H+F, 4, 4] float64, world-from-ego
    history_points: np.ndarray  # [H, N, 3] float32, own LiDAR frame
    history_valid: np.ndarray  # [H, N] bool
    future_points: np.ndarray  # [F, N, 3] float32, own LiDAR frame
    future_valid: np.ndarray  # [F, N] bool
    actions: np.ndarray  # [H+F-1, 3] float32, (dx, dy, dyaw) from frame k to k+1
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-able provenance (town seed, start time, ...)

    @property
    def num_history(self) -> int:
        return int(self.images.shape[0])

    @property
    def num_future(self) -> int:
        return int(self.future_points.shape[0])

    @property
    def history_actions(self) -> np.ndarray:
        return self.actions[: self.num_history - 1]

    @property
    def future_actions(self) -> np.ndarray:
        return self.actions[self.num_history - 1 :]

    @property
    def now(self) -> float:
        """World time (s) of the last history frame: `meta["start_time"]` (SynthTown's first frame; 0 when absent)
        plus the history's keyframe steps."""
        return float(self.meta.get("start_time", 0.0)) + KEYFRAME_DT * (self.num_history - 1)

    def current_speed(self) -> float:
        """dx of the last history step (m per 0.5 s), or of the first future step for a 1-frame history."""
        return float(self.history_actions[-1][0] if self.num_history > 1 else self.future_actions[0][0])

    def with_future(self, actions: np.ndarray, points: np.ndarray, valid: np.ndarray) -> "Clip":
        """The clip driven differently from its now: future actions `[F, 3]` and future LiDAR `[F, N, 3]`, `[F, N]`
        replaced (`meta["counterfactual"]` marks it)."""
        return Clip(**{**self.__dict__, "actions": np.concatenate([self.history_actions, actions]).astype(np.float32),
                       "future_points": np.asarray(points, np.float32), "future_valid": np.asarray(valid, bool),
                       "meta": {**self.meta, "counterfactual": True}}).validate()

    def last_history(self, h: int) -> "Clip":
        """The same clip with only its last `h` history frames: the same "now" and the same future, so that
        histories of different lengths are compared on the same scenes. The meta follows the new first frame:
        SynthTown's `start_time` (from which `true_future` replays the clip), nuScenes' window `start` and its
        per-frame lists (`sample_tokens`, `timestamps_us`); `history_cut` counts the frames dropped (a SynthTown
        clip is then no longer `town.clip(index)` of a world with `num_history` frames)."""
        H = self.num_history
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or not 1 <= h <= H:
            raise ValueError(f"Clip.last_history: h must be an integer in [1, {H}], got {h!r}")
        cut = H - int(h)
        if cut == 0:
            return self
        meta = {k: v[cut:] if k in PER_FRAME_META else v for k, v in self.meta.items()}
        if "start_time" in meta:
            meta["start_time"] = float(meta["start_time"]) + cut * KEYFRAME_DT
        if "start" in meta:
            meta["start"] = int(meta["start"]) + cut
        if "num_history" in meta:
            meta["num_history"] = int(h)
        meta["history_cut"] = int(meta.get("history_cut", 0)) + cut
        return Clip(images=self.images[cut:], intrinsics=self.intrinsics, cam_to_ego=self.cam_to_ego,
                    lidar_to_ego=self.lidar_to_ego, ego_poses=self.ego_poses[cut:], history_points=self.history_points[cut:],
                    history_valid=self.history_valid[cut:], future_points=self.future_points,
                    future_valid=self.future_valid, actions=self.actions[cut:], meta=meta)

    def validate(self) -> "Clip":
        """Check shapes, dtypes and finiteness; raise `ValueError` naming the field."""
        H = self.images.shape[0] if self.images.ndim == 5 else -1
        F = self.future_points.shape[0] if self.future_points.ndim == 3 else -1

        def need(name, arr, shape, dtype=None):
            arr = np.asarray(arr)
            if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
                raise ValueError(f"Clip.{name}: expected shape {tuple('?' if s is None else s for s in shape)}, got {arr.shape}")
            if dtype is not None and arr.dtype != dtype:
                raise ValueError(f"Clip.{name}: expected dtype {np.dtype(dtype)}, got {arr.dtype}")
            if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
                raise ValueError(f"Clip.{name}: contains NaN or infinite values")

        if H < 1:
            raise ValueError(f"Clip.images: expected [H, {NUM_CAMERAS}, h, w, 3] uint8 with H >= 1, got {self.images.shape}")
        need("images", self.images, (H, NUM_CAMERAS, None, None, 3), np.uint8)
        need("intrinsics", self.intrinsics, (NUM_CAMERAS, 3, 3))
        need("cam_to_ego", self.cam_to_ego, (NUM_CAMERAS, 4, 4))
        need("lidar_to_ego", self.lidar_to_ego, (4, 4))
        need("ego_poses", self.ego_poses, (H + max(F, 0), 4, 4))
        N = self.history_points.shape[1] if self.history_points.ndim == 3 else None
        need("history_points", self.history_points, (H, N, 3))
        need("history_valid", self.history_valid, (H, N), np.bool_)
        need("future_points", self.future_points, (F, None, 3))
        need("future_valid", self.future_valid, (F, self.future_points.shape[1]), np.bool_)
        need("actions", self.actions, (H + F - 1, 3))
        return self


@dataclass
class Batch:
    """A batch of clips as float32 torch tensors (B = batch size)."""

    images: torch.Tensor  # [B, H, 6, 3, h, w] float32 in [0, 1]
    intrinsics: torch.Tensor  # [B, 6, 3, 3]
    cam_to_ego: torch.Tensor  # [B, 6, 4, 4]
    lidar_to_ego: torch.Tensor  # [B, 4, 4]
    history_actions: torch.Tensor  # [B, H-1, 3]
    future_actions: torch.Tensor  # [B, F, 3]
    future_points: torch.Tensor  # [B, F, N, 3]
    future_valid: torch.Tensor  # [B, F, N] bool
    history_points: torch.Tensor  # [B, H, N_h, 3]
    history_valid: torch.Tensor  # [B, H, N_h] bool

    def to(self, device) -> "Batch":
        return Batch(**{k: v.to(device) for k, v in self.__dict__.items()})

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    def last_history(self, h: int) -> "Batch":
        """The same batch with only its last `h` history frames (and the actions between them)."""
        H = int(self.images.shape[1])
        if not 1 <= h <= H:
            raise ValueError(f"Batch.last_history: h must be in [1, {H}], got {h}")
        return Batch(**{**self.__dict__, "images": self.images[:, H - h:],
                        "history_actions": self.history_actions[:, H - h:],
                        "history_points": self.history_points[:, H - h:], "history_valid": self.history_valid[:, H - h:]})


def _pad_points(arrays: list[np.ndarray], valids: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n = max(a.shape[1] for a in arrays)
    pts = np.zeros((len(arrays), arrays[0].shape[0], n, 3), np.float32)
    val = np.zeros((len(arrays), arrays[0].shape[0], n), bool)
    for i, (a, v) in enumerate(zip(arrays, valids)):
        pts[i, :, : a.shape[1]] = a
        val[i, :, : a.shape[1]] = v
    return pts, val


def collate(clips: list[Clip]) -> Batch:
    """Stack clips (same H, F and image size) into a `Batch`; point clouds are padded to the largest N."""
    if not clips:
        raise ValueError("collate: empty list of clips")
    H, F = clips[0].num_history, clips[0].num_future
    for c in clips:
        if (c.num_history, c.num_future) != (H, F) or c.images.shape != clips[0].images.shape:
            raise ValueError(
                f"collate: clips differ in history/future/image size: {(c.num_history, c.num_future, c.images.shape)} vs {(H, F, clips[0].images.shape)}"
            )
    fp, fv = _pad_points([c.future_points for c in clips], [c.future_valid for c in clips])
    hp, hv = _pad_points([c.history_points for c in clips], [c.history_valid for c in clips])
    t = lambda x: torch.from_numpy(np.ascontiguousarray(np.stack(x))).float()
    images = torch.from_numpy(np.stack([c.images for c in clips])).permute(0, 1, 2, 5, 3, 4).float().div_(255.0)
    return Batch(
        images=images,
        intrinsics=t([c.intrinsics for c in clips]),
        cam_to_ego=t([c.cam_to_ego for c in clips]),
        lidar_to_ego=t([c.lidar_to_ego for c in clips]),
        history_actions=t([c.history_actions for c in clips]).reshape(len(clips), H - 1, 3),
        future_actions=t([c.future_actions for c in clips]).reshape(len(clips), F, 3),
        future_points=torch.from_numpy(fp),
        future_valid=torch.from_numpy(fv),
        history_points=torch.from_numpy(hp),
        history_valid=torch.from_numpy(hv),
    )

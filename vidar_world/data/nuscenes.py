"""Reader for folders in the nuScenes layout -> `Clip`s in this project's conventions.

Layout (what nuScenes ships, and what `nuscenes_writer` writes)::

    <root>/<version>/scene.json, sample.json, sample_data.json, ego_pose.json,
                     calibrated_sensor.json, sensor.json (+ log.json, map.json, ...)
    <root>/samples/CAM_FRONT/*.jpg ... samples/CAM_BACK_RIGHT/*.jpg
    <root>/samples/LIDAR_TOP/*.pcd.bin     5 float32 per point: x, y, z, intensity, ring

The tables are read directly (no nuscenes-devkit). Only keyframes (`sample`s,
2 Hz) are used: a clip is `num_history + num_future` consecutive keyframes of
one scene; the history frames carry the six camera images, every frame its
LIDAR_TOP sweep. Not read: the sweeps between keyframes (`is_key_frame` false),
radar, intensity and ring, annotations, CAN bus, maps.

Conventions (see `vidar_world.geometry` and `vidar_world.clip`):

- nuScenes rotations are `(w, x, y, z)` quaternions; a 3x3 rotation matrix (as
  some nuScenes-layout datasets of other rigs store it) is accepted too
  (`rotation_matrix`). `calibrated_sensor` maps sensor -> ego, `ego_pose` maps
  ego -> global.
- Cameras: the nuScenes camera frame is OpenCV's (x right, y down, z forward),
  like ours; `intrinsics` is its `camera_intrinsic` with one shift: nuScenes
  (OpenCV) puts pixel centres at integer coordinates, this project at `j + 0.5`
  (pixel j covers `[j, j + 1)`, see `resize`), so `cx, cy` gain 0.5
  (`PIXEL_CENTER_SHIFT`); then scaled if images are resized.
- Camera extrinsics use each camera's own ego pose. The six cameras fire at
  their own times, up to ~45 ms before the LiDAR keyframe, and the car moves
  (~0.4 m at 9 m/s). As nuscenes-devkit's `map_pointcloud_to_image` and
  BEVFormer / ViDAR's `obtain_sensor2top` do, the chain is
  camera -> ego at the camera's time -> global -> ego at the LiDAR's time:
  `cam_to_ego = inv(E_lidar) @ E_cam @ C_cam`. So `Clip.cam_to_ego` is the
  camera's pose in the ego frame *of the current LiDAR sweep*, and
  `inv(cam_to_ego) @ lidar_to_ego` (what the model projects with) is the
  devkit's lidar -> camera transform. The Clip has one `cam_to_ego` per camera,
  taken at the current frame and used for every history frame; on a car at
  steady speed the earlier frames' chains are the same (the trigger offsets are
  fixed), a speed change of dv between frames moves a camera by dv * dt
  (1 m/s x 45 ms = 4.5 cm).
- LiDAR: nuScenes' LIDAR_TOP frame has x right, y forward, z up, mounted with
  a small calibration tilt. Our Clip promises LiDAR axes equal to the ego's
  (x forward, y left, z up). We therefore rotate every sweep by the *full*
  calibrated rotation (sensor -> ego axes) and keep only the mount translation
  in `lidar_to_ego`: points stay centred at the sensor, their axes are exactly
  the ego's, and `lidar_to_ego` is a pure translation. The axis swap itself
  (`NUSCENES_LIDAR_AXES`) is part of that rotation; the writer puts it back.
- Ego pose of a frame: the ego_pose of its LIDAR_TOP sample_data.
- Calibration of a clip: that of the current frame (`num_history - 1`);
  nuScenes calibrations are constant within a scene.
- Actions: `geometry.actions_from_poses` on the keyframe ego poses.
- Points keep the file's order (point i of a frame is row i of its `.pcd.bin`);
  frames are padded to the clip's largest sweep with `valid = False`. Returns
  within the devkit's `remove_close(1.0)` box of the sensor (|x| < 1 m and
  |y| < 1 m in the LIDAR_TOP frame: the car's own roof and body, 24% of a real
  sweep) are `valid = False` too, so they reach neither the loss nor the env.

Splits: `split="all"` takes every scene. Other names come from
`<root>/<version>/splits.json` (`{"train": [scene names], ...}`, which the
writer writes); without one, only the official versions have lists: v1.0-mini
its 10-scene mini_train / mini_val (built in, also as "train" / "val"),
v1.0-trainval nuscenes-devkit's `create_splits_scenes()` when that package is
installed (those lists are not copied here), v1.0-test "test" = every scene.
`default_eval_split` picks what `vidar-world evaluate` scores by default.

The parsed index can be cached (`NuScenesIndex.load(cache_dir=...)`) as JSON,
which cannot run code; a damaged cache file is rebuilt with a warning.

Modules: `nuscenes_tables` reads the JSON tables and their fields (rotations,
poses, intrinsics; errors that name the file, token and key) and the split
lists; `nuscenes_index` reduces them to the keyframe index and caches it; this
module reads the sensor files and turns them into clips. Every public name of
the other two is importable from here too.
"""
from __future__ import annotations

import os

import numpy as np
import torch
from PIL import Image

from vidar_world.clip import CAMERA_NAMES, NUM_CAMERAS, Clip
from vidar_world.data.nuscenes_index import (  # noqa: F401  (re-exported: the reader's public names live here)
    INDEX_CACHE_FORMAT,
    INDEX_CACHE_VERSION,
    NuScenesIndex,
    Scene,
    SensorFile,
)
from vidar_world.data.nuscenes_tables import (  # noqa: F401  (re-exported, as above)
    LIDAR_CHANNEL,
    MINI_SPLITS,
    OFFICIAL_VERSIONS,
    REQUIRED_TABLES,
    ROTATION_TOLERANCE,
    available_versions,
    default_eval_split,
    load_table,
    matrix_to_quaternion,
    pose_matrix,
    quaternion_to_matrix,
    resolve_version,
    rigid_inverse,
    rotation_matrix,
    scene_splits,
)
from vidar_world.data.resize import scale_intrinsics
from vidar_world.geometry import actions_from_poses

PCD_FIELDS = 5  # x, y, z, intensity, ring (float32 each)
# p_ours = NUSCENES_LIDAR_AXES @ p_nuscenes for an ideally mounted LIDAR_TOP:
# nuScenes (x right, y forward, z up) -> ours (x forward, y left, z up).
NUSCENES_LIDAR_AXES = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
# cx, cy (ours) = cx, cy (nuScenes) + 0.5: integer pixel centres -> centres at j + 0.5.
PIXEL_CENTER_SHIFT = 0.5
# nuscenes-devkit's LidarPointCloud.remove_close(radius): |x| < r and |y| < r in the sensor frame
# (a box, not a ball), with r = 1.0 m as the devkit's from_file_multisweep default.
NEAR_RETURN_RADIUS = 1.0


# ----------------------------------------------------------------------------- sensor files


def near_sensor_mask(points: np.ndarray, radius: float = NEAR_RETURN_RADIUS) -> np.ndarray:
    """`[N, >=2]` points in the LIDAR_TOP sensor frame -> `[N]` bool: within the devkit's
    `remove_close(radius)` box (|x| < radius and |y| < radius). `radius <= 0` marks none."""
    if radius <= 0:
        return np.zeros(len(points), bool)
    return (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)


def read_pcd_bin(path: str, where: str = "") -> np.ndarray:
    """A nuScenes `.pcd.bin` -> `[N, 5]` float32 (x, y, z, intensity, ring) in the file's sensor frame."""
    suffix = f" ({where})" if where else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"LiDAR file {path} does not exist{suffix}")
    size = os.path.getsize(path)
    stride = 4 * PCD_FIELDS
    if size == 0 or size % stride:
        raise ValueError(
            f"LiDAR file {path} is truncated or corrupt{suffix}: {size} bytes is not a positive multiple of "
            f"{stride} ({PCD_FIELDS} float32 per point: x, y, z, intensity, ring)"
        )
    pts = np.fromfile(path, dtype="<f4").reshape(-1, PCD_FIELDS)
    if not np.all(np.isfinite(pts[:, :3])):
        raise ValueError(f"LiDAR file {path} has NaN or infinite coordinates{suffix}")
    return pts


def read_jpeg(path: str, size: tuple[int, int] | None = None, where: str = "") -> tuple[np.ndarray, tuple[int, int]]:
    """Read an image -> (`[h, w, 3]` uint8, original `(H, W)`); resized to `size = (h, w)` if given.

    With `size`, the JPEG decoder's DCT scaling (`Image.draft`, 1/2 .. 1/8) does
    most of the reduction and PIL's antialiased resize the rest; the `box`
    argument keeps the exact scale when the draft size was rounded up, so the
    intrinsics from `resize.scale_intrinsics(K, (H, W), size)` stay correct.
    """
    suffix = f" ({where})" if where else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image file {path} does not exist{suffix}")
    try:
        with Image.open(path) as img:
            W, H = img.size
            if size is None or tuple(size) == (H, W):
                return np.asarray(img.convert("RGB")), (H, W)
            h, w = size
            img.draft("RGB", (w, h))
            dw, _ = img.size
            # draft reduces by 2^k and rounds the size up: the decoded image covers W / s of it exactly.
            scale = W / dw if dw else 1.0
            box = (0.0, 0.0, W / scale, H / scale)
            out = img.convert("RGB").resize((w, h), Image.BILINEAR, box=box)
            return np.asarray(out), (H, W)
    except (OSError, SyntaxError) as e:  # PIL raises these on truncated / non-image files
        raise ValueError(f"image file {path} cannot be decoded{suffix}: {e}") from None


# ----------------------------------------------------------------------------- dataset


def _pad(clouds: list[np.ndarray], valids: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Frames of `[N_k, 3]` points and `[N_k]` validity -> `[K, max N_k, 3]`, `[K, max N_k]` (padding invalid)."""
    n = max(len(c) for c in clouds)
    pts = np.zeros((len(clouds), n, 3), np.float32)
    valid = np.zeros((len(clouds), n), bool)
    for i, (c, v) in enumerate(zip(clouds, valids)):
        pts[i, : len(c)] = c
        valid[i, : len(c)] = v
    return pts, valid


class NuScenesDataset(torch.utils.data.Dataset):
    """Keyframe clips from a nuScenes-layout folder, as `Clip` (use `clip.collate` as collate_fn).

    Args:
        root: the folder holding `<version>/` and `samples/`.
        version: e.g. "v1.0-mini", "v1.0-trainval", "v1.0-synthtown-mini"; None = the only one present.
        split: "all", or a split name (see the module docstring).
        num_history, num_future: frames with cameras, LiDAR-only future frames.
        stride: keyframes between the starts of consecutive clips of a scene.
        image_size: `(h, w)` to decode images at (intrinsics scaled to match), None = as stored.
        skip_short: skip scenes with fewer than `num_history + num_future` keyframes
            instead of raising `ValueError`.
        cache_dir: keep the parsed table index there (`NuScenesIndex.load`), None = parse every time.
        near_radius: returns with |x| and |y| below this in the LIDAR_TOP frame are marked invalid
            (`near_sensor_mask`, the devkit's `remove_close`); 0 keeps them.

    Item `i` is the `i`-th window over the split's scenes in table order.
    Missing or broken files raise when the clip that needs them is read, naming
    the file and the sample_data token.
    """

    def __init__(
        self,
        root: str,
        version: str | None = None,
        split: str = "all",
        num_history: int = 2,
        num_future: int = 6,
        stride: int = 1,
        image_size: tuple[int, int] | None = None,
        skip_short: bool = False,
        cache_dir: str | None = None,
        near_radius: float = NEAR_RETURN_RADIUS,
    ):
        if num_history < 1 or num_future < 0 or stride < 1:
            raise ValueError(f"NuScenesDataset: need num_history >= 1, num_future >= 0, stride >= 1; got {num_history}, {num_future}, {stride}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) <= 0):
            raise ValueError(f"NuScenesDataset: image_size must be (h, w) > 0, got {image_size}")
        if not np.isfinite(near_radius) or near_radius < 0:
            raise ValueError(f"NuScenesDataset: near_radius must be a finite number >= 0, got {near_radius}")
        self.index = NuScenesIndex.load(root, version, cache_dir)
        self.root, self.version = self.index.root, self.index.version
        self.num_history, self.num_future, self.stride = num_history, num_future, stride
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.near_radius = float(near_radius)
        self.split = split

        if split == "all":
            names = list(self.index.scenes)
        else:
            splits, source = scene_splits(self.root, self.version, list(self.index.scenes))
            if split not in splits:
                raise ValueError(f"NuScenesDataset: unknown split {split!r} for {self.index.vdir}; known: "
                                 f"{sorted(splits) + ['all']} (split lists: {source})")
            wanted = set(splits[split])
            names = [n for n in self.index.scenes if n in wanted]
            if not names:
                have = list(self.index.scenes)
                raise ValueError(
                    f"NuScenesDataset: split {split!r} names no scene of {self.index.vdir} (split lists: {source}; "
                    f"the folder's scenes: {have[:5]}{' ...' if len(have) > 5 else ''}); "
                    f"write {os.path.join(self.index.vdir, 'splits.json')} to choose them, or use split 'all'"
                )
        need = num_history + num_future
        self.windows: list[tuple[str, int]] = []
        self.skipped: list[str] = []
        for name in names:
            scene = self.index.scenes[name]
            n = len(scene.samples)
            if n < need:
                if skip_short:
                    self.skipped.append(name)
                    continue
                raise ValueError(
                    f"NuScenesDataset: scene {name} (token {scene.token}) has {n} keyframes, fewer than "
                    f"num_history + num_future = {need}; pass skip_short=True to skip short scenes"
                )
            self.windows.extend((name, s) for s in range(0, n - need + 1, stride))
        self.scene_names = [n for n in names if n not in self.skipped]

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> Clip:
        if not -len(self) <= i < len(self):
            raise IndexError(f"NuScenesDataset: index {i} out of range for {len(self)} clips")
        name, start = self.windows[i]
        return self.read_clip(name, start)

    def read_clip(self, scene_name: str, start: int = 0) -> Clip:
        """The clip of keyframes `start .. start + H + F - 1` of a scene."""
        idx = self.index
        if scene_name not in idx.scenes:
            raise ValueError(f"{idx.vdir}: no scene named {scene_name!r}")
        scene = idx.scenes[scene_name]
        H, F = self.num_history, self.num_future
        tokens = scene.samples[start : start + H + F]
        if len(tokens) < H + F:
            raise ValueError(f"scene {scene_name} (token {scene.token}): no {H + F} keyframes from index {start}")
        now = tokens[H - 1]

        def where(f: SensorFile, tok: str, ch: str) -> str:
            return f"sample_data {f.token}, sample {tok}, {ch}, scene {scene_name}"

        # Calibration of the current frame. Each camera's extrinsic goes through its own ego pose
        # (module docstring): camera -> ego at the camera's time -> global -> ego at the LiDAR's time.
        lidar_now = idx.sensor_file(now, LIDAR_CHANNEL, scene)
        ego_at_lidar_from_global = rigid_inverse(idx.ego_pose(lidar_now))
        intrinsics = np.zeros((NUM_CAMERAS, 3, 3), np.float64)
        cam_to_ego = np.zeros((NUM_CAMERAS, 4, 4), np.float64)
        cam_offsets_us = []
        for c, ch in enumerate(CAMERA_NAMES):
            f = idx.sensor_file(now, ch, scene)
            K = idx.intrinsic(f)
            intrinsics[c] = K
            intrinsics[c, :2, 2] += PIXEL_CENTER_SHIFT * K[2, 2]
            cam_to_ego[c] = ego_at_lidar_from_global @ idx.ego_pose(f) @ idx.sensor_to_ego(f)
            cam_offsets_us.append(f.timestamp - lidar_now.timestamp)
        lidar_t = idx.sensor_to_ego(lidar_now)[:3, 3]
        lidar_to_ego = np.eye(4)
        lidar_to_ego[:3, 3] = lidar_t  # axes as the ego's: the rotation goes into the points (module docstring)

        frames = []  # H lists of 6 images [h, w, 3]
        for k in range(H):
            frames.append([])
            for c, ch in enumerate(CAMERA_NAMES):
                f = idx.sensor_file(tokens[k], ch, scene)
                img, orig = read_jpeg(os.path.join(self.root, f.filename), self.image_size, where(f, tokens[k], ch))
                frames[k].append(img)
                if k == H - 1 and orig != img.shape[:2]:
                    intrinsics[c] = scale_intrinsics(intrinsics[c], orig, img.shape[:2])
        shapes = {a.shape for frame in frames for a in frame}
        if len(shapes) != 1:
            raise ValueError(f"scene {scene_name}: camera images differ in size {sorted(shapes)}; pass image_size to read them at one size")
        images = np.stack([np.stack(frame) for frame in frames])

        poses, clouds, valids = [], [], []
        for tok in tokens:
            f = idx.sensor_file(tok, LIDAR_CHANNEL, scene)
            poses.append(idx.ego_pose(f))
            raw = read_pcd_bin(os.path.join(self.root, f.filename), where(f, tok, LIDAR_CHANNEL))
            S = idx.sensor_to_ego(f)
            # Sensor frame -> ego axes at the current frame's mount point (same mount within a scene).
            clouds.append((raw[:, :3].astype(np.float64) @ S[:3, :3].T + (S[:3, 3] - lidar_t)).astype(np.float32))
            # The car's own roof and body: the devkit's remove_close box, in the sensor frame as the devkit tests it.
            valids.append(~near_sensor_mask(raw, self.near_radius))
        poses = np.stack(poses)
        hist_pts, hist_valid = _pad(clouds[:H], valids[:H])
        if F:
            fut_pts, fut_valid = _pad(clouds[H:], valids[H:])
        else:
            fut_pts, fut_valid = np.zeros((0, 1, 3), np.float32), np.zeros((0, 1), bool)
        ts = [idx.sample_timestamps[t] for t in tokens]
        clip = Clip(
            images=images,
            intrinsics=intrinsics.astype(np.float32),
            cam_to_ego=cam_to_ego.astype(np.float32),
            lidar_to_ego=lidar_to_ego.astype(np.float32),
            ego_poses=poses,
            history_points=hist_pts,
            history_valid=hist_valid,
            future_points=fut_pts,
            future_valid=fut_valid,
            actions=actions_from_poses(poses).astype(np.float32) if len(poses) > 1 else np.zeros((0, 3), np.float32),
            meta={
                "source": "nuscenes",
                "root": self.root,
                "version": self.version,
                "scene_name": scene_name,
                "scene_token": scene.token,
                "start": int(start),
                "sample_tokens": list(tokens),
                "timestamps_us": ts,
                # current frame: each camera's timestamp minus the LiDAR's (its cam_to_ego includes the motion between)
                "camera_time_offsets_us": [int(v) for v in cam_offsets_us],
                "near_radius": self.near_radius,
            },
        )
        return clip.validate()

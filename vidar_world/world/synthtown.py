"""SynthTown: the ground-truth world of one town seed.

    town = SynthTown(seed=3)
    clip = town.clip(0)                        # Clip: 2 history frames (6 cams + LiDAR), 6 future LiDAR frames
    pts, valid = town.true_future(clip, acts)  # the true future LiDAR had the ego driven `acts [F, 3]`

Building a town (mesh, embree scene, moving-car scripts) costs a fraction of a
second; draw many clips from one `SynthTown`. Everything is a function of
`(seed, config)` and the clip index: the same inputs give the same bytes.
"""
from __future__ import annotations

import warnings

import numpy as np

from vidar_world.clip import Clip
from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, KEYFRAME_DT, actions_from_poses, apply_action, check_action
from vidar_world.world.actors import MovingCars
from vidar_world.world.config import WorldConfig
from vidar_world.world.ego import EgoDriver, boxes_overlap, footprint
from vidar_world.world.sensors import CameraRig, LidarRig, RayScene, cast_nearest, lidar_scan
from vidar_world.world.shading import SUN, face_forward, shade
from vidar_world.world.town import CAR, build_town

CAMERA_FAR = 2000.0  # metres; beyond this a camera ray shows sky
COLLISION_FREE_FRAMES = 16  # logged ego keyframes guaranteed collision-free (8 s)
SPAWN_ATTEMPTS = 40
SHADOWS = True
SHADOW_REACH = 120.0  # metres: occluders further along the sun ray are ignored
DYNAMIC_RADIUS = 150.0  # only moving cars this close to the ego are put into the per-time scene


def _check_pose(ego_pose, where: str) -> np.ndarray:
    p = np.asarray(ego_pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"{where}: ego_pose must be a [4, 4] world-from-ego matrix, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: ego_pose contains NaN or infinite values")
    return p


def _check_time(time, where: str) -> float:
    t = float(time)
    if not np.isfinite(t):
        raise ValueError(f"{where}: time must be finite, got {time!r}")
    return t


class SynthTown:
    def __init__(self, seed: int, config: WorldConfig | None = None):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"SynthTown: seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        self.config = config if config is not None else WorldConfig()
        if not isinstance(self.config, WorldConfig):
            raise ValueError(f"SynthTown: config must be a WorldConfig, got {type(self.config).__name__}")
        cfg = self.config
        self.town = build_town(self.seed, cfg.town)
        # cars must stay on their routes for any clip start time plus a long counterfactual rollout
        self.cars = MovingCars(self.town, self.seed, horizon=cfg.town.time_span + 60.0)
        self.static_scene = RayScene(self.town.vertices, self.town.faces)
        self.camera_rig = CameraRig(cfg.camera)
        self.lidar_rig = LidarRig(cfg.lidar)
        self.intrinsics = self.camera_rig.intrinsics  # [6, 3, 3] float64
        self.cam_to_ego = self.camera_rig.cam_to_ego  # [6, 4, 4] float64
        self.lidar_to_ego = self.lidar_rig.lidar_to_ego  # [4, 4] float64

    # ------------------------------------------------------------------ scenes and sensors

    def _scenes(self, time: float, near: np.ndarray):
        v, f, c = self.cars.mesh(time, near=near, radius=DYNAMIC_RADIUS)
        return [self.static_scene, RayScene(v, f)], c

    def render_lidar(self, ego_pose: np.ndarray, time: float) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR scan at `ego_pose [4, 4]`, `time` s -> (points [N, 3] float32 in the LiDAR frame, valid [N] bool).

        Rays without a return within `max_range` have `valid = False` and zero points.
        """
        pose = _check_pose(ego_pose, "SynthTown.render_lidar")
        t = _check_time(time, "SynthTown.render_lidar")
        scenes, _ = self._scenes(t, pose[:2, 3])
        return lidar_scan(scenes, self.lidar_rig, pose)

    def render_cameras(self, ego_pose: np.ndarray, time: float) -> np.ndarray:
        """Six camera images at `ego_pose [4, 4]`, `time` s -> `[6, h, w, 3]` uint8 (order `clip.CAMERA_NAMES`)."""
        pose = _check_pose(ego_pose, "SynthTown.render_cameras")
        t = _check_time(time, "SynthTown.render_cameras")
        rig = self.camera_rig
        h, w = rig.cfg.height, rig.cfg.width
        R = pose[:3, :3]
        d = (rig.rays_ego @ R.T).reshape(-1, 3)  # [6*h*w, 3]
        o = np.repeat(rig.origins_ego @ R.T + pose[:3, 3], h * w, axis=0)
        scenes, car_colors = self._scenes(t, pose[:2, 3])
        dist, which, prim, normal = cast_nearest(scenes, o, d, CAMERA_FAR)
        n = len(d)
        material = np.zeros(n, np.int64)
        base = np.zeros((n, 3), np.float32)
        st, dy = which == 0, which == 1
        material[st], base[st] = self.town.face_material[prim[st]], self.town.face_color[prim[st]]
        material[dy], base[dy] = CAR, car_colors[prim[dy]]
        hit = np.isfinite(dist)
        hit_pos = o + np.where(hit, dist, 0.0)[:, None] * d
        # Shadow rays towards the sun: cast shadows are a strong monocular depth cue.
        sunlit = np.ones(n, bool)
        if hit.any() and SHADOWS:
            nf = face_forward(normal[hit], d[hit])
            so = hit_pos[hit] + 0.03 * nf
            st_, _, _, _ = cast_nearest(scenes, so, np.broadcast_to(SUN, so.shape), SHADOW_REACH)
            sunlit[hit] = ~np.isfinite(st_)
        rgb = shade(self.town, d, dist, hit_pos, normal, material, base, sunlit)
        return (rgb * 255.0 + 0.5).astype(np.uint8).reshape(6, h, w, 3)

    def collides(self, ego_pose: np.ndarray, time: float) -> bool:
        """Does the ego box (4.5 x 1.9 m) at `ego_pose` overlap a building, pole, tree, parked or moving car at `time`?

        Curbs and sidewalks do not count (the ego may drive over them).
        """
        pose = _check_pose(ego_pose, "SynthTown.collides")
        t = _check_time(time, "SynthTown.collides")
        c0, h0, yaw0 = footprint(pose)
        ob = self.town.obstacles
        reach = np.linalg.norm(ob.half, axis=1) + 3.0
        near = np.linalg.norm(ob.center - c0, axis=1) < reach
        if boxes_overlap(c0, h0, yaw0, ob.center[near], ob.half[near], ob.yaw[near]).any():
            return True
        cc, ch, cy = self.cars.footprints(t)
        return bool(boxes_overlap(c0, h0, yaw0, cc, ch, cy).any())

    # ------------------------------------------------------------------ ego trajectories and clips

    def _raw_trajectory(self, index: int, num_frames: int) -> tuple[np.ndarray, float]:
        """Simulated keyframe poses `[num_frames, 4, 4]` of clip `index` and its start time.

        The spawn is re-drawn (attempt k uses its own generator, so the choice never depends on
        `num_frames`) until the ego starts clear of everything (2 m margin to moving cars) and its
        first `COLLISION_FREE_FRAMES` keyframes are collision-free: the scripted cars ignore the ego,
        so without this a few clips in a hundred would log the ego inside a car.
        """
        t0 = float(np.random.default_rng([self.seed, 7003, int(index)]).uniform(0.0, self.config.town.time_span))
        n_check = COLLISION_FREE_FRAMES
        raw = None
        for attempt in range(SPAWN_ATTEMPTS):
            drv = EgoDriver(self.town, self.cars, np.random.default_rng([self.seed, 7003, int(index), attempt]), t0)
            pose = drv.start_pose()
            c0, h0, yaw0 = footprint(pose)
            cc, ch, cy = self.cars.footprints(t0)
            if self.collides(pose, t0) or boxes_overlap(c0, h0 + 2.0, yaw0, cc, ch, cy).any():
                continue
            raw = drv.run(max(num_frames, n_check))
            if not any(self.collides(raw[k], self.frame_time(t0, k)) for k in range(1, n_check)):
                break
        if raw is None:  # pathological town: accept the last draw rather than fail
            raw = drv.run(max(num_frames, n_check))
        return raw[:num_frames], t0

    def ego_start(self, index: int) -> tuple[np.ndarray, float]:
        """(world-from-ego pose [4, 4], time s) of the first frame of clip `index`."""
        index = self._check_index(index)
        raw, t0 = self._raw_trajectory(index, 1)
        return raw[0], t0

    def ego_trajectory(self, index: int, num_frames: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Logged keyframes of clip `index` -> (poses [T, 4, 4] float64, actions [T-1, 3] float32, start time).

        The poses are re-composed from the float32 actions with `geometry.apply_action`, so actions
        recomputed from consecutive poses equal the logged ones and `true_future` with the logged actions
        reproduces the logged future bit for bit.
        """
        raw, t0 = self._raw_trajectory(index, num_frames)
        acts = actions_from_poses(raw) if num_frames > 1 else np.zeros((0, 3))
        # The kinematic limits keep actions inside the bounds by construction; should a corner case
        # ever leave them, clamp (the poses below are re-composed from the clamped actions, so the
        # clip stays self-consistent) and say so.
        clamped = np.clip(acts, EGO_MOTION_LOW, EGO_MOTION_HIGH)
        if not np.array_equal(clamped, acts):
            warnings.warn(f"SynthTown(seed={self.seed}).clip({index}): ego motion clamped into EGO_MOTION bounds", RuntimeWarning)
        acts32 = clamped.astype(np.float32)
        for k, a in enumerate(acts32):
            check_action(a, f"SynthTown(seed={self.seed}).clip({index}) logged action {k}")
        poses = [raw[0]]
        for a in acts32:
            poses.append(apply_action(poses[-1], a))
        return np.stack(poses), acts32.reshape(-1, 3), t0

    @staticmethod
    def frame_time(start_time: float, k: int) -> float:
        """Time of frame `k` of a clip that starts at `start_time` (one formula everywhere: exact replays)."""
        return float(start_time) + k * KEYFRAME_DT

    def _check_index(self, index) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
            raise ValueError(f"SynthTown.clip: index must be a non-negative integer, got {index!r}")
        return int(index)

    def clip(self, index: int, num_history: int | None = None, num_future: int | None = None) -> Clip:
        """Clip `index` of this town: `num_history` frames with cameras + LiDAR, `num_future` LiDAR frames."""
        index = self._check_index(index)
        H = self.config.num_history if num_history is None else num_history
        F = self.config.num_future if num_future is None else num_future
        if isinstance(H, bool) or not isinstance(H, (int, np.integer)) or H < 1:
            raise ValueError(f"SynthTown.clip: num_history must be an integer >= 1, got {H!r}")
        if isinstance(F, bool) or not isinstance(F, (int, np.integer)) or F < 0:
            raise ValueError(f"SynthTown.clip: num_future must be an integer >= 0, got {F!r}")
        H, F = int(H), int(F)
        poses, actions, t0 = self.ego_trajectory(index, H + F)
        times = [self.frame_time(t0, k) for k in range(H + F)]
        images = np.stack([self.render_cameras(poses[k], times[k]) for k in range(H)])
        scans = [self.render_lidar(poses[k], times[k]) for k in range(H + F)]
        N = self.lidar_rig.num_rays
        pts = np.stack([s[0] for s in scans]) if scans else np.zeros((0, N, 3), np.float32)
        val = np.stack([s[1] for s in scans]) if scans else np.zeros((0, N), bool)
        clip = Clip(
            images=images,
            intrinsics=self.intrinsics.astype(np.float32),
            cam_to_ego=self.cam_to_ego.astype(np.float32),
            lidar_to_ego=self.lidar_to_ego.astype(np.float32),
            ego_poses=poses,
            history_points=pts[:H],
            history_valid=val[:H],
            future_points=pts[H:].reshape(F, N, 3),
            future_valid=val[H:].reshape(F, N),
            actions=actions,
            meta={"source": "synthtown", "town_seed": self.seed, "index": index, "start_time": t0,
                  "num_history": H, "num_future": F, "lidar_shape": list(self.lidar_rig.shape)},
        )
        return clip.validate()

    def drive(self, clip: Clip, actions) -> list[tuple[np.ndarray, float]]:
        """The ego's `(pose [4, 4], time)` at each future keyframe of driving `actions [F', 3]` from the clip's now:
        it starts at frame H-1's pose and applies one action per 0.5 s keyframe."""
        seed = clip.meta.get("town_seed") if isinstance(clip.meta, dict) else None
        if seed != self.seed or "start_time" not in clip.meta:
            raise ValueError(f"SynthTown(seed={self.seed}).drive: clip comes from town_seed={seed!r}, not this town")
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 1:
            raise ValueError(f"drive: actions must have shape [F, 3] with F >= 1, got {a.shape}")
        for k in range(len(a)):
            check_action(a[k], f"drive: actions[{k}]")
        H = clip.num_history
        pose = np.asarray(clip.ego_poses[H - 1], np.float64)
        t0 = float(clip.meta["start_time"])
        out = []
        for k in range(len(a)):
            pose = apply_action(pose, a[k])
            out.append((pose, self.frame_time(t0, H + k)))
        return out

    def drive_collisions(self, clip: Clip, actions) -> np.ndarray:
        """`[F']` bool: does the ego box collide (`collides`) at each future keyframe of driving `actions [F', 3]`
        from the clip's now (`drive`)?"""
        return np.array([self.collides(pose, t) for pose, t in self.drive(clip, actions)], dtype=bool)

    def true_future(self, clip: Clip, actions) -> tuple[np.ndarray, np.ndarray]:
        """Counterfactual truth: the LiDAR the ego would have seen driving `actions [F', 3]` from the clip's now.

        Same town, same moving cars at the same times (`drive` gives the poses). Returns (points [F', N, 3]
        float32, own LiDAR frames; valid [F', N]). With `actions = clip.future_actions` this equals
        `(clip.future_points, clip.future_valid)` exactly.
        """
        pts, val = zip(*(self.render_lidar(pose, t) for pose, t in self.drive(clip, actions)))
        return np.stack(pts), np.stack(val)

"""Stream imagined and true futures to Rerun (rerun-sdk >= 0.41 API).

One `RerunLogger` wraps a dedicated `rr.RecordingStream` (never the global one,
so several loggers and tests can coexist). The sink is the user's choice:

- ``"file"``: an ``.rrd`` file, no viewer needed (open it later with ``rerun out.rrd``);
- ``"spawn"``: start a local viewer process and stream to it;
- ``"grpc"``: connect to a running viewer or server (``rerun --serve-grpc``), default
  url ``rerun+http://127.0.0.1:9876/proxy``.

Entity layout (all in one world frame the caller picks; the counterfactual script
uses the ego frame of "now", x forward, y left, z up):

```
/world                               ViewCoordinates RIGHT_HAND_Z_UP (static)
/world/ego                           Transform3D world-from-ego, per step
/world/ego/box                       the ego footprint (static)
/world/ego/lidar                     Transform3D lidar_to_ego (static)
/world/ego/lidar/pred                Points3D predicted cloud (own LiDAR frame), coloured by height or range
/world/ego/lidar/true                Points3D true cloud when known (grey)
/world/ego/lidar/occupancy           Boxes3D occupied cells of the predicted volume (optional)
/world/ego/cam/<CAM>                 Transform3D cam_to_ego (static)
/world/ego/cam/<CAM>/image           Pinhole (static) + Image per history step
/world/path                          LineStrips3D ego path up to the step
/world/branch/<name>/...             a counterfactual branch: the same ego/lidar/path subtree
/plots/reward[/<branch>]             Scalars per step (and any other scalar: /plots/<key>[/<branch>])
```

Timelines: ``step`` (sequence; history frames are <= 0, "now" is 0, futures
1..F) and ``time`` (duration in seconds, ``step * 0.5``). The wall-clock
``log_time`` timeline is switched off so recordings only carry these two.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vidar_world.clip import CAMERA_NAMES
from vidar_world.geometry import KEYFRAME_DT, ForecastGrid

SINKS = ("file", "spawn", "grpc")
COLOR_BY = ("height", "range")
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
# Fixed colours so a branch looks the same in the viewer and in the PNG.
BRANCH_COLORS = {"left": (52, 120, 246), "straight": (40, 170, 70), "right": (230, 60, 50), "logged": (240, 200, 40)}
TRUE_COLOR = (170, 170, 170)
# Rough ego footprint (m) in the ego frame: only for looking at, not for collisions.
EGO_HALF_SIZE = (2.3, 0.95, 0.75)
EGO_CENTER = (1.3, 0.0, 0.75)
# nuScenes-style layout of the camera grid: front row, back row.
CAMERA_GRID_ORDER = ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT")


def _rr():
    import rerun as rr  # imported lazily: `vidar-world --help` should not pay for it

    return rr


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def colorize(points, color_by: str = "height", *, z_range=(-3.0, 3.0), max_range: float = 51.2) -> np.ndarray:
    """Colours `[N, 3]` uint8 for points `[N, 3]`: turbo over height z or over range |p|."""
    if color_by not in COLOR_BY:
        raise ValueError(f"colorize: color_by must be one of {COLOR_BY}, got {color_by!r}")
    from matplotlib import colormaps

    p = _np(points).reshape(-1, 3)
    if color_by == "height":
        t = (p[:, 2] - z_range[0]) / (z_range[1] - z_range[0])
    else:
        t = np.linalg.norm(p, axis=1) / max_range
    return (colormaps["turbo"](np.clip(t, 0.0, 1.0))[:, :3] * 255).astype(np.uint8)


def branch_path(name: str | None) -> str:
    """Root entity of a branch: ``/world`` for the main stream, ``/world/branch/<name>`` otherwise."""
    if name is None:
        return "/world"
    if not name or "/" in name or name != name.strip():
        raise ValueError(f"branch name must be a non-empty word without '/', got {name!r}")
    return f"/world/branch/{name}"


def default_blueprint(branches=(), camera_names=CAMERA_NAMES):
    """3-D view(s), the 6 camera views and the per-step reward plot.

    With `branches`, the 3-D area is a set of tabs: everything, then one view per
    branch (that branch's subtree plus the shared history cameras).
    """
    import rerun.blueprint as rrb

    views = [rrb.Spatial3DView(origin="/world", name="3-D: all")]
    for b in branches:
        root = branch_path(b)
        views.append(rrb.Spatial3DView(origin="/world", contents=[f"+ {root}/**", "+ /world/ego/**"], name=f"3-D: {b}"))
    top = views[0] if len(views) == 1 else rrb.Tabs(*views)
    order = [n for n in CAMERA_GRID_ORDER if n in camera_names] + [n for n in camera_names if n not in CAMERA_GRID_ORDER]
    cams = rrb.Grid(*[rrb.Spatial2DView(origin=f"/world/ego/cam/{n}/image", name=n) for n in order], grid_columns=3)
    plots = rrb.TimeSeriesView(origin="/plots", name="reward and per-step scalars")
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(top, plots, column_shares=[3, 1]), cams, row_shares=[3, 2]),
        collapse_panels=True,
    )


def open_recording(
    sink: str = "file",
    *,
    path: str | Path | None = None,
    url: str | None = None,
    application_id: str = "vidar_world",
    recording_id: str | None = None,
    blueprint=None,
):
    """A dedicated `rr.RecordingStream` connected to the chosen sink ("file" needs `path`)."""
    rr = _rr()
    if sink not in SINKS:
        raise ValueError(f"rerun sink must be one of {SINKS}, got {sink!r}")
    if sink == "file" and path is None:
        raise ValueError("rerun sink 'file' needs a path to an .rrd file")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)  # only our `step` and `time` timelines
    if sink == "file":
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(path, default_blueprint=blueprint)
    elif sink == "spawn":
        rec.spawn(default_blueprint=blueprint)
    else:
        rec.connect_grpc(url or DEFAULT_GRPC_URL, default_blueprint=blueprint)
    return rec


class RerunLogger:
    """Per-step logging of clouds, ego pose and path, cameras, occupancy and scalars.

    `log_step(step, ...)` is the one call an environment's render needs; the
    counterfactual script calls it once per (branch, step).
    """

    def __init__(self, recording, *, color_by: str = "height", point_radius: float = 0.08, grid: ForecastGrid | None = None,
                 lidar_to_ego=None):
        if color_by not in COLOR_BY:
            raise ValueError(f"RerunLogger: color_by must be one of {COLOR_BY}, got {color_by!r}")
        self.rec = recording
        self.color_by = color_by
        self.point_radius = float(point_radius)
        self.grid = grid or ForecastGrid()
        self._paths: dict[str | None, dict[int, np.ndarray]] = {}  # branch -> step -> ego position [3]
        self._rig_logged: set[str] = set()  # roots whose static LiDAR mount and ego box are logged
        self._world_logged = False
        # where the LiDAR frame sits on the ego (clouds are logged in their own LiDAR frame)
        self._lidar_to_ego = np.eye(4) if lidar_to_ego is None else _np(lidar_to_ego).astype(np.float64)

    @classmethod
    def open(cls, sink: str = "file", *, path=None, url=None, branches=(), application_id="vidar_world",
             recording_id=None, **kwargs) -> "RerunLogger":
        """Open a sink with the default blueprint (see `open_recording`, `default_blueprint`)."""
        rec = open_recording(sink, path=path, url=url, application_id=application_id, recording_id=recording_id,
                             blueprint=default_blueprint(branches))
        return cls(rec, **kwargs)

    # -- time and static parts ---------------------------------------------------------
    def set_step(self, step: int) -> None:
        """Set both timelines: `step` (sequence) and `time` (seconds, step * 0.5 s)."""
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=float(step) * KEYFRAME_DT)

    def _ensure_root(self, root: str) -> None:
        rr = _rr()
        if not self._world_logged:
            self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
            self._world_logged = True
        if root in self._rig_logged:
            return
        L = self._lidar_to_ego
        self.rec.log(f"{root}/ego/lidar", rr.Transform3D(translation=L[:3, 3], mat3x3=L[:3, :3]), static=True)
        color = BRANCH_COLORS.get(root.rsplit("/", 1)[-1], (240, 200, 40))
        self.rec.log(f"{root}/ego/box", rr.Boxes3D(centers=[EGO_CENTER], half_sizes=[EGO_HALF_SIZE], colors=[color]),
                     static=True)
        self._rig_logged.add(root)

    def log_rig(self, intrinsics, cam_to_ego, lidar_to_ego, image_size, camera_names=CAMERA_NAMES) -> None:
        """Static sensor rig: camera extrinsics + pinholes, LiDAR mount.

        intrinsics `[6, 3, 3]` (pixels), cam_to_ego `[6, 4, 4]` (OpenCV camera axes), lidar_to_ego `[4, 4]`,
        image_size `(h, w)`.
        """
        rr = _rr()
        K, C = _np(intrinsics).astype(np.float64), _np(cam_to_ego).astype(np.float64)
        if K.shape != (len(camera_names), 3, 3) or C.shape != (len(camera_names), 4, 4):
            raise ValueError(f"log_rig: expected intrinsics [{len(camera_names)},3,3] and cam_to_ego "
                             f"[{len(camera_names)},4,4], got {K.shape} and {C.shape}")
        self._lidar_to_ego = _np(lidar_to_ego).astype(np.float64)
        roots = sorted(self._rig_logged | {"/world"})
        self._rig_logged.clear()
        for root in roots:  # (re-)log the LiDAR mount, also of roots logged before the rig was known
            self._ensure_root(root)
        h, w = (int(v) for v in image_size)
        for name, k, c in zip(camera_names, K, C):
            self.rec.log(f"/world/ego/cam/{name}", rr.Transform3D(translation=c[:3, 3], mat3x3=c[:3, :3]), static=True)
            self.rec.log(f"/world/ego/cam/{name}/image",
                         rr.Pinhole(image_from_camera=k, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                                    image_plane_distance=1.0),
                         static=True)

    def log_cameras(self, step: int, images, camera_names=CAMERA_NAMES) -> None:
        """The 6 camera images `[6, h, w, 3]` uint8 of one (history) frame."""
        rr = _rr()
        imgs = _np(images)
        if imgs.ndim != 4 or imgs.shape[0] != len(camera_names) or imgs.shape[-1] != 3:
            raise ValueError(f"log_cameras: expected images [{len(camera_names)}, h, w, 3], got {imgs.shape}")
        self.set_step(step)
        for name, img in zip(camera_names, imgs):
            self.rec.log(f"/world/ego/cam/{name}/image", rr.Image(np.ascontiguousarray(img.astype(np.uint8))))

    # -- per step ------------------------------------------------------------------------
    def log_step(
        self,
        step: int,
        *,
        pred_points=None,
        pred_valid=None,
        true_points=None,
        true_valid=None,
        ego_pose=None,
        reward: float | None = None,
        occupancy=None,
        scalars: dict[str, float] | None = None,
        branch: str | None = None,
    ) -> None:
        """Log one step of the main stream (`branch=None`) or of a named counterfactual branch.

        pred_points / true_points `[N, 3]` in the step's own LiDAR frame, with optional masks `[N]`;
        ego_pose `[4, 4]` world-from-ego; occupancy logits `[Z, H, W]` of `self.grid`
        (cells with sigmoid > 0.5 are drawn); reward and `scalars` go to /plots/<key>[/<branch>].
        """
        rr = _rr()
        root = branch_path(branch)
        self._ensure_root(root)
        self.set_step(step)
        lidar = f"{root}/ego/lidar"
        if ego_pose is not None:
            T = _np(ego_pose).astype(np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"log_step: ego_pose must be [4, 4], got {T.shape}")
            self.rec.log(f"{root}/ego", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
            path = self._paths.setdefault(branch, {})
            path[int(step)] = T[:3, 3].copy()
            pts = np.stack([path[s] for s in sorted(path) if s <= step])
            color = BRANCH_COLORS.get(branch or "logged")
            self.rec.log(f"{root}/path", rr.LineStrips3D([pts], colors=[color], radii=[0.15]))
        if pred_points is not None:
            p = self._masked(pred_points, pred_valid, "pred")
            self.rec.log(f"{lidar}/pred", rr.Points3D(p, colors=colorize(p, self.color_by), radii=self.point_radius))
        if true_points is not None:
            p = self._masked(true_points, true_valid, "true")
            self.rec.log(f"{lidar}/true", rr.Points3D(p, colors=[TRUE_COLOR], radii=self.point_radius * 0.75))
        if occupancy is not None:
            self.rec.log(f"{lidar}/occupancy", self._occupancy_boxes(occupancy))
        values = dict(scalars or {})
        if reward is not None:
            values["reward"] = reward
        for key, value in values.items():
            self.rec.log(f"/plots/{key}" + (f"/{branch}" if branch else ""), rr.Scalars(float(value)))

    @staticmethod
    def _masked(points, valid, what: str) -> np.ndarray:
        p = _np(points).astype(np.float32)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"log_step: {what}_points must be [N, 3], got {p.shape}")
        if valid is not None:
            v = _np(valid).astype(bool)
            if v.shape != p.shape[:1]:
                raise ValueError(f"log_step: {what}_valid must be [{p.shape[0]}], got {v.shape}")
            p = p[v]
        return p

    def _occupancy_boxes(self, logits, max_cells: int = 20000):
        """Logits `[Z, H, W]` -> Boxes3D of cells with p > 0.5 (the most confident `max_cells`)."""
        rr = _rr()
        g = self.grid
        lg = _np(logits).astype(np.float32)
        if lg.shape != (g.z_bins, g.bev_size, g.bev_size):
            raise ValueError(f"log_step: occupancy must be [Z, H, W] = {(g.z_bins, g.bev_size, g.bev_size)}, got {lg.shape}")
        k, i, j = np.nonzero(lg > 0.0)  # sigmoid(l) > 0.5  <=>  l > 0
        if len(k) > max_cells:
            keep = np.argsort(-lg[k, i, j])[:max_cells]
            k, i, j = k[keep], i[keep], j[keep]
        centers = np.stack([-g.xy_range + (i + 0.5) * g.cell_xy, -g.xy_range + (j + 0.5) * g.cell_xy,
                            g.z_min + (k + 0.5) * g.cell_z], axis=1)
        half = np.tile([[g.cell_xy / 2, g.cell_xy / 2, g.cell_z / 2]], (len(k), 1))
        return rr.Boxes3D(centers=centers, half_sizes=half, colors=colorize(centers, self.color_by),
                          fill_mode="solid")

    def log_clip_history(self, clip, origin_pose=None) -> None:
        """A clip's history: rig, camera images, LiDAR sweeps (as `true`) and ego poses at steps -H+1..0.

        Poses are expressed relative to `origin_pose` `[4, 4]` (default: the clip's "now" pose),
        so "now" sits at the world origin with x forward.
        """
        H = clip.num_history
        now = clip.ego_poses[H - 1] if origin_pose is None else _np(origin_pose)
        inv = np.linalg.inv(now)
        self.log_rig(clip.intrinsics, clip.cam_to_ego, clip.lidar_to_ego, clip.images.shape[2:4])
        for k in range(H):
            step = k - (H - 1)
            self.log_cameras(step, clip.images[k])
            self.log_step(step, true_points=clip.history_points[k], true_valid=clip.history_valid[k],
                          ego_pose=inv @ clip.ego_poses[k])

    def flush(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        """Flush and close the sink (the .rrd file is complete after this)."""
        self.rec.flush()
        self.rec.disconnect()


def read_rrd_summary(path: str | Path) -> dict[str, dict]:
    """Read an .rrd back: entity path -> dict(timelines=set, rows=int, points=list of per-row point counts).

    Uses `rerun.chunk.RrdReader` (rerun-sdk 0.41; older versions had `rerun.dataframe`).
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no .rrd file at {path}")
    out: dict[str, dict] = {}
    for chunk in RrdReader(path).stream():
        entry = out.setdefault(chunk.entity_path, {"timelines": set(), "rows": 0, "points": [], "steps": []})
        entry["timelines"].update(chunk.timeline_names)
        entry["rows"] += chunk.num_rows
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "step" in names:
            entry["steps"].extend(batch.column("step").to_pylist())
        for col in ("Points3D:positions", "Boxes3D:centers"):
            if col in names:
                entry["points"].extend(len(v) if v is not None else 0 for v in batch.column(col).to_pylist())
    return out

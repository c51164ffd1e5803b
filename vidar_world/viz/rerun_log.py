"""Stream imagined and true futures to Rerun (rerun-sdk 0.46 API, see pyproject.toml).

One `RerunLogger` wraps a dedicated `rr.RecordingStream` (never the global one,
so several loggers and tests can coexist). The sink is the user's choice:

- ``"file"``: an ``.rrd`` file, no viewer needed (open it later with ``rerun out.rrd``);
- ``"spawn"``: start a local viewer process and stream to it;
- ``"grpc"``: connect to a running viewer or server (``rerun --serve-grpc``), default
  url ``rerun+http://127.0.0.1:9876/proxy``.

The live sinks fail soft: a gRPC url with nothing listening, a viewer executable
that cannot be found, or a stream that cannot be flushed prints one warning line
and the logger turns into a no-op (`RerunLogger.failure` says why), so whatever
else the caller writes (the demo's PNG and cd.md) is still written.

Entity layout (all in one world frame the caller picks; the counterfactual script
uses the ego frame of "now", x forward, y left, z up):

```
/world                               ViewCoordinates RIGHT_HAND_Z_UP (static)
/world/ego                           Transform3D world-from-ego, per step
/world/ego/box                       the ego footprint (static)
/world/ego/lidar                     Transform3D lidar_to_ego (static)
/world/ego/lidar/pred                Points3D predicted cloud (own LiDAR frame), coloured by height or range
/world/ego/lidar/true                Points3D true cloud when known (grey; the history's, cleared at step 1)
/world/ego/lidar/occupancy           Boxes3D occupied cells of the predicted volume (optional)
/world/ego/cam/<CAM>                 Transform3D cam_to_ego (static)
/world/ego/cam/<CAM>/image           Pinhole (static) + Image of "now" (step 0; every history step on request)
/world/path                          LineStrips3D ego path up to the step
/world/branch/<name>/...             a counterfactual branch: the same ego/lidar/path subtree
/plots/reward[/<branch>]             Scalars per step (and any other scalar: /plots/<key>[/<branch>])
```

The default blueprint of a recording with branches (`counterfactual_blueprint`) is
the counterfactual PNG as a viewer layout: a grid of top-down 3-D views, imagined on
top and true below, one column per branch, each showing only that branch's subtree;
a Chamfer-distance plot in the branch colours; the front camera of "now"; the
`step` timeline.

Timelines: ``step`` (sequence; history frames are <= 0, "now" is 0, futures
1..F) and ``time`` (duration in seconds, ``step * 0.5``). The wall-clock
``log_time`` timeline is switched off so recordings only carry these two.
"""
from __future__ import annotations

import socket
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from vidar_world.clip import CAMERA_NAMES
from vidar_world.geometry import KEYFRAME_DT, ForecastGrid

SINKS = ("file", "spawn", "grpc")
COLOR_BY = ("height", "range")
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
# Fixed colours so a branch looks the same in the viewer and in the PNG.
BRANCH_COLORS = {"left": (52, 120, 246), "straight": (40, 170, 70), "right": (230, 60, 50), "logged": (240, 200, 40)}
TRUE_COLOR = (170, 170, 170)
ROAD_COLOR = (105, 105, 105)  # road returns with `ground_z` (counterfactual.png's light grey, on the viewer's dark ground)
# counterfactual.png's height colours (vidar_world.viz.bev.plot_bev): viridis over z in [-2.5, 4] m, LiDAR frame
PNG_CMAP, PNG_Z_RANGE = "viridis", (-2.5, 4.0)
ROAD_CLEARANCE = 0.4  # points this close to the road (m) count as road returns
PATH_LIFT = 3.0  # m: `png_style` draws the ego path this far above the ego frame's ground, over clouds and box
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


def colorize(points, color_by: str = "height", *, z_range=(-3.0, 3.0), max_range: float = 51.2, cmap: str = "turbo",
             ground_z: float | None = None) -> np.ndarray:
    """Colours `[N, 3]` uint8 for points `[N, 3]`: `cmap` (default turbo) over height z or over range |p|.

    With `ground_z` (the road's z in the points' frame), points less than 0.4 m above it are
    light grey, as in counterfactual.png: walls, cars and poles are what carry the colour.
    """
    if color_by not in COLOR_BY:
        raise ValueError(f"colorize: color_by must be one of {COLOR_BY}, got {color_by!r}")
    from matplotlib import colormaps

    p = _np(points).reshape(-1, 3)
    if color_by == "height":
        t = (p[:, 2] - z_range[0]) / (z_range[1] - z_range[0])
    else:
        t = np.linalg.norm(p, axis=1) / max_range
    out = (colormaps[cmap](np.clip(t, 0.0, 1.0))[:, :3] * 255).astype(np.uint8)
    if ground_z is not None:
        out[p[:, 2] < ground_z + ROAD_CLEARANCE] = ROAD_COLOR
    return out


def branch_path(name: str | None) -> str:
    """Root entity of a branch: ``/world`` for the main stream, ``/world/branch/<name>`` otherwise."""
    if name is None:
        return "/world"
    if not name or "/" in name or name != name.strip():
        raise ValueError(f"branch name must be a non-empty word without '/', got {name!r}")
    return f"/world/branch/{name}"


# Top-down eye of the counterfactual grid, in the world frame (the ego frame of "now", x forward):
# above a point ahead of the ego, nudged back along -x so that "forward" is up the screen and the
# orbit stays around +z (an eye exactly above its target would make the up axis degenerate).
TOP_DOWN_TARGET = (14.0, 0.0, 0.0)
TOP_DOWN_HEIGHT = 75.0
HISTORY_CAMERA = "CAM_FRONT"


def top_down_eye(target=TOP_DOWN_TARGET, height: float = TOP_DOWN_HEIGHT):
    """`rrb.EyeControls3D` looking down on `target` from `height` m, x forward = up the screen, y left = left."""
    import rerun.blueprint as rrb

    x, y, z = (float(v) for v in target)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=(x - 0.05 * height, y, z + height),
                             look_target=(x, y, z), eye_up=(0.0, 0.0, 1.0))


def branch_view_contents(branch: str, what: str) -> list[str]:
    """Entity filter of one cell of the grid: only `branch`'s cloud (`what` = "pred" or "true"), path and box.

    Nothing outside the branch's subtree: the history sweep under `/world/ego` would otherwise stay on
    screen (latest-at) through the future steps beside the branch's own clouds.
    """
    if what not in ("pred", "true"):
        raise ValueError(f"branch_view_contents: what must be 'pred' or 'true', got {what!r}")
    root = branch_path(branch)
    clouds = [f"+ {root}/ego/lidar/pred", f"+ {root}/ego/lidar/occupancy"] if what == "pred" else [f"+ {root}/ego/lidar/true"]
    return clouds + [f"+ {root}/ego/box", f"+ {root}/path"]


def series_styles(branches, key: str = "cd") -> dict:
    """Blueprint overrides: each branch's `/plots/<key>/<branch>` series as a line with dots, in its colour."""
    rr = _rr()
    out = {}
    for b in branches:
        color = BRANCH_COLORS.get(b, BRANCH_COLORS["logged"])
        out[f"/plots/{key}/{b}"] = [rr.SeriesLines(colors=[color], names=[b], widths=[2.0]).visualizer(),
                                    rr.SeriesPoints(colors=[color], names=[b], marker_sizes=[3.0]).visualizer()]
    return out


def counterfactual_blueprint(branches, *, camera: str | None = HISTORY_CAMERA, target=TOP_DOWN_TARGET,
                             height: float = TOP_DOWN_HEIGHT, plot: str = "cd", y_range=None):
    """The counterfactual PNG as a Rerun layout.

    Left: a 2 x K grid of top-down 3-D views, imagined on top and true below, one column per branch,
    each with only that branch's cloud, path and ego box (`branch_view_contents`) and the same fixed
    eye (`top_down_eye`). Right: the per-step `/plots/<plot>/<branch>` series (Chamfer distance, m^2;
    the reward is left out: another unit), on the y range `y_range` = (lo, hi) if given, and the
    `camera` image of "now", titled as history.
    The time panel shows the `step` timeline.
    """
    import rerun.blueprint as rrb

    branches = tuple(branches)
    if not branches:
        raise ValueError("counterfactual_blueprint: needs at least one branch")
    cells = []
    for what, label in (("pred", "imagined"), ("true", "true")):
        for b in branches:
            cells.append(rrb.Spatial3DView(origin="/world", contents=branch_view_contents(b, what), name=f"{b}: {label}",
                                           eye_controls=top_down_eye(target, height),
                                           line_grid=rrb.LineGrid3D(visible=True, spacing=10.0)))
    grid = rrb.Grid(*cells, grid_columns=len(branches), name="imagined (top) vs true (bottom)")
    side = [rrb.TimeSeriesView(origin=f"/plots/{plot}", name="Chamfer distance vs truth (m²)" if plot == "cd" else plot,
                               plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop, visible=True),
                               axis_y=None if y_range is None else rrb.ScalarAxis(range=tuple(float(v) for v in y_range)),
                               overrides=series_styles(branches, plot))]
    if camera:
        side.append(rrb.Spatial2DView(origin=f"/world/ego/cam/{camera}/image", name=f"history: {camera} (t = 0)"))
    return rrb.Blueprint(
        rrb.Horizontal(grid, rrb.Vertical(*side), column_shares=[3, 1]),
        rrb.TimePanel(state="collapsed", timeline="step"),
        collapse_panels=True,
    )


def default_blueprint(branches=(), camera_names=CAMERA_NAMES):
    """With `branches`: `counterfactual_blueprint(branches)`. Without (an env's render): one 3-D view of
    /world, the per-step scalars and the six cameras in a 2 x 3 grid (front row, back row)."""
    import rerun.blueprint as rrb

    if branches:
        return counterfactual_blueprint(branches)
    order = [n for n in CAMERA_GRID_ORDER if n in camera_names] + [n for n in camera_names if n not in CAMERA_GRID_ORDER]
    cams = rrb.Grid(*[rrb.Spatial2DView(origin=f"/world/ego/cam/{n}/image", name=n) for n in order], grid_columns=3)
    plots = rrb.TimeSeriesView(origin="/plots", name="reward and per-step scalars")
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(rrb.Spatial3DView(origin="/world", name="3-D"), plots, column_shares=[3, 1]), cams,
                     row_shares=[3, 2]),
        rrb.TimePanel(state="collapsed", timeline="step"),
        collapse_panels=True,
    )


class SinkError(RuntimeError):
    """A Rerun sink that cannot be opened or flushed (no viewer listening, no viewer executable)."""


class NoRecording:
    """Stands in for an `rr.RecordingStream` whose sink failed: every call is a no-op.

    `failure` says why (one line). `RerunLogger` checks it and skips its work.
    """

    def __init__(self, failure: str):
        self.failure = failure

    def __getattr__(self, name):
        return lambda *args, **kwargs: None


def warn(message: str) -> None:
    """One line on stderr (the live sinks' soft failures)."""
    print(f"warning: {message}", file=sys.stderr, flush=True)


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def viewer_executable() -> str | None:
    """The `rerun` viewer that rerun-sdk installed next to this Python (a venv's bin/, which need
    not be on PATH), else None (then rerun searches PATH)."""
    here = Path(sys.executable).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(here) if here.is_file() else None


def _viewer_binary() -> str | None:
    """The native viewer binary inside rerun-sdk's `rerun_cli` package (bin/rerun is a Python wrapper that
    starts it as a child, so quitting the wrapper would leave a headless viewer running)."""
    try:
        import rerun_cli
    except ImportError:
        return None
    here = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
    return str(here) if here.is_file() else None


def show_rrd(path: str | Path, *, step: int | None = 1, timeline: str = "step", screenshot: str | Path | None = None,
             window_size: str = "1600x900", port: int = 9878):
    """Open an .rrd in the installed viewer, on `timeline` at `step`, paused (what a file's blueprint cannot
    say in rerun-sdk 0.46). With `screenshot`, the viewer runs headless (no window; needs a Vulkan
    driver, e.g. Debian's mesa-vulkan-drivers for a CPU-only machine), saves the whole viewer as a PNG
    and quits. Returns the `rr.Viewer` (None after a screenshot)."""
    rr = _rr()
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"no .rrd file at {path}")
    headless = screenshot is not None
    exe = (_viewer_binary() if headless else None) or viewer_executable()
    viewer = rr.Viewer.spawn(headless=headless, port=port, executable_path=exe, hide_welcome_screen=True,
                             extra_args=["--window-size", window_size])
    try:
        viewer.open(str(path))
        if step is not None:
            deadline = time.monotonic() + 60.0  # the recording's timelines appear once it has loaded
            while time.monotonic() < deadline:
                state = viewer.get_state()
                if any(t.name == timeline for r in state.recordings for t in r.timelines):
                    break
                time.sleep(0.5)
            viewer.set_time(timeline, sequence=int(step), play_state="paused")
        if headless:
            time.sleep(2.0)  # a few frames for the views to fit and draw
            Path(screenshot).parent.mkdir(parents=True, exist_ok=True)
            viewer.save_screenshot(str(Path(screenshot).resolve()))
            return None
        return viewer
    finally:
        if headless:
            viewer.quit()


def grpc_reachable(url: str, timeout: float = 1.0) -> str | None:
    """None if something accepts TCP connections at `url`'s host:port, else why not (one line).

    rerun-sdk itself only notices a missing viewer when flushing (after ~6 s of retries, then
    `RuntimeError: gRPC has been unable to connect`), so the gRPC sink asks first.
    """
    u = urlparse(url)
    host = u.hostname or "127.0.0.1"
    port = u.port or (443 if u.scheme.endswith("https") else 9876)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as e:
        return f"nothing listening at {host}:{port} ({e.strerror or type(e).__name__})"


def open_recording(
    sink: str = "file",
    *,
    path: str | Path | None = None,
    url: str | None = None,
    application_id: str = "vidar_world",
    recording_id: str | None = None,
    blueprint=None,
    fail_soft: bool = True,
    spawn_port: int = 9876,
):
    """A dedicated `rr.RecordingStream` connected to the chosen sink ("file" needs `path`).

    With `fail_soft` (default), a sink that cannot be opened (gRPC url with nothing listening, no
    viewer executable for "spawn", an unwritable .rrd) prints one warning line and returns a
    `NoRecording`; without it, `SinkError` is raised. "spawn" starts the `rerun` that rerun-sdk
    installed next to this Python (`viewer_executable`), so a venv's bin/ need not be on PATH.
    """
    rr = _rr()
    if sink not in SINKS:
        raise ValueError(f"rerun sink must be one of {SINKS}, got {sink!r}")
    if sink == "file" and path is None:
        raise ValueError("rerun sink 'file' needs a path to an .rrd file")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)  # only our `step` and `time` timelines
    try:
        if sink == "file":
            path = Path(path)
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(path, default_blueprint=blueprint)
        elif sink == "spawn":
            exe = viewer_executable()
            rr.spawn(port=spawn_port, connect=False, hide_welcome_screen=True, executable_path=exe, recording=rec)
            url = f"rerun+http://127.0.0.1:{spawn_port}/proxy"
            why = grpc_reachable(url)  # e.g. a viewer that exits at once because there is no display
            if why is not None:
                raise SinkError(f"the viewer {exe or 'rerun (PATH)'} did not start: {why}")
            rec.connect_grpc(url, default_blueprint=blueprint)
        else:
            url = url or DEFAULT_GRPC_URL
            why = grpc_reachable(url)
            if why is not None:
                raise SinkError(why)
            rec.connect_grpc(url, default_blueprint=blueprint)
    except (SinkError, RuntimeError, OSError) as e:
        where = {"file": f"file {path}", "spawn": "spawn (viewer)", "grpc": f"grpc {url}"}[sink]
        failure = f"Rerun sink {where} unavailable: {_first_line(e)}"
        if not fail_soft:
            raise SinkError(failure) from e
        warn(failure + "; not logging to Rerun")
        return NoRecording(failure)
    return rec


class RerunLogger:
    """Per-step logging of clouds, ego pose and path, cameras, occupancy and scalars.

    `log_step(step, ...)` is the one call an environment's render needs; the
    counterfactual script calls it once per (branch, step).
    """

    def __init__(self, recording, *, color_by: str = "height", point_radius: float = 0.08, grid: ForecastGrid | None = None,
                 lidar_to_ego=None, png_style: bool = False, flush_timeout: float = 30.0):
        """`png_style`: draw as counterfactual.png does: clouds in viridis over height in [-2.5, 4] m of
        the LiDAR frame with the road returns grey and half size, the true cloud coloured like the
        imagined one (not grey), the ego path thick and lifted above the clouds (it is for a top-down
        eye). `point_radius` < 0 is in UI points (rerun's convention), > 0 in metres."""
        if color_by not in COLOR_BY:
            raise ValueError(f"RerunLogger: color_by must be one of {COLOR_BY}, got {color_by!r}")
        self.rec = recording
        self.failure: str | None = getattr(recording, "failure", None)  # set when the sink failed (no-op logger)
        self.sink: str | None = None  # "spawn" / "grpc": a live viewer that `seek` can drive
        self.url: str | None = None
        self.flush_timeout = float(flush_timeout)
        self.png_style = bool(png_style)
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
             recording_id=None, blueprint=None, **kwargs) -> "RerunLogger":
        """Open a sink with `blueprint` (default: `default_blueprint(branches)`; see `open_recording`)."""
        rec = open_recording(sink, path=path, url=url, application_id=application_id, recording_id=recording_id,
                             blueprint=default_blueprint(branches) if blueprint is None else blueprint)
        logger = cls(rec, **kwargs)
        if sink == "grpc":
            logger.sink, logger.url = sink, url or DEFAULT_GRPC_URL
        elif sink == "spawn":
            logger.sink, logger.url = sink, DEFAULT_GRPC_URL  # rr.spawn's viewer listens on 127.0.0.1:9876
        return logger

    @property
    def enabled(self) -> bool:
        """False once the sink failed: the logger then does nothing."""
        return self.failure is None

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
        if not self.enabled:
            return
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
        root = branch_path(branch)
        if not self.enabled:
            return
        rr = _rr()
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
            if self.png_style:  # above the clouds and the ego box, 2.5 UI points wide at any zoom
                self.rec.log(f"{root}/path", rr.LineStrips3D([pts + [0.0, 0.0, PATH_LIFT]], colors=[color],
                                                             radii=[rr.components.Radius.ui_points(2.5)]))
            else:
                self.rec.log(f"{root}/path", rr.LineStrips3D([pts], colors=[color], radii=[0.15]))
        if pred_points is not None:
            p = self._masked(pred_points, pred_valid, "pred")
            self.rec.log(f"{lidar}/pred", rr.Points3D(p, colors=self._colors(p), radii=self._radii(p, 1.0)))
        if true_points is not None:
            p = self._masked(true_points, true_valid, "true")
            colors = self._colors(p) if self.png_style else [TRUE_COLOR]
            self.rec.log(f"{lidar}/true", rr.Points3D(p, colors=colors, radii=self._radii(p, 0.75)))
        if occupancy is not None:
            self.rec.log(f"{lidar}/occupancy", self._occupancy_boxes(occupancy))
        values = dict(scalars or {})
        if reward is not None:
            values["reward"] = reward
        for key, value in values.items():
            self.rec.log(f"/plots/{key}" + (f"/{branch}" if branch else ""), rr.Scalars(float(value)))

    def _ground_z(self) -> float:
        """The road in the LiDAR frame of a flat world: the mount height below the sensor."""
        return -float(self._lidar_to_ego[2, 3])

    def _colors(self, p: np.ndarray) -> np.ndarray:
        if not self.png_style:
            return colorize(p, self.color_by)
        return colorize(p, self.color_by, z_range=PNG_Z_RANGE, cmap=PNG_CMAP, ground_z=self._ground_z())

    def _radii(self, p: np.ndarray, scale: float):
        r = self.point_radius * scale
        if not self.png_style:
            return r
        return np.where(p[:, 2] < self._ground_z() + ROAD_CLEARANCE, 0.5 * r, r).astype(np.float32)

    def clear(self, step: int, entity: str, recursive: bool = False) -> None:
        """Log `rr.Clear` at `step`: from then on `entity` shows nothing (instead of its latest value)."""
        if not self.enabled:
            return
        self.set_step(step)
        self.rec.log(entity, _rr().Clear(recursive=recursive))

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

    def log_clip_history(self, clip, origin_pose=None, *, camera_frames: str = "now", clear_at: int | None = 1) -> None:
        """A clip's history: rig, camera images, LiDAR sweeps (as `true`) and ego poses at steps -H+1..0.

        Poses are expressed relative to `origin_pose` `[4, 4]` (default: the clip's "now" pose),
        so "now" sits at the world origin with x forward. `camera_frames`: "now" logs the images of
        step 0 only (what the default blueprint titles "history: CAM_FRONT (t = 0)"), "all" those of
        every history step. `clear_at`: a Clear of the history sweep (`/world/ego/lidar/true`) at that
        step, so that the last observed sweep does not stay on screen through the future steps.
        """
        if camera_frames not in ("now", "all"):
            raise ValueError(f"log_clip_history: camera_frames must be 'now' or 'all', got {camera_frames!r}")
        H = clip.num_history
        now = clip.ego_poses[H - 1] if origin_pose is None else _np(origin_pose)
        inv = np.linalg.inv(now)
        self.log_rig(clip.intrinsics, clip.cam_to_ego, clip.lidar_to_ego, clip.images.shape[2:4])
        for k in range(H):
            step = k - (H - 1)
            if camera_frames == "all" or step == 0:
                self.log_cameras(step, clip.images[k])
            self.log_step(step, true_points=clip.history_points[k], true_valid=clip.history_valid[k],
                          ego_pose=inv @ clip.ego_poses[k])
        if clear_at is not None:
            self.clear(clear_at, "/world/ego/lidar/true")

    def flush(self) -> bool:
        """Flush the sink; False (after one warning line) if it cannot be, e.g. no viewer at the gRPC url."""
        if not self.enabled:
            return False
        try:
            self.rec.flush(timeout_sec=self.flush_timeout)
        except RuntimeError as e:  # rerun-sdk: "gRPC has been unable to connect for 6s"
            self.failure = f"Rerun sink {self.sink or 'stream'} failed: {_first_line(e)}"
            warn(self.failure + "; the recording is incomplete")
            return False
        return True

    def seek(self, step: int = 1, timeline: str = "step") -> bool:
        """Put a live viewer (`spawn` / `grpc` sink) on `timeline` at `step`, paused. Best effort: True if
        the viewer took it. A blueprint cannot carry the time cursor or the play state in rerun-sdk 0.46
        (`rrb.TimePanel` has a timeline but neither), so a file opens wherever the viewer puts it."""
        if not self.enabled or self.sink not in ("spawn", "grpc") or not self.flush():
            return False
        try:
            _rr().Viewer.connect(self.url).set_time(timeline, sequence=int(step), play_state="paused")
        except Exception:  # noqa: BLE001 - best effort: a plain `rerun --serve-grpc` server has no viewer to move
            return False
        return True

    def close(self) -> None:
        """Flush and close the sink (the .rrd file is complete after this). A sink that fails here
        prints one warning line instead of raising."""
        if not self.enabled:
            return
        ok = self.flush()
        try:
            if ok:
                self.rec.disconnect()
        except RuntimeError as e:
            self.failure = f"Rerun sink {self.sink or 'stream'} failed: {_first_line(e)}"
            warn(self.failure)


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


CONTAINER_KINDS = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}  # rerun.blueprint.components.ContainerKind


def read_rrd_blueprint(path: str | Path) -> dict:
    """The default blueprint stored in an .rrd, as plain data (for tests and for a look without a viewer).

    Returns dict(views={id: dict(kind, name, origin, contents, eye)}, containers={id: dict(kind, name,
    contents, grid_columns)}, root=the root container's id, time_panel=dict(timeline, state)), read with
    `rerun.chunk.RrdReader`; ids are the blueprint's own (`view/<uuid>`, `container/<uuid>`).
    """
    from uuid import UUID

    from rerun.chunk import RrdReader

    reader = RrdReader(Path(path))
    if not reader.blueprints():
        raise ValueError(f"{path}: no blueprint in the recording")
    views: dict[str, dict] = {}
    containers: dict[str, dict] = {}
    out = {"views": views, "containers": containers, "root": None, "time_panel": {}}

    def last(batch, column):
        if column not in batch.schema.names:
            return None
        values = [v for v in batch.column(column).to_pylist() if v is not None]
        return values[-1] if values else None

    for chunk in reader.stream(store=reader.blueprints()[0]):
        b, parts = chunk.to_record_batch(), chunk.entity_path.strip("/").split("/")
        if parts[0] == "view" and len(parts) >= 2:
            v = views.setdefault(f"view/{parts[1]}", {"kind": None, "name": None, "origin": None, "contents": None, "eye": None})
            if len(parts) == 2:
                for key, col in (("kind", "ViewBlueprint:class_identifier"), ("name", "ViewBlueprint:display_name"),
                                 ("origin", "ViewBlueprint:space_origin")):
                    value = last(b, col)
                    if value is not None:
                        v[key] = value[0]
            elif parts[2:] == ["ViewContents"] and last(b, "ViewContents:query") is not None:
                v["contents"] = list(last(b, "ViewContents:query"))
            elif parts[2:] == ["EyeControls3D"]:
                v["eye"] = {k: (last(b, f"EyeControls3D:{k}") or [None])[0] for k in ("kind", "position", "look_target", "eye_up")}
        elif parts[0] == "container" and len(parts) == 2:
            kind = last(b, "ContainerBlueprint:container_kind")
            containers[f"container/{parts[1]}"] = {
                "kind": CONTAINER_KINDS.get(kind[0] if kind else None),
                "name": (last(b, "ContainerBlueprint:display_name") or [None])[0],
                "contents": list(last(b, "ContainerBlueprint:contents") or []),
                "grid_columns": (last(b, "ContainerBlueprint:grid_columns") or [None])[0],
            }
        elif parts == ["viewport"]:
            root = last(b, "ViewportBlueprint:root_container")
            if root is not None:
                out["root"] = f"container/{UUID(bytes=bytes(root[0]))}"
        elif parts == ["time_panel"]:
            out["time_panel"] = {"timeline": (last(b, "TimePanelBlueprint:timeline") or [None])[0],
                                 "state": (last(b, "TimePanelBlueprint:state") or [None])[0]}
    return out


def main(argv=None) -> int:
    """`python -m vidar_world.viz.rerun_log FILE.rrd [--step 1] [--screenshot out.png]`: see `show_rrd`."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m vidar_world.viz.rerun_log", description=show_rrd.__doc__.split("\n")[0])
    p.add_argument("rrd")
    p.add_argument("--step", type=int, default=1, help="where the `step` timeline's cursor goes, paused (default 1)")
    p.add_argument("--screenshot", default=None, help="headless: save the viewer as this PNG and quit")
    p.add_argument("--window-size", default="1600x900")
    p.add_argument("--port", type=int, default=9878)
    a = p.parse_args(argv)
    show_rrd(a.rrd, step=a.step, screenshot=a.screenshot, window_size=a.window_size, port=a.port)
    if a.screenshot:
        print(f"wrote {a.screenshot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

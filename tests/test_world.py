"""SynthTown: determinism, analytic sensor checks, counterfactual truth, actions, bad input."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from vidar_world.clip import CAMERA_NAMES
from vidar_world.config_utils import from_dict
from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW, KEYFRAME_DT, actions_from_poses, se2_matrix, transform_points
from vidar_world.world.config import CameraConfig, LidarConfig, TownConfig, WorldConfig
from vidar_world.world.sensors import CameraRig, LidarRig, RayScene, lidar_scan
from vidar_world.world.synthtown import SynthTown
from vidar_world.world.town import BUILDING, CAR, POLE, TRUNK, box_mesh, obstacle_kinds


@pytest.fixture(scope="module")
def town():
    return SynthTown(11)


@pytest.fixture(scope="module")
def clip(town):
    return town.clip(4)


def test_clip_contract(town, clip):
    clip.validate()
    H, F, N = 2, 6, 32 * 512
    assert clip.images.shape == (H, 6, 64, 112, 3) and clip.images.dtype == np.uint8
    assert clip.future_points.shape == (F, N, 3) and clip.future_points.dtype == np.float32
    assert clip.history_points.shape == (H, N, 3) and clip.actions.shape == (H + F - 1, 3)
    assert clip.actions.dtype == np.float32 and clip.ego_poses.dtype == np.float64
    assert clip.meta["town_seed"] == 11 and clip.meta["index"] == 4
    assert town.lidar_rig.shape == (32, 512) and town.lidar_rig.directions().shape == (N, 3)
    assert np.allclose(np.linalg.norm(town.lidar_rig.directions(), axis=1), 1.0)
    assert np.allclose(town.lidar_to_ego[:3, 3], (0.9, 0.0, 1.8)) and np.allclose(town.lidar_to_ego[:3, :3], np.eye(3))
    # invalid rays are zero padding
    assert np.all(clip.future_points[~clip.future_valid] == 0)
    assert 0.5 < clip.future_valid.mean() < 1.0
    pose0, t0 = town.ego_start(4)
    assert np.allclose(pose0, clip.ego_poses[0]) and t0 == clip.meta["start_time"]


def test_same_seed_same_bytes_different_seed_differs(clip):
    again = SynthTown(11).clip(4)
    for k in ("images", "ego_poses", "history_points", "history_valid", "future_points", "future_valid", "actions"):
        a, b = getattr(clip, k), getattr(again, k)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), k
    assert clip.meta == again.meta
    other = SynthTown(12)
    assert not np.array_equal(other.town.xs, SynthTown(11).town.xs)
    oc = other.clip(4)
    assert not np.array_equal(oc.future_points, clip.future_points)
    assert not np.array_equal(oc.images, clip.images)


def test_actions_from_poses_equal_logged_and_in_bounds(town):
    for index in range(6):
        poses, acts, _ = town.ego_trajectory(index, 8)
        assert np.array_equal(actions_from_poses(poses).astype(np.float32), acts)
        assert np.allclose(actions_from_poses(poses), acts, atol=1e-6)
        assert np.all(acts >= EGO_MOTION_LOW) and np.all(acts <= EGO_MOTION_HIGH)


def test_prefix_determinism_across_clip_lengths(town, clip):
    """A longer or shorter clip of the same index shares its first frames."""
    c = town.clip(4, num_history=3, num_future=2)
    assert c.images.shape[0] == 3 and c.future_points.shape[0] == 2 and c.actions.shape == (4, 3)
    assert np.array_equal(c.ego_poses, clip.ego_poses[:5])
    assert np.array_equal(c.images[:2], clip.images)
    assert np.array_equal(c.future_points[0], clip.future_points[1])


def test_true_future_reproduces_logged_and_differs_otherwise(town, clip):
    pts, val = town.true_future(clip, clip.future_actions)
    assert pts.dtype == np.float32 and pts.tobytes() == clip.future_points.tobytes()
    assert np.array_equal(val, clip.future_valid)
    stop = np.zeros((3, 3))
    p2, v2 = town.true_future(clip, stop)
    assert p2.shape == (3, clip.future_points.shape[1], 3)
    # standing still: the static world in every future frame equals the "now" scan, up to moving cars
    now = clip.history_points[-1]
    same = np.all(np.abs(p2[2] - now) < 1e-4, axis=1)
    assert same.mean() > 0.8
    assert not np.array_equal(p2[2], clip.future_points[2])


def test_moving_cars_do_not_depend_on_ego(town, clip):
    before = town.cars.poses(10.0)
    town.true_future(clip, np.tile([5.0, 0.0, 0.3], (2, 1)))
    assert np.array_equal(town.cars.poses(10.0), before)
    moved = np.linalg.norm(town.cars.poses(11.0)[:, :2] - before[:, :2], axis=1)
    assert np.mean(moved > 1.0) > 0.8  # cars really move (some may queue behind another)
    # and they follow each other instead of driving through each other
    from vidar_world.world.ego import boxes_overlap

    overlaps = 0
    for t in np.arange(0.0, 60.0, 3.0):
        cc, ch, cy = town.cars.footprints(t)
        overlaps += sum(int(boxes_overlap(cc[m], ch[m], cy[m], np.delete(cc, m, 0), np.delete(ch, m, 0), np.delete(cy, m)).sum())
                        for m in range(len(cc)))
    assert overlaps / 2 <= 4  # pairs over 20 snapshots of 40 cars


def test_lidar_points_are_in_own_sensor_frame(town, clip):
    """Frames 0 and 1 agree in the world on static structure; ground returns sit 1.8 m below the sensor."""
    L = town.lidar_to_ego
    w = []
    for k in (0, 1):
        p = clip.history_points[k][clip.history_valid[k]]
        w.append(transform_points(clip.ego_poses[k] @ L, p.astype(np.float64)))
    tree = cKDTree(w[0])
    d, _ = tree.query(w[1][w[1][:, 2] > 0.5])  # above-ground structure
    assert np.median(d) < 0.3
    p = clip.history_points[0]
    lowest_beam = clip.history_valid[0].reshape(32, 512)[0]
    z = p.reshape(32, 512, 3)[0][lowest_beam, 2]
    assert np.median(z) == pytest.approx(-1.8, abs=0.05)


def test_lidar_analytic_plane_and_box():
    """Ground plane + a wall box at a known distance: ranges within 2 cm of the analytic ones."""
    cfg = LidarConfig(azimuths=360)
    rig = LidarRig(cfg)
    big = 500.0
    gv = np.array([[-big, -big, 0], [big, -big, 0], [big, big, 0], [-big, big, 0]], float)
    bv, bf = box_mesh((12.0, 0.0, 2.5), (2.0, 8.0, 5.0))  # front face at x = 11, y in [-4, 4], z in [0, 5]
    V = np.concatenate([gv, bv])
    Fc = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]), bf + 4])
    pose = se2_matrix(0.0, 0.0, 0.0)
    pts, valid = lidar_scan([RayScene(V, Fc)], rig, pose)
    d = rig.directions()
    o = np.array(cfg.mount)
    t_ground = np.where(d[:, 2] < 0, -o[2] / np.minimum(d[:, 2], -1e-12), np.inf)
    t_wall = np.where(d[:, 0] > 0, (11.0 - o[0]) / np.maximum(d[:, 0], 1e-12), np.inf)
    hit_wall = o + t_wall[:, None] * d
    on_wall = (np.abs(hit_wall[:, 1]) <= 4.0) & (hit_wall[:, 2] >= 0) & (hit_wall[:, 2] <= 5.0)
    t_exp = np.minimum(t_ground, np.where(on_wall, t_wall, np.inf))
    exp_valid = t_exp <= cfg.max_range
    # skip rays grazing an edge of the box, where a cm decides between two surfaces
    margin = (np.abs(np.abs(hit_wall[:, 1]) - 4.0) > 0.05) & (np.abs(hit_wall[:, 2] - 5.0) > 0.05)
    m = margin | ~on_wall
    assert np.array_equal(valid[m], exp_valid[m])
    r = np.linalg.norm(pts, axis=1)
    sel = m & exp_valid
    assert np.abs(r[sel] - t_exp[sel]).max() < 0.02
    assert on_wall[sel].sum() > 100  # the box is really seen
    assert np.all(pts[~valid] == 0)
    # points lie along their ray directions in the LiDAR frame
    assert np.allclose(pts[valid] / r[valid, None], d[valid], atol=1e-5)


def test_camera_projection_hits_expected_pixel():
    cfg = CameraConfig()
    rig = CameraRig(cfg)
    for c, name in enumerate(CAMERA_NAMES):
        R = rig.cam_to_ego[c, :3, :3]
        assert np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R[:, 1], (0, 0, -1))  # image y points down
    assert np.allclose(rig.cam_to_ego[CAMERA_NAMES.index("CAM_FRONT"), :3, 2], (1, 0, 0))
    assert np.allclose(rig.cam_to_ego[CAMERA_NAMES.index("CAM_BACK"), :3, 2], (-1, 0, 0))
    assert rig.cam_to_ego[CAMERA_NAMES.index("CAM_FRONT_LEFT"), 1, 2] > 0.5  # looks left
    # A point straight ahead of the front camera at its height lands on the principal point pixel.
    front = CAMERA_NAMES.index("CAM_FRONT")
    o = rig.cam_to_ego[front, :3, 3]
    uv, depth = rig.project(np.array([o + (20.0, 0, 0)]), front)
    assert np.allclose(uv[0], (cfg.width / 2, cfg.height / 2)) and depth[0] == pytest.approx(20.0)
    # A known 3-D point: analytic pinhole pixel, and the renderer's ray of that pixel hits a small box there.
    p = o + np.array([15.0, 3.0, -1.0])  # 3 m left, 1 m down
    f = (cfg.width / 2) / np.tan(np.deg2rad(cfg.fov_deg) / 2)
    u_exp, v_exp = cfg.width / 2 - f * 3.0 / 15.0, cfg.height / 2 + f * 1.0 / 15.0
    uv, _ = rig.project(p[None], front)
    assert np.allclose(uv[0], (u_exp, v_exp))
    i, j = int(np.floor(v_exp)), int(np.floor(u_exp))
    bv, bf = box_mesh(p, (0.05, 0.3, 0.3))
    scene = RayScene(bv, bf)
    rays = rig.rays_ego[front].reshape(cfg.height, cfg.width, 3)
    t, prim, _ = scene.cast(np.tile(o, (cfg.height * cfg.width, 1)), rays.reshape(-1, 3), 100.0)
    hits = (prim >= 0).reshape(cfg.height, cfg.width)
    assert hits[i, j]
    assert hits.sum() < 30  # and it is a small blob around that pixel
    ii, jj = np.nonzero(hits)
    assert abs(ii.mean() - (v_exp - 0.5)) < 1.0 and abs(jj.mean() - (u_exp - 0.5)) < 1.0


def test_images_are_upright_with_sky_and_ground(clip):
    img = clip.images[-1].astype(float)  # [6, h, w, 3]
    top, bottom = img[:, :6], img[:, -6:]
    # sky is bluish (b > r) at the top of the front camera; the road at the bottom is darker
    front = CAMERA_NAMES.index("CAM_FRONT")
    assert top[front, ..., 2].mean() > top[front, ..., 0].mean()
    assert bottom.mean() < top.mean()
    assert img.std() > 20  # textured, not flat
    assert not np.array_equal(clip.images[0], clip.images[1])


def test_collides(town):
    ob = town.town.obstacles
    b = int(np.argmax(ob.half.prod(axis=1)))  # the biggest building
    inside = se2_matrix(ob.center[b, 0] - 1.3, ob.center[b, 1], 0.0)
    assert town.collides(inside, 0.0)
    pose, t0 = town.ego_start(0)
    assert not town.collides(pose, t0)
    car = town.cars.poses(7.0)[0]
    on_car = se2_matrix(car[0] - 1.3 * np.cos(car[2]), car[1] - 1.3 * np.sin(car[2]), car[2])
    assert town.collides(on_car, 7.0)
    # curbs and sidewalks do not count: the ego standing on a sidewalk away from obstacles is fine
    tw = town.town
    for x in np.linspace(tw.xs[1] + 12, tw.xs[2] - 12, 25):
        on_walk = se2_matrix(x, tw.ys[1] + tw.half_width + 1.5, 0.0)  # ego box spans y +-0.95 on the 3 m sidewalk
        if not town.collides(on_walk, 0.0):  # the first spot clear of poles, trees and cars
            break
    else:
        pytest.fail("no free sidewalk spot found: raised blocks (curbs) must not count as obstacles")


def test_left_and_right_turns_and_lane_changes_are_common():
    w = SynthTown(3)
    trajs = [w.ego_trajectory(i, 8) for i in range(32)]
    yaw = np.array([a[:, 2].sum() for _, a, _ in trajs])
    assert (yaw > 0.3).sum() >= 4, yaw
    assert (yaw < -0.3).sum() >= 4, yaw
    # lane changes: a sideways shift of more than a metre over the clip at nearly constant heading
    side = np.array([(np.linalg.inv(p[0]) @ p[-1])[1, 3] for p, _, _ in trajs])
    assert ((np.abs(side) > 1.0) & (np.abs(yaw) < 0.15)).sum() >= 2, side
    speeds = np.concatenate([w.ego_trajectory(i, 8)[1][:, 0] for i in range(8)]) / KEYFRAME_DT
    assert speeds.max() > 6.0 and speeds.std() > 1.0


def test_obstacle_kinds_name_each_collision_box_by_its_mesh(town):
    assert obstacle_kinds(np.array([[0.15, 0.15], [0.25, 0.25], [2.2, 0.9], [6.0, 4.0]])).tolist() == \
        ["pole", "trunk", "parked car", "building"]
    # In a built town, the mesh inside each box (faces whose centroid lies in it) is of the material the kind the
    # box's size gives: a size change in build_town that the classifier misses fails here.
    tw, ob = town.town, town.town.obstacles
    kinds = obstacle_kinds(ob.half)
    assert {"pole", "trunk", "parked car", "building"} <= set(kinds.tolist())
    face_xy = tw.vertices[tw.faces].mean(1)[:, :2]
    material = {"pole": POLE, "trunk": TRUNK, "parked car": CAR, "building": BUILDING}
    rng = np.random.default_rng(0)
    for kind in material:
        for b in rng.choice(np.flatnonzero(kinds == kind), 5):
            c, s = np.cos(ob.yaw[b]), np.sin(ob.yaw[b])
            d = face_xy - ob.center[b]
            inside = (np.abs(d @ [c, s]) <= ob.half[b, 0] + 0.05) & (np.abs(d @ [-s, c]) <= ob.half[b, 1] + 0.05)
            assert (tw.face_material[inside] == material[kind]).any(), (kind, b)


def test_bad_config_errors():
    with pytest.raises(ValueError, match="heigth"):
        from_dict(WorldConfig, {"camera": {"heigth": 32}})
    with pytest.raises(ValueError, match="unknown"):
        from_dict(WorldConfig, {"num_histroy": 2})
    with pytest.raises(ValueError, match="height"):
        from_dict(WorldConfig, {"camera": {"height": -64}})
    with pytest.raises(ValueError, match="azimuths"):
        LidarConfig(azimuths=-5)
    with pytest.raises(ValueError, match="elev_min_deg"):
        LidarConfig(elev_min_deg=20.0, elev_max_deg=10.0)
    with pytest.raises(ValueError, match="lanes"):
        TownConfig(lanes=0)
    with pytest.raises(ValueError, match="num_history"):
        WorldConfig(num_history=0)
    cfg = from_dict(WorldConfig, {"camera": {"height": 32, "width": 48}, "lidar": {"mount": [1.0, 0.0, 2.0]}})
    assert cfg.camera.height == 32 and cfg.lidar.mount == (1.0, 0.0, 2.0)


def test_bad_action_and_input_errors(town, clip):
    F = clip.num_future
    bad = np.array(clip.future_actions, dtype=np.float64)
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        town.true_future(clip, bad)
    bad = np.array(clip.future_actions, dtype=np.float64)
    bad[0, 2] = 1.5
    with pytest.raises(ValueError, match="dyaw"):
        town.true_future(clip, bad)
    bad[0, 2] = 0.0
    bad[2, 0] = 25.0
    with pytest.raises(ValueError, match=r"actions\[2\].*dx"):
        town.true_future(clip, bad)
    with pytest.raises(ValueError, match="shape"):
        town.true_future(clip, np.zeros((F, 2)))
    with pytest.raises(ValueError, match="town_seed"):
        SynthTown(12).true_future(clip, clip.future_actions)
    with pytest.raises(ValueError, match="index"):
        town.clip(-1)
    with pytest.raises(ValueError, match="num_history"):
        town.clip(0, num_history=0)
    with pytest.raises(ValueError, match="ego_pose"):
        town.render_lidar(np.eye(3), 0.0)
    with pytest.raises(ValueError, match="NaN"):
        town.render_cameras(np.full((4, 4), np.nan), 0.0)
    with pytest.raises(ValueError, match="seed"):
        SynthTown(-3)


@pytest.mark.parametrize(
    "town_cfg",
    [{}, {"lanes": 1, "parking_width": 0.0, "grid": 2, "moving_cars": 0}, {"lanes": 3, "grid": 3, "block_min": 70.0, "block_max": 120.0}],
)
def test_many_towns_and_configs_build_valid_clips(town_cfg):
    cfg = from_dict(WorldConfig, {"camera": {"height": 8, "width": 12}, "lidar": {"azimuths": 32}, "town": town_cfg})
    for seed in range(4):
        w = SynthTown(100 + seed, cfg)
        c = w.clip(seed).validate()
        assert c.images.shape[2:4] == (8, 12)
        assert np.all(c.actions >= EGO_MOTION_LOW) and np.all(c.actions <= EGO_MOTION_HIGH)


def test_same_bytes_in_a_fresh_process():
    """Determinism does not hinge on process state (hash seeds, embree threads, import order)."""
    import hashlib
    import subprocess
    import sys

    code = (
        "import hashlib; from vidar_world.config_utils import from_dict; from vidar_world.world.config import WorldConfig;"
        "from vidar_world.world.synthtown import SynthTown;"
        "c = SynthTown(21, from_dict(WorldConfig, {'camera': {'height': 12, 'width': 20}, 'lidar': {'azimuths': 64}})).clip(2);"
        "h = hashlib.sha256(); [h.update(getattr(c, k).tobytes()) for k in ('images', 'ego_poses', 'future_points', 'actions')];"
        "print(h.hexdigest())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env={"PYTHONHASHSEED": "123", "OMP_NUM_THREADS": "2", "PATH": ""})
    assert out.returncode == 0, out.stderr
    c = SynthTown(21, from_dict(WorldConfig, {"camera": {"height": 12, "width": 20}, "lidar": {"azimuths": 64}})).clip(2)
    h = hashlib.sha256()
    for k in ("images", "ego_poses", "future_points", "actions"):
        h.update(getattr(c, k).tobytes())
    assert out.stdout.strip() == h.hexdigest()


def test_plot_bev_axes_and_errors():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidar_world.viz.bev import plot_bev

    fig, ax = plt.subplots()
    pts = np.array([[10.0, 0.0, 0.0], [0.0, 5.0, 1.0]])  # ahead, and to the left
    art = plot_bev(ax, pts, title="t")
    off = art.get_offsets()
    disp = ax.transData.transform(off)
    assert disp[0, 1] > disp[1, 1]  # the point ahead is drawn higher
    assert disp[1, 0] < ax.transData.transform([[0.0, 0.0]])[0, 0]  # the left point is drawn left of the ego
    plot_bev(ax, pts, color_by="range", ego=False)
    plot_bev(ax, pts, color_by=np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="color_by"):
        plot_bev(ax, pts, color_by="colour")
    with pytest.raises(ValueError, match="2 points"):
        plot_bev(ax, pts, color_by=np.zeros(3))
    plt.close(fig)


def test_logged_ego_never_collides():
    """Scripted cars ignore the ego, so spawns whose first 16 keyframes collide are re-drawn."""
    from vidar_world.world.synthtown import COLLISION_FREE_FRAMES

    w = SynthTown(1)
    for i in range(12):
        poses, _, t0 = w.ego_trajectory(i, COLLISION_FREE_FRAMES)
        assert not any(w.collides(poses[k], w.frame_time(t0, k)) for k in range(len(poses))), i


def test_last_history_keeps_now_and_future_and_replays_in_the_town():
    """A 4-frame clip cut to its last 2 frames is the same scene at the same "now": the future is the same,
    and SynthTown replays the cut clip's logged future exactly from its moved start time."""
    import dataclasses

    town4 = SynthTown(11, dataclasses.replace(WorldConfig(), num_history=4))
    long = town4.clip(4)
    cut = long.last_history(2).validate()
    assert cut.num_history == 2 and cut.meta["num_history"] == 2
    assert np.array_equal(cut.images, long.images[2:]) and np.array_equal(cut.history_points, long.history_points[2:])
    assert np.array_equal(cut.ego_poses[1], long.ego_poses[3])  # "now" is frame 3 of the long clip
    assert np.array_equal(cut.future_actions, long.future_actions) and np.array_equal(cut.history_actions, long.actions[2:3])
    assert cut.meta["start_time"] == long.meta["start_time"] + 2 * 0.5
    pts, val = town4.true_future(cut, cut.future_actions)
    assert np.array_equal(pts, cut.future_points) and np.array_equal(val, cut.future_valid)
    assert long.last_history(4) is long and cut.meta["history_cut"] == 2
    assert cut.current_speed() == long.actions[2][0] and long.last_history(1).current_speed() == long.actions[3][0]
    frames = dataclasses.replace(long, meta={**long.meta, "start": 10, "timestamps_us": list(range(10))})  # nuScenes-like
    assert frames.last_history(1).meta["timestamps_us"] == list(range(3, 10)) and frames.last_history(1).meta["start"] == 13
    for bad in (0, 5, 2.0, True):
        with pytest.raises(ValueError, match="last_history"):
            long.last_history(bad)

"""Golden values from the official nuscenes-devkit for `tests/test_nuscenes_real.py`.

Needs nuscenes-devkit, which pins numpy<2, so it lives in its own venv, not the project's:

    python3 -m venv /tmp/devkit-venv && /tmp/devkit-venv/bin/pip install nuscenes-devkit
    /tmp/devkit-venv/bin/python tests/data/make_nuscenes_golden.py \
        /work/shared/data/nuscenes-real-sample tests/data/nuscenes_real_projection.npz

(made with nuscenes-devkit 1.2.0). The sample folder is the real v1.0-mini keyframe (scene-0061,
CC BY-NC-SA 4.0); only derived numbers go into the .npz, a few hundred points per camera.

What it stores, per camera `c` in `CAMERA_NAMES` order:

- `<c>_index [n]` int32: rows of the LIDAR_TOP `.pcd.bin` (every k-th of the points that land
  in the image, after the devkit's near-return removal), `<c>_xyz [n, 3]` float32 their raw
  coordinates (to check the test reads the same file),
- `<c>_uv [n, 2]` float64: their pixel coordinates as the devkit computes them in
  `NuScenesExplorer.map_pointcloud_to_image` (pixel centres at integer coordinates),
  `<c>_depth [n]` float64: their depth in that camera.

and `near_count`, `num_points`: how many of the sweep's points `LidarPointCloud.remove_close(1.0)`
removes (|x| < 1 and |y| < 1 in the sensor frame, the devkit's default `min_distance` of
`from_file_multisweep`) and how many the sweep has.

The chain (LiDAR -> ego at the LiDAR time -> global -> ego at the camera time -> camera) is
the devkit's own code path, run with the point index carried in the intensity row; the result
is checked against `map_pointcloud_to_image`'s own output before it is stored.
"""
import sys

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion

CAMERA_NAMES = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
PER_CAMERA = 300  # about this many points per camera
VERSION = "v1.0-mini-demo"


def project_like_devkit(nusc, lidar_sd, cam_sd, pc):
    """`map_pointcloud_to_image`'s steps on `pc` (a LidarPointCloud, modified in place) ->
    (uv [2, N], depth [N], in-image mask [N]) with the devkit's defaults (min_dist 1.0, 1 px margin)."""
    cs = nusc.get("calibrated_sensor", lidar_sd["calibrated_sensor_token"])
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix)
    pc.translate(np.array(cs["translation"]))
    pose = nusc.get("ego_pose", lidar_sd["ego_pose_token"])
    pc.rotate(Quaternion(pose["rotation"]).rotation_matrix)
    pc.translate(np.array(pose["translation"]))
    pose = nusc.get("ego_pose", cam_sd["ego_pose_token"])
    pc.translate(-np.array(pose["translation"]))
    pc.rotate(Quaternion(pose["rotation"]).rotation_matrix.T)
    cs = nusc.get("calibrated_sensor", cam_sd["calibrated_sensor_token"])
    pc.translate(-np.array(cs["translation"]))
    pc.rotate(Quaternion(cs["rotation"]).rotation_matrix.T)
    depth = pc.points[2, :]
    uv = view_points(pc.points[:3, :], np.array(cs["camera_intrinsic"]), normalize=True)[:2]
    w, h = cam_sd["width"], cam_sd["height"]
    mask = (depth > 1.0) & (uv[0] > 1) & (uv[0] < w - 1) & (uv[1] > 1) & (uv[1] < h - 1)
    return uv, depth, mask


def main(dataroot: str, out: str) -> None:
    nusc = NuScenes(version=VERSION, dataroot=dataroot, verbose=False)
    sample = nusc.sample[0]
    lidar_sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    path = nusc.get_sample_data_path(lidar_sd["token"])
    raw = LidarPointCloud.from_file(path)
    n = raw.points.shape[1]

    # Near returns: the devkit's remove_close(1.0), with the point index riding in the intensity row.
    pc = LidarPointCloud.from_file(path)
    pc.points[3] = np.arange(n, dtype=np.float32)  # exact: n < 2^24
    pc.remove_close(1.0)
    kept = pc.points[3].astype(np.int64)
    near_count = n - len(kept)
    print(f"{path}: {n} points, remove_close(1.0) removes {near_count}")

    arrays = {"near_count": np.int64(near_count), "num_points": np.int64(n)}
    for ch in CAMERA_NAMES:
        cam_sd = nusc.get("sample_data", sample["data"][ch])
        # Cross-check the replica against the devkit's own function on the whole sweep.
        want_uv, _, _ = nusc.explorer.map_pointcloud_to_image(lidar_sd["token"], cam_sd["token"])
        full = LidarPointCloud.from_file(path)
        uv_all, _, mask_all = project_like_devkit(nusc, lidar_sd, cam_sd, full)
        assert np.array_equal(uv_all[:, mask_all], want_uv[:2]), ch

        pc = LidarPointCloud(np.concatenate([raw.points[:3, kept], kept[None].astype(np.float32)]))
        uv, depth, mask = project_like_devkit(nusc, lidar_sd, cam_sd, pc)
        idx = pc.points[3, mask].astype(np.int64)
        step = max(1, len(idx) // PER_CAMERA)
        sel = np.arange(0, len(idx), step)[:PER_CAMERA]
        arrays[f"{ch}_index"] = idx[sel].astype(np.int32)
        arrays[f"{ch}_xyz"] = raw.points[:3, idx[sel]].T.astype(np.float32)
        arrays[f"{ch}_uv"] = uv[:, mask][:, sel].T.astype(np.float64)
        arrays[f"{ch}_depth"] = depth[mask][sel].astype(np.float64)
        print(f"{ch}: {mask.sum()} points in the image (after remove_close), stored {len(sel)} (every {step}th)")
    np.savez_compressed(out, **arrays)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])

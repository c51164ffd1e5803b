"""One real nuScenes keyframe through the shipped, SynthTown-trained model: real LiDAR vs imagined.

    python examples/nuscenes_real_keyframe.py             # ../shared/data/nuscenes-real-sample, v1.0-mini-demo
    python examples/nuscenes_real_keyframe.py --root /data/sets/nuscenes --version v1.0-mini --scene scene-0061
    python examples/nuscenes_real_keyframe.py --synthtown 0                      # skip the SynthTown comparison

Reads the keyframe with `NuScenesDataset` (one history frame: the sample folder holds a single
keyframe), starts `ViDAR-Imagine-v0` from it (the env resizes the 1600x900 images to the model's
input size and scales the intrinsics), takes one 0.5 s step and writes a PNG: the six camera
images as the model sees them, the real LIDAR_TOP sweep and the imagined cloud in bird's-eye view
(default docs/nuscenes_real_keyframe.png).

There is no true future in a single keyframe, so the action is the ego's own motion over 0.5 s at
constant velocity, estimated from the six cameras' ego poses (they fire 0-45 ms before the LiDAR;
with two or more keyframes the logged action is used instead), and the reference is the real sweep
moved into the next frame by that action ("LiDAR copy": right for the static world, wrong for the
few moving objects). The same numbers on SynthTown test clips (`--synthtown N`, one history frame
too) say what the checkpoint does on the domain it was trained on; there the true future is known
and is scored as well. Squared Chamfer distance in m^2 inside the forecast volume, both clouds on
the env's LiDAR rig.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ROOT = REPO.parent / "shared" / "data" / "nuscenes-real-sample"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default=os.environ.get("VIDAR_NUSCENES_REAL_SAMPLE", str(DEFAULT_ROOT)),
                   help="nuScenes-layout root (default: the real sample next to the checkout, or $VIDAR_NUSCENES_REAL_SAMPLE)")
    p.add_argument("--version", default=None, help="version folder (default: the only one there)")
    p.add_argument("--scene", default=None, help="scene name (default: the first scene)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped vidar_world/assets/vidar_default.pt)")
    p.add_argument("--synthtown", type=int, default=4, metavar="N", help="also score N SynthTown test clips (default 4; 0: skip)")
    p.add_argument("--out", default=str(REPO / "docs" / "nuscenes_real_keyframe.png"), help="PNG to write")
    return p


def constant_velocity_action(ds, clip) -> np.ndarray:
    """`(dx, dy, dyaw)` over 0.5 s from the cameras' ego poses of the current keyframe: each camera's
    ego pose relative to the LiDAR's is the ego's motion over that camera's time offset dt (< 0), so
    a least-squares fit of displacement and yaw against dt gives the velocity and the yaw rate."""
    from vidar_world.clip import CAMERA_NAMES
    from vidar_world.data.nuscenes import LIDAR_CHANNEL, rigid_inverse
    from vidar_world.geometry import KEYFRAME_DT

    idx = ds.index
    scene = idx.scenes[clip.meta["scene_name"]]
    now = clip.meta["sample_tokens"][clip.num_history - 1]
    ego_lidar = idx.ego_pose(idx.sensor_file(now, LIDAR_CHANNEL, scene))
    dts, moves = [], []
    for ch in CAMERA_NAMES:
        f = idx.sensor_file(now, ch, scene)
        rel = rigid_inverse(ego_lidar) @ idx.ego_pose(f)  # ego at the camera's time, in the LiDAR-time ego frame
        dts.append(f.timestamp - idx.sensor_file(now, LIDAR_CHANNEL, scene).timestamp)
        moves.append([rel[0, 3], rel[1, 3], np.arctan2(rel[1, 0], rel[0, 0])])
    dt, moves = np.asarray(dts, np.float64) * 1e-6, np.asarray(moves)
    if np.abs(dt).max() < 1e-3:  # cameras synchronous with the LiDAR (an export): no motion to read
        return np.zeros(3, np.float32)
    rate = (dt[:, None] * moves).sum(0) / (dt**2).sum()  # [vx, vy, yaw rate]
    return (rate * KEYFRAME_DT).astype(np.float32)


def imagine_one_step(env, clip, action):
    """Reset from `clip`, one step -> (current sweep on the rig [M, 3], imagined +0.5 s cloud [K, 3])."""
    obs, _ = env.reset(seed=0, options={"history": clip})
    now = obs["points"][obs["valid"].astype(bool)].astype(np.float64)
    obs, *_ = env.step(np.asarray(action, np.float32))
    return now, obs["points"][obs["valid"].astype(bool)].astype(np.float64)


def scores(now, imagined, action, lidar_to_ego, directions, grid, truth=None) -> dict:
    """CD of the imagined cloud and of the ground-plane prior against the real sweep moved by `action`
    (and against `truth`, the true next sweep on the rig, when known)."""
    from vidar_world.baselines import ground_plane_prior, lidar_copy
    from vidar_world.metrics import chamfer_distance

    copy = lidar_copy(now, np.ones(len(now), bool), np.asarray(action, np.float64)[None], lidar_to_ego)[0]
    ground = ground_plane_prior(directions, lidar_to_ego)
    out = {"imagined vs copy": chamfer_distance(imagined, copy, grid), "ground vs copy": chamfer_distance(ground, copy, grid),
           "returns imagined": len(imagined), "returns now": len(now)}
    if truth is not None:
        out.update({"imagined vs truth": chamfer_distance(imagined, truth, grid), "copy vs truth": chamfer_distance(copy, truth, grid)})
    return out


def synthtown_scores(env, model, checkpoint, n: int) -> list[dict]:
    """`scores` on the first `n` SynthTown test clips with one history frame and their logged action."""
    import dataclasses

    from vidar_world.envs.imagine import resample_to_rig

    from vidar_world.data.dataset import SynthTownDataset
    from vidar_world.demo import world_config_of_checkpoint
    from vidar_world.world.config import WorldConfig

    world = world_config_of_checkpoint(checkpoint) or WorldConfig()
    world = dataclasses.replace(world, num_history=1, num_future=1)
    sim = env.unwrapped.core.sim
    out = []
    for clip in SynthTownDataset("test", n, world):
        now, imagined = imagine_one_step(env, clip, clip.future_actions[0])
        tp, tv = resample_to_rig(clip.future_points[0], clip.future_valid[0], sim.rig)
        out.append(scores(now, imagined, clip.future_actions[0], clip.lidar_to_ego, sim.rig.directions(), model.config.grid, tp[tv]))
    return out


def save_png(path, clip_small, real_now, imagined, title_real, title_imagined):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vidar_world.clip import CAMERA_NAMES
    from vidar_world.viz.bev import plot_bev

    fig = plt.figure(figsize=(12, 7.4), dpi=90)
    gs = fig.add_gridspec(2, 1, height_ratios=[1, 4.6], hspace=0.12)
    top = gs[0].subgridspec(1, 6, wspace=0.05)
    for c, ch in enumerate(CAMERA_NAMES):
        ax = fig.add_subplot(top[0, c])
        ax.imshow(clip_small.images[-1, c])  # what the model sees: its input size
        ax.set_title(ch.replace("CAM_", ""), fontsize=8)
        ax.axis("off")
    bottom = gs[1].subgridspec(1, 2, wspace=0.25)
    for k, (pts, title) in enumerate(((real_now, title_real), (imagined, title_imagined))):
        plot_bev(fig.add_subplot(bottom[0, k]), pts, title=title, extent=51.2, s=0.8)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    import gymnasium as gym

    import vidar_world  # noqa: F401  (registers the ids)
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.data.nuscenes import NuScenesDataset
    from vidar_world.data.resize import resize_clip

    if not os.path.isdir(args.root):
        print(f"no nuScenes folder at {args.root} (pass --root)", file=sys.stderr)
        return 2
    checkpoint = args.checkpoint or DEFAULT_CHECKPOINT
    model = load_model(checkpoint)
    ds = NuScenesDataset(args.root, args.version, "all", num_history=1, num_future=0)
    scene = args.scene or ds.scene_names[0]
    clip = ds.read_clip(scene, 0)
    if len(ds.index.scenes[scene].samples) > 1:  # a next keyframe: the logged action
        action = NuScenesDataset(args.root, ds.version, "all", num_history=1, num_future=1).read_clip(scene, 0).future_actions[0]
        how = "logged"
    else:
        action = constant_velocity_action(ds, clip)
        how = "constant velocity from the camera ego poses"
    env = gym.make("ViDAR-Imagine-v0", model=model, action_mode="ego_motion")
    sim = env.unwrapped.core.sim
    now, imagined = imagine_one_step(env, clip, action)
    real = scores(now, imagined, action, clip.lidar_to_ego, sim.rig.directions(), model.config.grid)
    sweep = clip.history_points[-1][clip.history_valid[-1]]

    print(f"{ds.version} {scene}, sample {clip.meta['sample_tokens'][-1]}: {len(sweep)} returns "
          f"({(~clip.history_valid[-1]).sum()} near-sensor returns dropped), camera offsets {clip.meta['camera_time_offsets_us']} us")
    print(f"action over 0.5 s ({how}): dx {action[0]:.2f} m, dy {action[1]:.2f} m, dyaw {np.degrees(action[2]):.2f} deg")
    print("\n| data | history | CD imagined vs LiDAR copy | CD ground plane vs copy | CD imagined vs truth | "
          "CD copy vs truth | returns imagined / now |")
    print("|---|---|---:|---:|---:|---:|---:|")

    def row(name, s):
        t = lambda k: f"{s[k]:.2f}" if k in s else "-"
        print(f"| {name} | 1 frame | {t('imagined vs copy')} | {t('ground vs copy')} | {t('imagined vs truth')} | "
              f"{t('copy vs truth')} | {s['returns imagined']} / {s['returns now']} |")

    row(f"real nuScenes ({scene})", real)
    if args.synthtown > 0:
        syn = synthtown_scores(env, model, checkpoint, args.synthtown)
        mean = {k: float(np.mean([s[k] for s in syn])) for k in syn[0]}
        mean["returns imagined"], mean["returns now"] = int(mean["returns imagined"]), int(mean["returns now"])
        row(f"SynthTown test (mean of {len(syn)})", mean)
    env.close()

    small = resize_clip(clip, tuple(model.config.image_size))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    save_png(args.out, small, sweep, imagined,
             f"real LIDAR_TOP sweep, {ds.version} {scene}\n{len(sweep)} returns ({(~clip.history_valid[-1]).sum()} near-sensor returns dropped)",
             f"imagined +0.5 s from these six images (shipped SynthTown model)\n"
             f"CD vs LiDAR copy {real['imagined vs copy']:.1f} m$^2$, ground plane {real['ground vs copy']:.1f} m$^2$")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

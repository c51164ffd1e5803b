"""ViDAR-Imagine-v0: the ViDAR world model behind a gymnasium env, and the planners' branching call.

    env = gym.make("ViDAR-Imagine-v0")               # shipped checkpoint, SynthTown history clips
    obs, info = env.reset(seed=0)                     # or options={"history": clip}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

`reset` encodes the history clip (6 cameras x H frames) into the model's BEV
state and returns the clip's current LiDAR sweep (frame H-1) resampled onto the
env's rig: that frame is observed, not imagined (the model's occupancy head is
trained on futures only). Every `step(action)` runs one decoder step (0.5 s),
the occupancy head and the argmax ray read-out along the rig's rays, and
returns the imagined cloud in the new frame's LiDAR coordinates.

With `observed_collisions=True` (or "moving") the predicted collision is also raised where the ego box
along the step holds a return of the newest history sweep (`envs/observed.py`): where it is, or, on an
object that moved between the last two sweeps, carried on at its velocity. The ego's own LiDAR showed
something there, which the model's 1.6 m grid may have lost (a pole) or never moves (a car; the model
keeps cars where they stood). `observed_collisions="still"` uses only the returns that stood still over
the history's sweeps (up to 3).
"""
from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import torch

from vidar_world.clip import Clip, collate
from vidar_world.geometry import EGO_MOTION_HIGH, KEYFRAME_DT, ForecastGrid, apply_action, se2_matrix

from .readout import model_readout, occupancy_offset
from .core import (DEFAULT_HORIZON, DEFAULT_NUM_SCENES, DEFAULT_TOWN_SEEDS, DrivingEnv, Frame, as_world_config,
                   default_world_config)
from .observed import OwnSweeps
from .rewards import EgoFootprint, StepContext, footprint_indices, footprint_occupancy

_PRETRAINED = None


class SharedModel:
    """A handle on a model that `copy.deepcopy` leaves shared.

    gym.make keeps the keywords in `env.spec` and deep-copies them on every
    `spec.make()` (check_env re-makes the env once per render mode): envs built
    from one spec share one read-only model instead of copying it (the model
    may not even be deep-copyable).
    """

    def __init__(self, model):
        self.model = model

    def __deepcopy__(self, memo):
        return self

    def __repr__(self) -> str:
        return f"SharedModel({type(self.model).__name__})"


def share_model_in_spec(spec):
    """Replace a model object in `spec.kwargs` by a `SharedModel` (see there)."""
    if spec is not None and isinstance(spec.kwargs.get("model"), torch.nn.Module):
        spec.kwargs["model"] = SharedModel(spec.kwargs["model"])
    return spec


class SharesModelInSpec:
    """Mixin for envs that take `model=`: the spec gym.make stores shares the model (see `SharedModel`)."""

    @property
    def spec(self):
        return getattr(self, "_spec", None)

    @spec.setter
    def spec(self, value):
        self._spec = share_model_in_spec(value)


def resolve_model(model):
    """`None` -> `vidar_world.load_pretrained()` (cached per process); a path -> `checkpoints.load_model`;
    a `ViDAR` -> itself. Always returned in eval mode."""
    global _PRETRAINED
    if isinstance(model, SharedModel):
        model = model.model
    if model is None:
        if _PRETRAINED is None:
            import vidar_world

            loader = getattr(vidar_world, "load_pretrained", None)
            if loader is None:
                raise FileNotFoundError(
                    "ViDAR-Imagine-v0 with no model= needs the shipped checkpoint through vidar_world.load_pretrained(), "
                    "which this install does not provide yet; pass model=ViDAR(...) or model='path/to/checkpoint.pt'")
            try:
                _PRETRAINED = loader()
            except FileNotFoundError as e:
                raise FileNotFoundError(f"ViDAR-Imagine-v0: the shipped checkpoint is not there yet ({e}); "
                                        "pass model=ViDAR(...) or model='path/to/checkpoint.pt'") from None
        model = _PRETRAINED
    elif isinstance(model, (str, bytes)) or hasattr(model, "__fspath__"):
        from vidar_world.checkpoints import load_model

        model = load_model(model)
    if not isinstance(model, torch.nn.Module) or not hasattr(model, "encode_batch"):
        raise ValueError(f"model must be a vidar_world.model.ViDAR, a checkpoint path or None, got {type(model).__name__}")
    return model.eval()


def model_config(model):
    return getattr(model, "config", None) or getattr(model, "cfg")


def resample_to_rig(points: np.ndarray, valid: np.ndarray, rig) -> tuple[np.ndarray, np.ndarray]:
    """A cloud `[M, 3]` (LiDAR frame) -> the rig's rays `[N, 3]`, `[N]` bool.

    Each return goes to the ray of the nearest elevation and azimuth; a ray keeps
    its nearest return. A cloud cast by this rig maps onto itself exactly, a
    foreign one (another sensor, a nuScenes sweep) is resampled.
    """
    p = np.asarray(points, dtype=np.float64)[np.asarray(valid, bool)]
    N = rig.num_rays
    out_p, out_v = np.zeros((N, 3), np.float32), np.zeros(N, bool)
    if len(p) == 0:
        return out_p, out_v
    r = np.linalg.norm(p, axis=1)
    keep = r > 1e-6
    p, r = p[keep], r[keep]
    el = np.arcsin(np.clip(p[:, 2] / r, -1, 1))
    az = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2 * np.pi)
    elevs = np.asarray(rig.elevations)
    beams, azs = rig.shape
    b = np.abs(el[:, None] - elevs[None]).argmin(1)
    half = 0.5 * (elevs[1] - elevs[0]) if beams > 1 else np.inf
    inside = np.abs(el - elevs[b]) <= half + 1e-6  # beyond the rig's field of view: dropped
    a = np.round(az / (2 * np.pi / azs)).astype(np.int64) % azs
    ray = (b * azs + a)[inside]
    p, r = p[inside], r[inside]
    order = np.lexsort((r, ray))  # by ray, nearest first
    ray, p = ray[order], p[order]
    first = np.ones(len(ray), bool)
    first[1:] = ray[1:] != ray[:-1]
    out_p[ray[first]] = p[first].astype(np.float32)
    out_v[ray[first]] = True
    return out_p, out_v


def history_only(clip: Clip) -> Clip:
    """The clip without its future frames (what the encoder reads; clips of any F then batch together)."""
    H = clip.num_history
    if clip.num_future == 0:
        return clip
    return dataclasses.replace(clip, ego_poses=clip.ego_poses[:H], future_points=clip.future_points[:0],
                               future_valid=clip.future_valid[:0], actions=clip.actions[:H - 1])


class ImagineSimulator:
    """B rows of imagined LiDAR: one batched model call per reset / step."""

    imagined = True

    def __init__(self, model, rig, num_envs: int, lidar_to_ego: np.ndarray, collision_threshold: float | None = None,
                 footprint: EgoFootprint = EgoFootprint(), observed_collisions: bool | str = False):
        self.model = model
        self.cfg = model_config(model)
        self.grid: ForecastGrid = self.cfg.grid
        self.rig = rig
        self.num_envs = int(num_envs)
        if self.num_envs < 1:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        self.num_rays = rig.num_rays
        self.rig_shape = tuple(rig.shape)
        self.lidar_to_ego = np.asarray(lidar_to_ego, dtype=np.float64)
        self.device = next(model.parameters()).device
        self.directions = torch.as_tensor(rig.directions(), dtype=torch.float32, device=self.device)
        # the same rays every step: precomputed trilinear weights (envs.readout), same rule as model.read_out
        self.readout = model_readout(model, rig.directions())
        self.footprint = torch.as_tensor(footprint_indices(self.grid, self.lidar_to_ego, footprint), device=self.device)
        self.collision_threshold = resolve_collision_threshold(model, collision_threshold, observed_collisions)
        self.observed_collisions = observed_mode(observed_collisions)  # None, "still" or "moving"
        self.ego_box = footprint
        self.observed: list = [None] * self.num_envs  # per row: the OwnSweeps of its history
        self.state = None  # BEVState [B, ...]

    def prepare_history(self, clip: Clip) -> Clip:
        """Make a caller's clip fit the model: images resized to `image_size` when they differ."""
        size = tuple(self.cfg.image_size)
        if tuple(clip.images.shape[2:4]) != size:
            try:
                from vidar_world.data.resize import resize_clip
            except ImportError:
                raise ValueError(f"options['history']: images are {tuple(clip.images.shape[2:4])}, the model expects "
                                 f"{size}, and vidar_world.data.resize is not available to resize them") from None
            clip = resize_clip(clip, size)
        if clip.num_history < 1:
            raise ValueError("options['history']: the clip has no history frame")
        return clip

    def _splice(self, rows: np.ndarray, new) -> None:
        B = self.num_envs
        if self.state is None or (len(rows) == B and np.array_equal(rows, np.arange(B))):
            if len(rows) != B:  # first start must cover every row (reset of all envs)
                raise RuntimeError("the first reset must start every row")
            self.state = new
            return
        idx = np.arange(B)
        idx[rows] = B + np.arange(len(rows))
        self.state = type(new).cat([self.state, new]).index_select(torch.as_tensor(idx, device=self.device))

    def _encode(self, clips: list[Clip]):
        """Encode clips in one batch per (history length, image size) group, back in the given order."""
        groups: dict[tuple, list[int]] = {}
        for i, c in enumerate(clips):
            groups.setdefault((c.num_history,) + tuple(c.images.shape[2:4]), []).append(i)
        states, order = [], []
        for idx in groups.values():
            batch = collate([clips[i] for i in idx]).to(self.device)
            batch.images = batch.images.contiguous()  # collate permutes to [B, H, 6, 3, h, w]; keep the encoder's views valid
            states.append(self.model.encode_batch(batch))
            order += idx
        state = states[0] if len(states) == 1 else type(states[0]).cat(states)
        if order != sorted(order):
            state = state.index_select(torch.as_tensor(np.argsort(order), device=self.device))
        return state

    @torch.no_grad()
    def start(self, rows, clips, worlds) -> Frame:
        rows = np.asarray(rows, dtype=np.int64)
        self._splice(rows, self._encode([history_only(c) for c in clips]))
        if self.observed_collisions:
            for r, c in zip(rows, clips):
                self.observed[r] = OwnSweeps.of_clip(c, self.grid, moving=self.observed_collisions == "moving")
        pts, val = zip(*[resample_to_rig(c.history_points[-1], c.history_valid[-1], self.rig) for c in clips])
        b = len(rows)
        return Frame(np.stack(pts), np.stack(val), np.zeros(b, bool), np.zeros(b), None)

    @torch.no_grad()
    def advance(self, rows, motions, poses=None, times=None, *, steps) -> Frame:
        """One decoder step of `rows`; `steps [b]`: the future step each row reaches (1 = the first after its
        history was encoded), for a read-out whose return threshold is per step."""
        rows = np.asarray(rows, dtype=np.int64)
        b = len(rows)
        if b == 0:
            n = self.num_rays
            return Frame(np.zeros((0, n, 3), np.float32), np.zeros((0, n), bool), np.zeros(0, bool), np.zeros(0), None)
        full = b == self.num_envs and np.array_equal(rows, np.arange(b))
        state = self.state if full else self.state.index_select(torch.as_tensor(rows, device=self.device))
        action = torch.as_tensor(np.asarray(motions, dtype=np.float32), device=self.device)
        state = self.model.step(state, action)
        if full:
            self.state = state
        else:
            idx = np.arange(self.num_envs)
            idx[rows] = self.num_envs + np.arange(b)
            self.state = type(state).cat([self.state, state]).index_select(torch.as_tensor(idx, device=self.device))
        logits = self.model.occupancy(state)
        points, _, valid = self.readout(logits, steps)
        logits = logits - occupancy_offset(self.model)  # as branch_rollout: 0 = as likely as no return
        prob = footprint_occupancy(logits, self.footprint).cpu().numpy().astype(np.float64)
        if self.observed_collisions:  # a return of the sweeps inside the ego box: certain (1.0)
            done = np.broadcast_to(np.asarray(steps), (b,)) - 1  # steps before this one
            for k, r in enumerate(rows):
                motion = np.asarray(motions[k], np.float64)
                start = np.asarray(poses[k], np.float64) @ np.linalg.inv(se2_matrix(*motion))  # the pose before the step
                hit = self.observed[r].hits(motion.reshape(1, 1, 3), footprint=self.ego_box, start_pose=start,
                                            start_ahead=KEYFRAME_DT * float(done[k]))
                prob[k] = 1.0 if bool(hit[0, 0]) else prob[k]
        return Frame(points.cpu().numpy().astype(np.float32), valid.cpu().numpy().astype(bool),
                     prob > self.collision_threshold, prob, logits)



def observed_mode(observed_collisions) -> str | None:
    """`observed_collisions` (False / True / "still" / "moving") -> None, "still" or "moving" (True: "moving")."""
    if isinstance(observed_collisions, (bool, np.bool_)):
        return "moving" if observed_collisions else None
    if isinstance(observed_collisions, str) and observed_collisions in ("still", "moving"):
        return observed_collisions
    raise ValueError(f"observed_collisions must be False, True, 'still' or 'moving', got {observed_collisions!r}")


def resolve_collision_threshold(model, collision_threshold: float | None, observed_collisions: bool | str = False) -> float:
    """The predicted-collision threshold: the caller's, else the one tuned for the checkpoint and the flag
    (`ModelConfig.collision_threshold`, 0.5 for checkpoints that have none; with `observed_collisions`
    "still", its `observed_collision_threshold`, with "moving" (or True) its `observed_moving_collision_threshold`,
    falling back to the still one, where it has them)."""
    mode = observed_mode(observed_collisions)
    if collision_threshold is None:
        cfg = model_config(model)
        keys = {None: (), "still": ("observed_collision_threshold",),
                "moving": ("observed_moving_collision_threshold", "observed_collision_threshold")}[mode]
        for key in keys:
            if getattr(cfg, key, None) is not None:
                return float(getattr(cfg, key))
        return float(cfg.collision_threshold)
    if not 0.0 < collision_threshold < 1.0:
        raise ValueError(f"collision_threshold must lie in (0, 1), got {collision_threshold}")
    return float(collision_threshold)


def build_imagine(model, world_config, num_envs: int, collision_threshold: float | None,
                  observed_collisions: bool | str = False):
    """-> (ImagineSimulator, world config). The world config's cameras follow the model's image size
    when no config is given; its LiDAR rig is the env's rig."""
    from vidar_world.world.sensors import LidarRig

    model = resolve_model(model)
    cfg = model_config(model)
    world_config = as_world_config(world_config)
    if world_config is None:
        world_config = default_world_config(cfg.image_size)
    elif (world_config.camera.height, world_config.camera.width) != tuple(cfg.image_size):
        # the town does not depend on the image size: render SynthTown clips at the model's size
        world_config = dataclasses.replace(world_config, camera=dataclasses.replace(
            world_config.camera, height=int(cfg.image_size[0]), width=int(cfg.image_size[1])))
    rig = LidarRig(world_config.lidar)
    sim = ImagineSimulator(model, rig, num_envs, rig.lidar_to_ego, collision_threshold,
                           observed_collisions=observed_collisions)
    return sim, world_config


class ImagineEnv(SharesModelInSpec, DrivingEnv, gym.Env):
    """``ViDAR-Imagine-v0``. Keywords (all optional, all valid in `gym.make`):

    model: a `ViDAR`, a checkpoint path, or None for `vidar_world.load_pretrained()`.
    world_config: `WorldConfig` or dict: the SynthTown towns and the LiDAR rig (its `lidar`
        section fixes N = beams x azimuths); cameras are set to the model's image size.
    town_seeds, num_scenes: a seed draws town = town_seeds[i] and clip index j < num_scenes.
    horizon: steps per episode (truncation), default 6 = 3 s; any positive number.
    action_mode: "normalized" (Box(-1, 1)) or "ego_motion" (physical), see `envs.spaces`.
    reward_fn, termination_fn: see `envs.rewards` (default progress - collision penalty).
    bev: add the "bev" uint8 occupancy image to the observation.
    flat: 1-D "points" [N*3] and "range_image" [beams*azimuths] (for stable-baselines3).
    collision_threshold: predicted collision when max sigmoid(logit) in the footprint exceeds it (default:
        the checkpoint's, tuned on validation starts: `ModelConfig.collision_threshold`).
    observed_collisions: True / "moving": also predict a collision where a return of the newest history sweep
        lies inside the ego box (those of objects that moved carried on at their velocity); "still": only the
        returns that stood still over the history's sweeps (module docstring). The default threshold is then the
        checkpoint's `observed_moving_collision_threshold` / `observed_collision_threshold` (tuned the same way)
        where it has one.
    render_mode: "rgb_array" | "rerun" | None; rerun: `RerunLogger.open` keywords.
    """

    def __init__(self, model=None, world_config=None, *, town_seeds=DEFAULT_TOWN_SEEDS,
                 num_scenes: int = DEFAULT_NUM_SCENES, horizon: int = DEFAULT_HORIZON, action_mode: str = "normalized",
                 reward_fn=None, termination_fn=None, bev: bool = False, flat: bool = False, collision_threshold: float | None = None,
                 observed_collisions: bool | str = False, render_mode: str | None = None, rerun: dict | None = None):
        sim, world_config = build_imagine(model, world_config, 1, collision_threshold, observed_collisions)
        self.model = sim.model
        self._setup(sim, world_config=world_config, town_seeds=town_seeds, num_scenes=num_scenes,
                    action_mode=action_mode, horizon=horizon, reward_fn=reward_fn, termination_fn=termination_fn,
                    bev=bev, flat=flat, render_mode=render_mode, rerun=rerun)

    @property
    def state(self):
        """The model's current `BEVState` (batch 1): hand it to `branch_rollout` (with
        `steps_done=env.steps_done`) to plan from here."""
        return self.core.sim.state

    @property
    def steps_done(self) -> int:
        """Decoder steps since the history of this episode was encoded (the future step the last cloud is of)."""
        return int(self.core.t[0])


def branch_rollout(model, state, actions, *, directions=None, reward_fn=None, lidar_to_ego=None,
                   collision_threshold: float | None = None, return_logits: bool = True, steps_done: int = 0) -> dict:
    """Roll out K action sequences of length T from one encoded state, in one batch.

    model: a `ViDAR`; state: `BEVState` of batch 1 (repeated K times) or K;
    actions: `[K, T, 3]` physical ego-motions `(dx, dy, dyaw)` (tensor or array);
    directions: `[N, 3]` rig rays (default: the default `WorldConfig` rig).
    Returns a dict of tensors on the model's device:
      points `[K, T, N, 3]`, valid `[K, T, N]` bool, logits `[K, T, Z, H, W]` (if return_logits; minus the
      model's `occupancy_offset`, so that 0 means "as likely as no return" for every model),
      rewards `[K, T]`, collision `[K, T]` bool (collision_prob above `collision_threshold`, default the
      checkpoint's as in the env), collision_prob `[K, T]`, action_clipped `[K, T]` bool.
    steps_done: decoder steps `state` is past its history's encoding (0 for a fresh `encode_batch`; an
    env's `steps` mid-episode), so that a read-out whose return threshold is per future step uses the right one.
    Actions are clipped to the physical bounds the envs clip to (`spaces.clip_ego_motion`), so
    a branch scores what stepping the env with the same actions scores.
    Rewards: `reward_fn(StepContext)` per (k, t) if given (ego_pose relative to "now"),
    else the default `ProgressReward` computed in batch. The decoder and head run under the
    caller's grad mode; the read-out (argmax, `envs.readout`) has no gradient.
    """
    from .rewards import ProgressReward
    from .spaces import check_action_dtype, clip_ego_motion

    cfg = model_config(model)
    device = next(model.parameters()).device
    check_action_dtype(actions.dtype if isinstance(actions, torch.Tensor) else np.asarray(actions).dtype,
                       "branch_rollout: actions")
    a = torch.as_tensor(actions, dtype=torch.float32, device=device)
    if a.dim() != 3 or a.shape[-1] != 3:
        raise ValueError(f"branch_rollout: actions must be [K, T, 3], got {tuple(a.shape)}")
    if not torch.isfinite(a).all():
        raise ValueError("branch_rollout: actions contain NaN or infinite values")
    K, T = a.shape[:2]
    if K == 0 or T == 0:
        raise ValueError(f"branch_rollout: actions [K, T, 3] need at least one branch and one step, got K={K}, T={T}")
    a, clipped = clip_ego_motion(a)  # the env's own bounds
    collision_threshold = resolve_collision_threshold(model, collision_threshold)
    if state.batch_size == 1 and K != 1:
        state = state.repeat_interleave(K)
    elif state.batch_size != K:
        raise ValueError(f"branch_rollout: state has batch {state.batch_size}, expected 1 or K={K}")
    if lidar_to_ego is None:
        lidar_to_ego = state.lidar_to_ego[0].detach().cpu().numpy()
    if directions is None:
        from vidar_world.world.config import WorldConfig
        from vidar_world.world.sensors import LidarRig

        directions = LidarRig(WorldConfig().lidar).directions()
    readout = model_readout(model, directions)
    fp = torch.as_tensor(footprint_indices(cfg.grid, lidar_to_ego), device=device)
    pts, val, logs, probs = [], [], [], []
    for t in range(T):
        state = model.step(state, a[:, t])
        logits = model.occupancy(state)
        p, _, v = readout(logits, steps_done + t + 1)
        pts.append(p)
        val.append(v)
        logits = logits - occupancy_offset(model)
        probs.append(footprint_occupancy(logits, fp))
        if return_logits:
            logs.append(logits)
    out = {"points": torch.stack(pts, 1), "valid": torch.stack(val, 1), "collision_prob": torch.stack(probs, 1),
           "action_clipped": clipped}
    out["collision"] = out["collision_prob"] > collision_threshold
    if return_logits:
        out["logits"] = torch.stack(logs, 1)
    if reward_fn is None:
        r = ProgressReward()
        out["rewards"] = a[..., 0] * r.progress_scale - r.collision_penalty * out["collision"].float()
    else:
        rewards = torch.zeros(K, T)
        an = a.detach().cpu().numpy().astype(np.float64)
        for k in range(K):
            pose = np.eye(4)
            for t in range(T):
                pose = apply_action(pose, an[k, t])
                ctx = StepContext(
                    step=t + 1, horizon=T, ego_motion=an[k, t], ego_pose=pose.copy(),
                    points=out["points"][k, t].detach().cpu().numpy(), valid=out["valid"][k, t].cpu().numpy(),
                    collision=bool(out["collision"][k, t]), collision_prob=float(out["collision_prob"][k, t]),
                    occupancy=out["logits"][k, t] if return_logits else None, grid=cfg.grid,
                    lidar_to_ego=np.asarray(lidar_to_ego), imagined=True)
                rewards[k, t] = float(reward_fn(ctx)[0])
        out["rewards"] = rewards.to(device)
    return out


__all__ = ["ImagineEnv", "ImagineSimulator", "branch_rollout", "resolve_model", "resample_to_rig", "EGO_MOTION_HIGH"]

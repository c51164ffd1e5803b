"""Observation and action spaces, and the action mapping of both driving envs.

Action modes
------------
- ``"normalized"`` (default): ``Box(-1, 1, (3,), float32)``. Each component is
  mapped *linearly* onto the physical ego-motion bounds of
  `vidar_world.geometry` (per 0.5 s keyframe step)::

      dx   in [EGO_MOTION_LOW[0], EGO_MOTION_HIGH[0]] = [-2, 10] m
      dy   in [-2, 2] m
      dyaw in [-0.8, 0.8] rad

  ``physical = low + (a + 1) / 2 * (high - low)``, so ``a = -1`` is the lower
  bound, ``a = +1`` the upper one and ``a = 0`` the box centre
  ``(4 m, 0 m, 0 rad)`` (8 m/s straight ahead), not standstill. Use
  `ego_motion_to_normalized` to find the normalised action of a motion.
- ``"ego_motion"``: ``Box(EGO_MOTION_LOW, EGO_MOTION_HIGH, (3,), float32)`` in
  physical units ``(dx, dy, dyaw)``.

Out-of-bounds policy
--------------------
An action of the wrong shape, with NaN or infinite entries, or of a complex or
bool dtype, raises ``ValueError``. A finite action outside the box is *clipped* to the box (each
component independently) and the step's ``info`` reports it:
``info["action_clipped"] = True`` and ``info["action_requested"]`` holds the
action as given. The physical motion that was applied is always in
``info["ego_motion"]``; it always lies in the physical bounds
(`clip_ego_motion`, which `imagine.branch_rollout` applies too).

Observation
-----------
A flat ``Dict`` of fixed-size arrays (stable-baselines3 refuses nested Dicts):

- ``"points"``: ``[N, 3]`` float32, one point per rig ray, in the current
  step's LiDAR frame (sensor at the origin); rays with no return are ``0``.
- ``"valid"``: ``[N]`` uint8 ``0/1`` (a ``Box`` of uint8, which both checkers accept).
- ``"range_image"``: ``[beams, azimuths]`` float32 ranges in metres, ``0`` for no return.
- With ``flat=True`` "points" is ``[N * 3]`` and "range_image" ``[beams * azimuths]``
  (for stable-baselines3's default policies).
- ``"bev"`` (only with ``bev=True``): ``[H, W, 1]`` uint8 obstacle occupancy
  in the forecast grid (255 = occupied), rows along x (forward), columns along y.
"""
from __future__ import annotations

import numpy as np
import torch
from gymnasium import spaces

from vidar_world.geometry import EGO_MOTION_HIGH, EGO_MOTION_LOW

ACTION_MODES = ("normalized", "ego_motion")
# Bound of every point coordinate and range in an observation. Real returns stop
# at the rig's max range (about 70 m) and imagined ones at the forecast volume's
# corner (|(51.2, 51.2, 5)| = 72.6 m); 100 m leaves headroom for larger configs,
# and the envs clip to it so an observation never leaves its space.
MAX_RANGE = 100.0


def check_action_mode(action_mode: str) -> str:
    if action_mode not in ACTION_MODES:
        raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
    return action_mode


def action_space(action_mode: str = "normalized") -> spaces.Box:
    """The single-env action space of `action_mode`: a `Box` of shape `(3,)`, float32."""
    check_action_mode(action_mode)
    if action_mode == "normalized":
        return spaces.Box(-1.0, 1.0, (3,), np.float32)
    return spaces.Box(EGO_MOTION_LOW.astype(np.float32), EGO_MOTION_HIGH.astype(np.float32), (3,), np.float32)


def normalized_to_ego_motion(a) -> np.ndarray:
    """`[..., 3]` in [-1, 1] -> `[..., 3]` physical `(dx, dy, dyaw)` (float64), linear per component."""
    a = np.asarray(a, dtype=np.float64)
    return EGO_MOTION_LOW + (a + 1.0) * 0.5 * (EGO_MOTION_HIGH - EGO_MOTION_LOW)


def ego_motion_to_normalized(m) -> np.ndarray:
    """Inverse of `normalized_to_ego_motion`: physical `[..., 3]` -> `[..., 3]` (float64)."""
    m = np.asarray(m, dtype=np.float64)
    return 2.0 * (m - EGO_MOTION_LOW) / (EGO_MOTION_HIGH - EGO_MOTION_LOW) - 1.0


def check_action_dtype(dtype, where: str = "action") -> None:
    """Complex and bool actions are refused (a cast would drop the imaginary part / turn flags into 0 and 1)."""
    kind = np.dtype(dtype).kind if not isinstance(dtype, torch.dtype) else (
        "c" if dtype.is_complex else "b" if dtype == torch.bool else "f")
    if kind == "c":
        raise ValueError(f"{where}: complex values are not actions (got dtype {dtype}); pass real numbers (dx, dy, dyaw)")
    if kind == "b":
        raise ValueError(f"{where}: bool values are not actions (got dtype {dtype}); pass real numbers (dx, dy, dyaw)")


def _as_float(x, where: str = "action") -> np.ndarray:
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: cannot convert {type(x).__name__} to a float array: {e}") from None
    check_action_dtype(a.dtype, where)
    try:
        return a.astype(np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: cannot convert {type(x).__name__} to a float array: {e}") from None


def clip_ego_motion(motion):
    """Physical ego-motions `[..., 3]` clipped to the envs' bounds `[EGO_MOTION_LOW, EGO_MOTION_HIGH]`.

    -> `(clipped, out_of_bounds [...] bool)`; numpy in, numpy out (float64); a torch tensor in,
    tensors out (its dtype and device; gradients pass through the in-bounds entries).
    """
    lo, hi = EGO_MOTION_LOW, EGO_MOTION_HIGH
    tol = 1e-6 * np.maximum(1.0, np.abs(hi - lo))  # float32 rounding of a bound is not out of bounds
    if isinstance(motion, torch.Tensor):
        tlo, thi, ttol = (torch.as_tensor(v, dtype=motion.dtype, device=motion.device) for v in (lo, hi, tol))
        out = ((motion < tlo - ttol) | (motion > thi + ttol)).any(-1)
        return torch.maximum(torch.minimum(motion, thi), tlo), out
    m = np.asarray(motion, dtype=np.float64)
    return np.clip(m, lo, hi), np.any((m < lo - tol) | (m > hi + tol), axis=-1)


def process_actions(actions, action_mode: str, num: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate and map a batch of actions: `[num, 3]` -> physical `[num, 3]` float64.

    Returns `(ego_motion [num, 3], clipped [num] bool, requested [num, 3] float64)`.
    Wrong shape or NaN/inf -> `ValueError`; finite out-of-box values are clipped
    (see the module docstring).
    """
    a = _as_float(actions)
    if a.shape != (num, 3):
        raise ValueError(f"actions: expected shape ({num}, 3) = (num_envs, (dx, dy, dyaw)) [{action_mode}], got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.where(~np.all(np.isfinite(a), axis=1))[0].tolist()
        raise ValueError(f"action: NaN or infinite values in env(s) {bad}: {a[bad].tolist()}")
    space = action_space(action_mode)
    lo, hi = space.low.astype(np.float64), space.high.astype(np.float64)
    # float32 rounding of the bounds must not count as out of bounds
    tol = 1e-6 * np.maximum(1.0, np.abs(hi - lo))
    clipped = np.any((a < lo - tol) | (a > hi + tol), axis=1)
    a_c = np.clip(a, lo, hi)
    motion = normalized_to_ego_motion(a_c) if action_mode == "normalized" else a_c
    motion, _ = clip_ego_motion(motion)
    return motion, clipped, a


def process_action(action, action_mode: str) -> tuple[np.ndarray, bool, np.ndarray]:
    """One action `(3,)` -> `(ego_motion (3,), clipped, requested (3,))`; see `process_actions`."""
    a = _as_float(action)
    if a.shape != (3,):
        raise ValueError(f"action: expected shape (3,) = (dx, dy, dyaw) [{action_mode}], got {a.shape}")
    m, c, r = process_actions(a[None], action_mode, 1)
    return m[0], bool(c[0]), r[0]


def observation_space(num_rays: int, rig_shape: tuple[int, int], bev_shape: tuple[int, int] | None = None,
                      flat: bool = False) -> spaces.Dict:
    """The single-env observation space (see the module docstring for the keys).

    `flat=True` gives "points" `[N * 3]` and "range_image" `[beams * azimuths]`
    (the same values, row-major): stable-baselines3's default policies expect 1-D
    vectors or images and its checker warns on `[N, 3]`.
    """
    beams, az = (int(s) for s in rig_shape)
    if beams * az != num_rays:
        raise ValueError(f"observation_space: rig shape {rig_shape} does not hold {num_rays} rays")
    d = {
        "points": spaces.Box(-MAX_RANGE, MAX_RANGE, (num_rays * 3,) if flat else (num_rays, 3), np.float32),
        "valid": spaces.Box(0, 1, (num_rays,), np.uint8),
        "range_image": spaces.Box(0.0, MAX_RANGE, (beams * az,) if flat else (beams, az), np.float32),
    }
    if bev_shape is not None:
        d["bev"] = spaces.Box(0, 255, (int(bev_shape[0]), int(bev_shape[1]), 1), np.uint8)
    return spaces.Dict(d)


def make_observation(points, valid, rig_shape, bev=None, flat: bool = False) -> dict[str, np.ndarray]:
    """Arrays of one env -> observation dict inside `observation_space`.

    points `[N, 3]`, valid `[N]` bool, bev `[H, W]` uint8 or None.
    Points of invalid rays are zeroed so the observation is a function of the
    returns only (imagined and true clouds then compare without padding noise).
    """
    p = np.asarray(points, dtype=np.float32)
    v = np.asarray(valid, dtype=bool)
    p = np.where(v[:, None], np.clip(p, -MAX_RANGE, MAX_RANGE), 0.0).astype(np.float32)
    rng = np.linalg.norm(p, axis=1).astype(np.float32)
    obs = {
        "points": p,
        "valid": v.astype(np.uint8),
        "range_image": np.clip(rng, 0.0, MAX_RANGE).reshape(rig_shape).astype(np.float32),
    }
    if bev is not None:
        obs["bev"] = np.asarray(bev, dtype=np.uint8)[..., None]
    if flat:
        obs["points"] = obs["points"].reshape(-1)
        obs["range_image"] = obs["range_image"].reshape(-1)
    return obs

"""Scoring driving episodes: intervals that say how sure a rate is, and what a collision was.

`precision_recall(pred, true)`: of predicted collisions (or any boolean event).

`wilson_interval(k, n)`: the 95% Wilson score interval of a success rate k / n (it stays
inside [0, 1] and is honest at k = 0 or k = n, where the normal interval collapses).

`collision_cause(world, pose, time, ego_motion)`: what the ego box overlaps at a true
collision in SynthTown, and whether any policy could have avoided it from there:
    "static"      a building, pole, tree or parked car          (avoidable)
    "car"         any other contact with a moving car            (avoidable: room could have been left)
    "car_rear"    a moving car closed from behind while the ego stood or crept
                  (ego step under `slow` m per 0.5 s)            (unavoidable)
    "car_side"    a moving car crossing from the side: its centre beside the ego box
                  and its velocity pointing at the ego            (unavoidable)
The scripted cars ignore the ego (world/actors.py), so rear and side hits are the
traffic's fault, not the planner's; they are counted apart so policies compare on
the collisions they own.

`static_obstacle_hit(world, pose)`: which kinds of static box (`vidar_world.world.town.obstacle_kinds`: pole,
trunk, parked car, building) the ego box overlaps, to tell a missed pole from a missed building.
"""
from __future__ import annotations

import math

import numpy as np

from vidar_world.world.ego import boxes_overlap, footprint

UNAVOIDABLE = ("car_rear", "car_side")


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% (z = 1.96) Wilson score interval `(low, high)` of the rate k / n."""
    if n <= 0 or not 0 <= k <= n:
        raise ValueError(f"wilson_interval: need 0 <= k <= n and n > 0, got k={k}, n={n}")
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def mean_interval(x) -> tuple[float, float, float]:
    """`(mean, low, high)`: the mean and its 95% normal interval (1.96 standard errors)."""
    x = np.asarray(x, np.float64)
    if x.size == 0:
        raise ValueError("mean_interval: no values")
    m = float(x.mean())
    se = float(x.std(ddof=1) / math.sqrt(x.size)) if x.size > 1 else 0.0
    return m, m - 1.96 * se, m + 1.96 * se


def episode_summary(rows: list[dict]) -> dict:
    """Episode rows (`success`, `collision`, `cause`, `progress_m`) -> success count and its Wilson interval,
    own / unavoidable collision counts, and the mean progress with its 95% interval."""
    n, succ = len(rows), sum(bool(r["success"]) for r in rows)
    unavoidable = sum(bool(r["collision"]) and r.get("cause") in UNAVOIDABLE for r in rows)
    mean, lo, hi = mean_interval([r["progress_m"] for r in rows])
    return {"n": n, "success": succ, "success_ci": wilson_interval(succ, n),
            "own": sum(bool(r["collision"]) for r in rows) - unavoidable, "unavoidable": unavoidable,
            "progress": mean, "progress_ci": (lo, hi)}


def precision_recall(pred, true) -> dict:
    """Precision and recall of boolean predictions: `{"precision", "recall", "predicted", "true", "tp"}`
    (0 where a denominator is empty)."""
    pred, true = np.asarray(pred, bool).ravel(), np.asarray(true, bool).ravel()
    if pred.shape != true.shape:
        raise ValueError(f"precision_recall: {pred.shape} predictions for {true.shape} labels")
    tp = int((pred & true).sum())
    return {"precision": tp / max(int(pred.sum()), 1), "recall": tp / max(int(true.sum()), 1),
            "predicted": int(pred.sum()), "true": int(true.sum()), "tp": tp}


def collision_cause(world, pose: np.ndarray, time: float, ego_motion, slow: float = 0.5, dt: float = 0.1) -> str | None:
    """What the ego box at `pose [4, 4]` overlaps at `time` (module docstring), None if nothing.

    `ego_motion`: the ego's last step `(dx, dy, dyaw)` (m per 0.5 s); a car's velocity is the
    central difference of its pose over `dt` s.
    """
    c0, h0, yaw0 = footprint(np.asarray(pose, np.float64))
    cc, ch, cy = world.cars.footprints(time)
    hit = boxes_overlap(c0, h0, yaw0, cc, ch, cy)
    if not hit.any():
        return "static" if static_overlaps(world, pose).any() else None
    m = int(np.flatnonzero(hit)[np.argmin(np.linalg.norm(cc[hit] - c0, axis=1))])
    R = np.array([[math.cos(yaw0), math.sin(yaw0)], [-math.sin(yaw0), math.cos(yaw0)]])  # world -> ego axes
    rel = R @ (cc[m] - c0)  # car centre in the ego box's frame
    vel = R @ ((world.cars.poses(time + dt)[m, :2] - world.cars.poses(time - dt)[m, :2]) / (2 * dt))
    ego_speed = float(ego_motion[0]) / 0.5
    closing = -(rel @ (vel - [ego_speed, 0.0])) / max(float(np.linalg.norm(rel)), 1e-6)  # m/s towards the ego
    if rel[0] < -h0[0] and float(ego_motion[0]) < slow and closing > 0.5:
        return "car_rear"
    if abs(rel[1]) > h0[1] and abs(rel[0]) < h0[0] + ch[m, 0] and -math.copysign(1.0, rel[1]) * vel[1] > 1.0:
        return "car_side"
    return "car"


def static_overlaps(world, pose: np.ndarray) -> np.ndarray:
    """Bool `[M]`: which of `world.town.obstacles` the ego box at `pose [4, 4]` overlaps."""
    c0, h0, yaw0 = footprint(np.asarray(pose, np.float64))
    ob = world.town.obstacles
    near = np.linalg.norm(ob.center - c0, axis=1) < np.linalg.norm(ob.half, axis=1) + 3.0  # skip the far boxes
    hit = np.zeros(len(near), bool)
    hit[near] = boxes_overlap(c0, h0, yaw0, ob.center[near], ob.half[near], ob.yaw[near])
    return hit


def static_obstacle_hit(world, pose: np.ndarray) -> list[str]:
    """Sorted kinds of the static boxes the ego box at `pose [4, 4]` overlaps (`[]` if none)."""
    from vidar_world.world.town import obstacle_kinds

    return sorted(set(obstacle_kinds(world.town.obstacles.half[static_overlaps(world, pose)]).tolist()))


__all__ = ["UNAVOIDABLE", "static_overlaps", "static_obstacle_hit", "wilson_interval", "mean_interval", "episode_summary", "precision_recall", "collision_cause"]

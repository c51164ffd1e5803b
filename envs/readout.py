"""The env's ray read-out for a fixed LiDAR rig: `vidar_world.raycast.read_out` with precomputed weights.

The env reads the same N rays out of every volume, so the waypoints, the
in-volume mask and the trilinear weights of `raycast.read_out` do not change
from step to step. `RigReadout` computes them once (float64) into a sparse
`[N * M, Z * H * W]` matrix with 8 entries a row; a read-out is then one
sparse x dense product for the whole batch, the argmax along each ray and
`raycast.read_out`'s validity rule (the argmax is not the ray's last in-volume
waypoint; optional `min_logit`). Measured on this 2-core CPU with the default rig
(16,384 rays, 64 x 64 x 16 grid, 47 waypoints): 38 ms instead of 93 ms at batch
1, 89 ms instead of 911 ms at batch 8. Results equal `raycast.read_out` except
on near-ties of the argmax (float32 vs float64 weights; 2 rays in 100,000 in the test). Building the matrix
takes about 0.35 s for that rig, once per process (`rig_readout` caches it).
On the CPU, where the project's C++ kernels build, the same argmax runs in one pass per ray
(`csrc/ray_argmax.cpp`, taps computed on the fly) instead of the sparse product;
`benchmarks/bench_env.py --baseline` times both.
"""
from __future__ import annotations

import contextlib
import hashlib
import warnings
from collections import OrderedDict

import numpy as np
import torch

from vidar_world import raycast
from vidar_world.geometry import ForecastGrid
from vidar_world.model.fused import kernel

_CACHE: "OrderedDict[tuple, RigReadout]" = OrderedDict()


@contextlib.contextmanager
def _quiet_sparse():
    """torch's one-time notes on sparse tensors ("beta", "invariant checks") are not the user's concern."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"(?s).*[Ss]parse", category=UserWarning)
        yield


class RigReadout:
    """Argmax read-out along fixed rays: `logits [B, Z, H, W]` -> `(points [B, N, 3], depth [B, N], valid [B, N])`."""

    def __init__(self, directions, grid: ForecastGrid, step: float = 1.0, min_logit: float | None = None,
                 device="cpu", batch_chunk: int = 32, window: int = 0):
        d = torch.as_tensor(np.asarray(directions, dtype=np.float64))
        d = raycast.unit_directions(d)
        wp, depth, inside = raycast.ray_waypoints(d, grid, step)  # [N, M, 3], [N, M], [N, M]
        N, M = depth.shape
        gc = raycast.volume_grid_coords(wp, grid)  # grid_sample coords: x <-> W (y), y <-> H (x), z <-> Z
        self.grid, self.N, self.M = grid, N, M
        self.depth = depth.float().to(device)  # [N, M]
        self.inside = inside.to(device)  # [N, M]
        self.last = inside.long().cumsum(-1).argmax(-1).to(device)  # [N] index of the last in-volume waypoint
        self.dirs = d.float().to(device)  # [N, 3]
        self.min_logit = min_logit
        self.batch_chunk = int(batch_chunk)
        self.window = int(window)  # soft-argmax refinement (raycast.soft_offset)
        # For the fused kernel (vidar_world.model.fused): waypoints are evenly spaced and the in-volume
        # ones a prefix of each ray (the volume is convex and holds the origin), so a ray is its first
        # waypoint and step in voxel-index coordinates (row, column, bin) and an in-volume count.
        pix = torch.stack([((gc[..., a] + 1) * size - 1) / 2
                           for a, size in ((1, grid.bev_size), (0, grid.bev_size), (2, grid.z_bins))], -1)  # [N, M, 3]
        self.count = inside.sum(-1)
        prefix = torch.arange(M)[None] < self.count[:, None]
        self.kernel_ok = bool((prefix == inside).all()) and M > 1
        self.start = pix[:, 0].float().contiguous()
        self.delta = (pix[:, 1] - pix[:, 0]).float().contiguous()
        self._gc, self._device, self._A = gc, device, None  # the sparse matrix is built on first use

    def _matrix(self) -> torch.Tensor:
        """The trilinear reads of every waypoint as a sparse CSR `[N * M, Z * H * W]` (the path without
        the kernel; about 0.35 s to build for the default rig, so only where it is used)."""
        if self._A is not None:
            return self._A
        gc, grid, device, N, M = self._gc, self.grid, self._device, self.N, self.M
        corners = []
        for a, size in enumerate((grid.bev_size, grid.bev_size, grid.z_bins)):
            # grid_sample, align_corners=False, padding "border": pixel = ((g + 1) * size - 1) / 2, clamped
            x = (((gc[..., a] + 1) * size - 1) / 2).clamp(0, size - 1)
            x0 = x.floor()
            f = x - x0
            corners.append((x0.long(), (x0 + 1).clamp(max=size - 1).long(), f))
        (w0, w1, fw), (h0, h1, fh), (z0, z1, fz) = corners
        cols, vals = [], []
        for zi, wz in ((z0, 1 - fz), (z1, fz)):
            for hi, wh in ((h0, 1 - fh), (h1, fh)):
                for wi, ww in ((w0, 1 - fw), (w1, fw)):
                    cols.append(((zi * grid.bev_size + hi) * grid.bev_size + wi).reshape(-1))
                    vals.append((wz * wh * ww).reshape(-1))
        # CSR straight away: 8 entries a row, columns sorted within the row (a clamped border corner may
        # repeat a column; the product sums repeats, which is what the trilinear weights mean)
        cols, order = torch.stack(cols, 1).sort(dim=1)
        vals = torch.stack(vals, 1).gather(1, order)
        crow = torch.arange(0, 8 * N * M + 1, 8)
        with _quiet_sparse():
            self._A = torch.sparse_csr_tensor(crow, cols.reshape(-1), vals.reshape(-1).float(),
                                             (N * M, grid.z_bins * grid.bev_size * grid.bev_size),
                                             check_invariants=False).to(device)
        return self._A

    @torch.no_grad()
    def __call__(self, logits: torch.Tensor, min_logit=...):
        """`min_logit`: this call's return threshold instead of the one built in: None, a number, or one
        per batch row (`[B]`, e.g. envs at different future steps)."""
        min_logit = self.min_logit if min_logit is ... else min_logit
        if min_logit is not None and not isinstance(min_logit, (int, float)):
            min_logit = torch.as_tensor(min_logit, dtype=torch.float32, device=logits.device).reshape(-1)
            if len(min_logit) != logits.shape[0]:
                raise ValueError(f"read-out: {len(min_logit)} thresholds for a batch of {logits.shape[0]}")
        g = self.grid
        if logits.dim() != 4 or tuple(logits.shape[1:]) != (g.z_bins, g.bev_size, g.bev_size):
            raise ValueError(f"read-out: logits must be [B, {g.z_bins}, {g.bev_size}, {g.bev_size}], got {tuple(logits.shape)}")
        k = kernel() if self.kernel_ok and logits.device.type == "cpu" else None
        pts, dep, val = [], [], []
        for s in range(0, logits.shape[0], self.batch_chunk):  # bounds the [b, N * M] intermediate
            lg = logits[s:s + self.batch_chunk].float()
            b = lg.shape[0]
            if k is not None:
                idx, best, offset = k.ray_argmax(lg.contiguous(), self.start, self.delta, self.count, self.window)
            else:
                with _quiet_sparse():
                    lw = (self._matrix() @ lg.reshape(b, -1).T).T.reshape(b, self.N, self.M)
                lw = lw.masked_fill(~self.inside, float("-inf"))
                best, idx = lw.max(-1)
                offset = raycast.soft_offset(lw, idx, self.window)
            ok = (idx != self.last) & torch.isfinite(best)
            if isinstance(min_logit, torch.Tensor):
                ok &= best >= min_logit[s:s + b, None]
            elif min_logit is not None:
                ok &= best >= min_logit
            dd = raycast.refined_depth(self.depth.expand(b, -1, -1), idx, offset)
            pts.append(dd[..., None] * self.dirs)
            dep.append(dd)
            val.append(ok)
        return torch.cat(pts), torch.cat(dep), torch.cat(val)


def model_readout(model, directions):
    """The read-out the env applies to `model`'s logits on a rig: its ray step, soft-argmax window and
    return threshold (`ViDAR.readout_threshold`: a learned null logit and/or `readout_min_logit`), which
    may depend on the future step. -> `read(logits [B, Z, H, W], steps) -> (points, depth, valid)`,
    `steps` one future step (1 = the first after the history was encoded) or one per row."""
    cfg = model.config
    device = next(model.parameters()).device
    rig = rig_readout(directions, cfg.grid, cfg.ray_step, None, device, cfg.readout_window)

    def read(logits: torch.Tensor, steps=1):
        rows = np.asarray(steps, dtype=np.int64).reshape(-1)
        per_step = {t: model.readout_threshold(t) for t in set(rows.tolist())}
        if len(set(per_step.values())) == 1:  # one threshold for the whole batch (always, for a one-number offset)
            return rig(logits, next(iter(per_step.values())))
        return rig(logits, [per_step[t] for t in rows.tolist()])

    return read


def occupancy_offset(model) -> float:
    """What a voxel's logit is compared with to call it occupied: the model's learned null logit
    ("no return inside the volume", the competitor in every ray's softmax) where it has one, else 0
    (v1: `sigmoid(logit) > 0.5`). The env's collision probability is `sigmoid(logit - offset)`."""
    return float(model.null.detach()) if getattr(model.config, "null_logit", False) else 0.0


def rig_readout(directions, grid: ForecastGrid, step: float = 1.0, min_logit: float | None = None,
                device="cpu", window: int = 0) -> RigReadout:
    """A cached `RigReadout` (one per rig, grid, step, threshold, window and device in this process; LRU of 4)."""
    d = np.ascontiguousarray(np.asarray(directions.detach().cpu() if hasattr(directions, "detach") else directions,
                                        dtype=np.float64))
    key = (hashlib.sha1(d.tobytes()).hexdigest(), d.shape, grid, float(step), min_logit, str(device), int(window))
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    ro = RigReadout(d, grid, step, min_logit, device, window=window)
    _CACHE[key] = ro
    while len(_CACHE) > 4:
        _CACHE.popitem(last=False)
    return ro

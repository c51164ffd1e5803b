"""Multi-group Latent Rendering (ViDAR paper, Sec. 3.2 and supplementary; DESIGN.md section 5).

For every BEV cell q a 2-D ray is cast in the BEV plane from the origin o (the
LiDAR, the centre of the map) through the centre of q, with waypoints
`w_k = o + k * lambda * d`, k = 0, 1, ... (lambda = 1 cell) up to the map border.
Values at waypoints are read bilinearly. Per group g (G groups):

- independent probability   p = sigmoid(Linear_{C->G}(F_bev))                [B, G, H, W]
- conditional probability   P(q) = p(q) * prod_{k: k*lambda < |q - o|} (1 - p(w_k))
  (only waypoints strictly nearer than q), and the same along the ray for the
  waypoints themselves: P(w_k) = p(w_k) * prod_{j < k} (1 - p(w_j))
- ray feature               R(q) = sum_k P(w_k) f(w_k) / (sum_k P(w_k) + eps), the
  normalised expectation over the whole ray to the border, f = Linear_{C->G}(F_bev)
- output                    Linear_{G->C}(P(q) * R(q))                       [B, C, H, W]

As the official code, f is one channel per group and the groups are mapped back to C.
"""
from __future__ import annotations

import math
import warnings

import torch
from torch import nn

from vidar_world.model.fused import full_precision, kernel
from vidar_world.model.numerics import flush_denormals

EPS = 1e-6


def bev_rays(size: int, step: float = 1.0):
    """Fixed 2-D rays of a `size x size` BEV map, one per cell, origin at the map centre.

    Waypoint index first (so sums along a ray run over contiguous rows of cells). Returns:
    - `waypoints [K, H*W, 2]` `grid_sample` coords (gx, gy), `align_corners=False`, of
      `w_k = o + k * step * d_q`, k = 0..K-1 (distances in cells). Waypoints inside the map
      are clamped to the outermost cell centres (a read there takes the border value rather
      than blending with zero padding); waypoints beyond the border are moved far outside,
      so the zero padding of `grid_sample` makes them free space (p = 0) and ignored.
    - `inside [K, H*W]` bool: waypoint within the map
    - `num_nearer [H*W]` long: number of waypoints with `k * step < |q - o|` (strictly nearer
      than the cell centre; they are the first ones). In an odd-sized map the centre cell
      contains the origin: its direction is 0, all its waypoints sit at the origin and none is
      nearer, so P = p there.
    K covers the longest ray (to a corner).
    """
    c = torch.arange(size, dtype=torch.float64) + 0.5 - size / 2.0  # cell centre rel. to origin, in cells
    ci, cj = torch.meshgrid(c, c, indexing="ij")
    rel = torch.stack([ci.reshape(-1), cj.reshape(-1)], -1)  # [HW, 2] (row, col) offsets
    r = rel.norm(dim=-1)  # [HW], > 0 (the origin is a cell corner for even sizes)
    d = rel / r.clamp_min(1e-9)[:, None]
    K = int(math.floor(size / 2.0 * math.sqrt(2.0) / step)) + 1
    k = torch.arange(K, dtype=torch.float64) * step
    pos = d[None, :, :] * k[:, None, None]  # [K, HW, 2] rel. to origin, cells
    inside = (pos.abs() <= size / 2.0).all(-1)
    num_nearer = (k[:, None] < r[None, :]).sum(0)
    g = (pos / (size / 2.0)).clamp(-1 + 1.0 / size, 1 - 1.0 / size)  # -> [-1, 1], border cell centres
    g = torch.where(inside[..., None], g, torch.full_like(g, 4.0))
    waypoints = torch.stack([g[..., 1], g[..., 0]], -1).float()  # (row, col) -> (gx, gy)
    return waypoints.contiguous(), inside, num_nearer


def bilinear_taps(waypoints: torch.Tensor, size: int):
    """The fixed bilinear reads at `waypoints [K, Q, 2]` as 4 taps each (`grid_sample` semantics:
    `align_corners=False`, zero padding): `idx [K, Q, 4]` long flat cell index (-1: no tap),
    `weight [K, Q, 4]` float32 (0 where no tap)."""
    ix = ((waypoints[..., 0].double() + 1) * size - 1) / 2  # column
    iy = ((waypoints[..., 1].double() + 1) * size - 1) / 2  # row
    x0, y0 = ix.floor(), iy.floor()
    fx, fy = ix - x0, iy - y0
    idx, wts = [], []
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xx, yy = x0 + dx, y0 + dy
        ok = (xx >= 0) & (xx < size) & (yy >= 0) & (yy < size) & (w > 0)
        idx.append(torch.where(ok, yy * size + xx, -1).long())
        wts.append(torch.where(ok, w, 0.0).float())
    return torch.stack(idx, -1), torch.stack(wts, -1)


def bilinear_matrix(waypoints: torch.Tensor, size: int) -> torch.Tensor:
    """The fixed bilinear reads at `waypoints [K, Q, 2]` as a sparse COO matrix `[K*Q, size*size]`,
    row k*Q + q (`bilinear_taps`). Reading the map through precomputed sparse matrices costs ~3x
    less than `grid_sample` forward + backward on CPU."""
    K, Q = waypoints.shape[:2]
    idx, wts = bilinear_taps(waypoints, size)
    rows = torch.arange(K * Q).view(K, Q, 1).expand(K, Q, 4)
    ok = idx >= 0
    A = torch.sparse_coo_tensor(torch.stack([rows[ok], idx[ok]]), wts[ok], (K * Q, size * size), check_invariants=False)
    return A.coalesce()


def _csr(A: torch.Tensor) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return A.to_sparse_csr()


def block_matrices(A: torch.Tensor, K: int, Q: int, block: int):
    """Split `A [K*Q, S]` (rows k*Q + q) into per-block CSR pairs `(A_b [K*q_b, S], A_b^T)` over cells
    [s, s + q_b), rows re-indexed k*q_b + (q - s): a block reads only its own cells' rays."""
    A = A.coalesce()
    rows, cols = A.indices()
    vals = A.values()
    k, q = rows // Q, rows % Q
    out = []
    for s in range(0, Q, block):
        e = min(s + block, Q)
        m = (q >= s) & (q < e)
        r = k[m] * (e - s) + (q[m] - s)
        Ab = torch.sparse_coo_tensor(torch.stack([r, cols[m]]), vals[m], (K * (e - s), A.shape[1]),
                                     check_invariants=False).coalesce()
        out.append((s, e, _csr(Ab), _csr(Ab.t().coalesce())))
    return out


class _LatentRender(torch.autograd.Function):
    """Fused conditional probability + ray feature with a hand-written backward.

    Input `x [S, 2, N]`: p and f of every cell (S = H*W cells, N = groups x batch innermost).
    Cells are processed in blocks; each block reads its rays' waypoints through its own sparse
    bilinear matrix, so the `[K, Q, N]` ray tensors never exist in full (memory and cache
    friendly) and are recomputed in backward instead of saved. Sums along rays are small
    triangular matmuls (far faster than `cumsum` over a non-innermost axis on CPU). Per block:
      l = log(1 - p_w), c_k = sum_{j<=k} l_j, T_k = exp(c_k - l_k), P_w = p_w T_k,
      R = sum_k P_w f_w / (sum_k P_w + eps),  P = p_q exp(c_{n_q - 1})
    Backward (gR, gP):
      gP_w = (f_w - R) gR / den,  gf_w = P_w gR / den,  gp_q = gP exp(c_{n_q-1}),
      gl_j = sum_{k>j} gP_w,k P_w,k + [j < n_q] gP P,  gp_w = gP_w T - gl / (1 - p_w),
    and the waypoint gradients go back to the cells through the transposed sparse matrices.
    """

    @staticmethod
    def _block(x, Ab, K, s, e, num_nearer, tri):
        S, _, N = x.shape
        y = (Ab @ x.view(S, 2 * N)).view(K, e - s, 2, N)
        raw, fw = y[:, :, 0], y[:, :, 1]  # [K, q, N]; beyond the map 0 (free space)
        free = (1.0 - raw).clamp_min_(1e-6)  # clamp: a certain cell must not give log(0)
        l = free.log()  # (log is vectorised on CPU, log1p is not)
        c = (tri @ l.reshape(K, -1)).view_as(l)  # inclusive cumulative sum over waypoints
        T = torch.exp(c - l)
        nq = num_nearer[s:e].view(1, -1, 1)
        # [q, N] log-transmittance before the cell; 0 for a cell with no nearer waypoint (the
        # centre cell of an odd-sized map, which contains the origin).
        cq = (c.gather(0, (nq - 1).clamp_min(0).expand(1, -1, N)) * (nq > 0))[0]
        return raw, fw, T, raw * T, cq, free

    @staticmethod
    def forward(ctx, x, blocks, num_nearer, K, eps):
        with flush_denormals():
            S, _, N = x.shape
            tri = torch.ones(K, K, dtype=x.dtype, device=x.device).tril()
            P = torch.empty(S, N, dtype=x.dtype, device=x.device)
            R = torch.empty(S, N, dtype=x.dtype, device=x.device)
            for s, e, Ab, _ in blocks:
                raw, fw, T, Pw, cq, _ = _LatentRender._block(x, Ab, K, s, e, num_nearer, tri)
                R[s:e] = (Pw * fw).sum(0) / (Pw.sum(0) + eps)
                P[s:e] = x[s:e, 0] * torch.exp(cq)
            ctx.save_for_backward(x, num_nearer, P, R)
            ctx.blocks, ctx.K, ctx.eps = blocks, K, eps
            return P, R

    @staticmethod
    def backward(ctx, gP, gR):
        with flush_denormals():
            x, num_nearer, P, R = ctx.saved_tensors
            K = ctx.K
            S, _, N = x.shape
            tri = torch.ones(K, K, dtype=x.dtype, device=x.device).tril()
            strict_upper = tri.T - torch.eye(K, dtype=x.dtype, device=x.device)  # sum over k > j
            gP = torch.zeros_like(P) if gP is None else gP.contiguous()
            gR = torch.zeros_like(R) if gR is None else gR.contiguous()
            gx = torch.zeros_like(x)
            k = torch.arange(K, device=x.device).view(K, 1, 1)
            gy = None
            for s, e, Ab, Abt in ctx.blocks:
                raw, fw, T, Pw, cq, free = _LatentRender._block(x, Ab, K, s, e, num_nearer, tri)
                gr = gR[s:e] / (Pw.sum(0) + ctx.eps)  # [q, N]
                gPw = (fw - R[s:e]) * gr
                if gy is None or gy.shape[1] != e - s:
                    gy = torch.empty(K, e - s, 2, N, dtype=x.dtype, device=x.device)
                gy[:, :, 1] = Pw * gr
                gl = (strict_upper @ (gPw * Pw).reshape(K, -1)).view_as(raw)
                nearer = (k < num_nearer[s:e].view(1, -1, 1)).to(x.dtype)  # [K, q, 1]
                gl = gl + nearer * (gP[s:e] * P[s:e])
                direct = gPw * T
                # Where the clamp is active (free == 1e-6) the log term has no gradient.
                gy[:, :, 0] = direct - gl * (free > 1e-6) / free
                gx.view(S, 2 * N).add_(Abt @ gy.view(K * (e - s), 2 * N))
                gx[s:e, 0] += gP[s:e] * torch.exp(cq)
            return gx, None, None, None, None


class _LatentRenderKernel(torch.autograd.Function):
    """`_LatentRender`'s maths in the C++ kernel (`csrc/latent_render.cpp`): one pass per cell's ray."""

    @staticmethod
    def forward(ctx, x, idx, wt, num_nearer, eps):
        with flush_denormals():
            P, R = kernel().latent_render_forward(x, idx, wt, num_nearer, eps)
        ctx.save_for_backward(x, idx, wt, num_nearer, P, R)
        ctx.eps = eps
        return P, R

    @staticmethod
    def backward(ctx, gP, gR):
        x, idx, wt, num_nearer, P, R = ctx.saved_tensors
        gP = torch.zeros_like(P) if gP is None else gP
        gR = torch.zeros_like(R) if gR is None else gR
        with flush_denormals():
            gx = kernel().latent_render_backward(gP, gR, x, idx, wt, num_nearer, P, R, ctx.eps)
        return gx, None, None, None, None


def render_terms(p: torch.Tensor, f: torch.Tensor, blocks, num_nearer: torch.Tensor, K: int, eps: float = EPS,
                 taps=None):
    """Conditional probability and ray feature of every cell.

    `p [B, G, H, W]` independent probabilities in (0, 1), `f [B, G, H, W]` per-group
    features; `blocks = block_matrices(bilinear_matrix(waypoints), K, H*W, block)`,
    `num_nearer [H*W]` from `bev_rays`, K waypoints per ray; `taps = (idx, weight)` `[H*W, K, 4]`
    (`bilinear_taps`, cell first) selects the C++ kernel where it is built (CPU, float32).
    Computed in float32 (or float64) whatever the autocast dtype (products of transmittances and the
    normalised expectation need it). Returns `(P [B, G, H, W], R [B, G, H, W])`.
    """
    B, G, H, W = p.shape
    # Clamp once, before the reads, so that every conditional probability uses the same p:
    # then they telescope and sum to <= 1 along a ray exactly (1 - p >= 1e-6 keeps log finite).
    p = full_precision(p).clamp(max=1.0 - 1e-6)
    x = torch.stack([p, full_precision(f)], 1).permute(3, 4, 1, 2, 0).reshape(H * W, 2, G * B)  # [HW, 2, G x B]
    with torch.autocast(x.device.type, enabled=False):
        if taps is not None and x.device.type == "cpu" and x.dtype == torch.float32 and kernel() is not None:
            P, R = _LatentRenderKernel.apply(x.contiguous(), taps[0], taps[1], num_nearer, eps)
        else:
            P, R = _LatentRender.apply(x, blocks, num_nearer, K, eps)  # [HW, G*B]
    back = lambda t: t.view(H, W, G, B).permute(3, 2, 0, 1)
    return back(P), back(R)


class LatentRendering(nn.Module):
    """`[B, C, H, W]` -> `[B, C, H, W]` geometric features (no residual, as the official code)."""

    BLOCK = 256  # cells per block: a block's [K, 256, 2, G*B] ray tensor stays in cache

    def __init__(self, dim: int, groups: int, size: int, step: float = 1.0, batch_chunk: int = 8):
        super().__init__()
        self.density = nn.Conv2d(dim, groups, 1)
        self.feature = nn.Conv2d(dim, groups, 1)
        self.back = nn.Conv2d(groups, dim, 1)
        wp, _, num_nearer = bev_rays(size, step)
        self.K = wp.shape[0]
        self.register_buffer("waypoints", wp, persistent=False)
        self.register_buffer("num_nearer", num_nearer, persistent=False)
        # Sparse matrices (float32) are plain attributes, not buffers (state_dict would choke on
        # them); moved to the input's device on first use.
        self._blocks = block_matrices(bilinear_matrix(wp, size), self.K, size * size, self.BLOCK)
        idx, wts = bilinear_taps(wp, size)  # [K, HW, 4] -> cell first for the kernel
        self.register_buffer("tap_index", idx.transpose(0, 1).contiguous(), persistent=False)
        self.register_buffer("tap_weight", wts.transpose(0, 1).contiguous(), persistent=False)
        self.batch_chunk = batch_chunk  # bounds the per-call working set at large batch (env at 64)

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        # p in float32 also under bf16 autocast: transmittances are products of (1 - p), and bf16
        # cannot tell p = 0.997 from 1 (its spacing there is 2^-8). The two C -> G maps are cheap.
        with torch.autocast(bev.device.type, enabled=False):
            b32 = full_precision(bev)
            p = torch.sigmoid(self.density(b32))
            f = self.feature(b32)
        if self._blocks[0][2].device != bev.device:
            self._blocks = [(s, e, A.to(bev.device), At.to(bev.device)) for s, e, A, At in self._blocks]
        # The kernel stores nothing ray-sized: the whole batch in one call fills its SIMD lanes.
        chunk = bev.shape[0] if bev.device.type == "cpu" and kernel() is not None else self.batch_chunk
        outs = []
        for s in range(0, bev.shape[0], chunk):
            P, R = render_terms(p[s:s + chunk], f[s:s + chunk], self._blocks, self.num_nearer, self.K,
                                taps=(self.tap_index, self.tap_weight))
            outs.append(P * R)
        return self.back(torch.cat(outs, 0))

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
import torch.nn.functional as F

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
      than the cell centre; they are the first ones, k = 0 always is)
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


def bilinear_matrix(waypoints: torch.Tensor, size: int) -> torch.Tensor:
    """The fixed bilinear reads at `waypoints [K, Q, 2]` as a sparse CSR matrix `[K*Q, size*size]`
    (`grid_sample` semantics: `align_corners=False`, zero padding). Reading the map through
    a precomputed sparse matrix costs ~3x less than `grid_sample` forward + backward on CPU."""
    K, Q = waypoints.shape[:2]
    ix = ((waypoints[..., 0].double() + 1) * size - 1) / 2  # column
    iy = ((waypoints[..., 1].double() + 1) * size - 1) / 2  # row
    x0, y0 = ix.floor(), iy.floor()
    fx, fy = ix - x0, iy - y0
    r = torch.arange(K * Q).view(K, Q)
    rows, cols, vals = [], [], []
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xx, yy = x0 + dx, y0 + dy
        ok = (xx >= 0) & (xx < size) & (yy >= 0) & (yy < size) & (w > 0)
        rows.append(r[ok])
        cols.append((yy * size + xx)[ok].long())
        vals.append(w[ok].float())
    A = torch.sparse_coo_tensor(torch.stack([torch.cat(rows), torch.cat(cols)]), torch.cat(vals), (K * Q, size * size),
                                check_invariants=False)
    return A.coalesce()


def _csr(A: torch.Tensor) -> torch.Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta"
        return A.to_sparse_csr()


class _SparseRead(torch.autograd.Function):
    """`A [R, S] (sparse) @ x [S, N]` with the transposed product as backward."""

    @staticmethod
    def forward(ctx, x, A, At):
        ctx.At = At
        return A @ x

    @staticmethod
    def backward(ctx, g):
        return ctx.At @ g.contiguous(), None, None


class _RenderTerms(torch.autograd.Function):
    """Fused conditional probability + ray feature with a hand-written backward.

    Input `both [K, Q, 2, N]`: p and f read at the waypoints (K waypoints, Q cells, N = groups
    x batch innermost), processed in blocks of cells so that each block's temporaries stay in
    cache; sums along rays are small triangular matmuls (far faster than `cumsum` over a
    non-innermost axis on CPU). Forward, per block:
      l = log(1 - p_w), c_k = sum_{j<=k} l_j, T_k = exp(c_k - l_k), P_w = p_w T_k,
      R = sum_k P_w f_w / (sum_k P_w + eps),  P = p_q exp(c_{n_q - 1})
    Backward (gR, gP):
      gP_w = (f_w - R) gR / den,  gf_w = P_w gR / den,  gp_q = gP exp(c_{n_q-1}),
      gl_j = sum_{k>j} gP_w,k P_w,k + [j < n_q] gP P,  gp_w = gP_w T - gl / (1 - p_w).
    """

    BLOCK = 256

    @staticmethod
    def _prefix(both, tri, s, e):
        raw, fw = both[:, s:e, 0], both[:, s:e, 1]  # [K, q, N] each
        K = raw.shape[0]
        l = torch.log1p(-raw.clamp(max=1.0 - 1e-6))  # clamp: a certain cell must not give log(0)
        c = (tri @ l.reshape(K, -1)).view_as(l)  # inclusive cumulative sum over waypoints
        T = torch.exp(c - l)
        return raw, fw, c, T, raw * T

    @staticmethod
    def forward(ctx, both, pq, num_nearer, eps):
        K, Q, _, N = both.shape
        tri = torch.ones(K, K, dtype=both.dtype, device=both.device).tril()
        P = torch.empty(Q, N, dtype=both.dtype, device=both.device)
        R = torch.empty(Q, N, dtype=both.dtype, device=both.device)
        for s in range(0, Q, _RenderTerms.BLOCK):
            e = min(s + _RenderTerms.BLOCK, Q)
            raw, fw, c, T, Pw = _RenderTerms._prefix(both, tri, s, e)
            R[s:e] = (Pw * fw).sum(0) / (Pw.sum(0) + eps)
            cq = c.gather(0, (num_nearer[s:e] - 1).view(1, -1, 1).expand(1, -1, N))[0]
            P[s:e] = pq[s:e] * torch.exp(cq)
        ctx.save_for_backward(both, pq, num_nearer, P, R)
        ctx.eps = eps
        return P, R

    @staticmethod
    def backward(ctx, gP, gR):
        both, pq, num_nearer, P, R = ctx.saved_tensors
        K, Q, _, N = both.shape
        tri = torch.ones(K, K, dtype=both.dtype, device=both.device).tril()
        strict_upper = tri.T - torch.eye(K, dtype=both.dtype, device=both.device)  # sum over k > j
        gP = torch.zeros_like(P) if gP is None else gP.contiguous()
        gR = torch.zeros_like(R) if gR is None else gR.contiguous()
        gboth, gpq = torch.empty_like(both), torch.empty_like(pq)
        k = torch.arange(K, device=both.device).view(K, 1, 1)
        for s in range(0, Q, _RenderTerms.BLOCK):
            e = min(s + _RenderTerms.BLOCK, Q)
            raw, fw, c, T, Pw = _RenderTerms._prefix(both, tri, s, e)
            gr = gR[s:e] / (Pw.sum(0) + ctx.eps)  # [q, N]
            gPw = (fw - R[s:e]) * gr
            gboth[:, s:e, 1] = Pw * gr
            nq = num_nearer[s:e].view(1, -1, 1)
            cq = c.gather(0, (nq - 1).expand(1, -1, N))[0]
            gpq[s:e] = gP[s:e] * torch.exp(cq)
            gl = (strict_upper @ (gPw * Pw).reshape(K, -1)).view_as(raw)
            gl = gl + (k < nq) * (gP[s:e] * P[s:e])
            direct = gPw * T
            # Where the clamp is active the log term has no gradient.
            gboth[:, s:e, 0] = torch.where(raw < 1.0 - 1e-6, direct - gl / (1 - raw), direct)
        return gboth, gpq, None, None


def render_terms(p: torch.Tensor, f: torch.Tensor, A: torch.Tensor, At: torch.Tensor, num_nearer: torch.Tensor,
                 eps: float = EPS):
    """Conditional probability and ray feature of every cell.

    `p [B, G, H, W]` independent probabilities in (0, 1), `f [B, G, H, W]` per-group
    features; `A = bilinear_matrix(waypoints)` `[K*Q, H*W]`, `At` its transpose (CSR),
    `num_nearer [Q]` from `bev_rays`. Returns `(P [B, G, H, W], R [B, G, H, W])`.
    """
    B, G, H, W = p.shape
    Q = H * W
    K = A.shape[0] // Q
    x = torch.stack([p, f], 1).permute(3, 4, 1, 2, 0).reshape(Q, 2 * G * B)  # [HW, 2 x G x B]
    both = _SparseRead.apply(x, A, At).view(K, Q, 2, G * B)  # one read for p and f; beyond the map 0
    pq = p.permute(2, 3, 1, 0).reshape(Q, G * B)
    P, R = _RenderTerms.apply(both, pq, num_nearer, eps)  # [Q, G*B]
    back = lambda t: t.view(H, W, G, B).permute(3, 2, 0, 1)
    return back(P), back(R)


class LatentRendering(nn.Module):
    """`[B, C, H, W]` -> `[B, C, H, W]` geometric features (no residual, as the official code)."""

    def __init__(self, dim: int, groups: int, size: int, step: float = 1.0, batch_chunk: int = 8):
        super().__init__()
        self.density = nn.Conv2d(dim, groups, 1)
        self.feature = nn.Conv2d(dim, groups, 1)
        self.back = nn.Conv2d(groups, dim, 1)
        wp, _, num_nearer = bev_rays(size, step)
        A = bilinear_matrix(wp, size)
        self.register_buffer("waypoints", wp, persistent=False)
        self.register_buffer("num_nearer", num_nearer, persistent=False)
        # Sparse buffers are not module buffers (state_dict / .to would choke on them); CPU only.
        self._A = _csr(A)
        self._At = _csr(A.t().coalesce())
        # The [B, G, H*W, K] ray tensors are large (64 x 16 x 4096 x 46 floats at batch 64), so the
        # batch is processed in chunks; autograd keeps them anyway, so this only helps inference.
        self.batch_chunk = batch_chunk

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        p = torch.sigmoid(self.density(bev))
        f = self.feature(bev)
        if self._A.device != bev.device or self._A.dtype != bev.dtype:
            self._A, self._At = self._A.to(bev.device, bev.dtype), self._At.to(bev.device, bev.dtype)
        outs = []
        for s in range(0, bev.shape[0], self.batch_chunk):
            P, R = render_terms(p[s:s + self.batch_chunk], f[s:s + self.batch_chunk], self._A, self._At,
                                self.num_nearer)
            outs.append(P * R)
        return self.back(torch.cat(outs, 0))

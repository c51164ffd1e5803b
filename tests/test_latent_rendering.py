"""Latent Rendering against a slow loop implementation written from the formulas (DESIGN.md 5)."""
import math

import pytest
import torch

from vidar_world.model.latent_rendering import (EPS, LatentRendering, bev_rays, bilinear_matrix, block_matrices,
                                                render_terms)


def slow_bilinear(m, u, v):
    """Read map `m [S, S]` at continuous cell indices (u row, v col), cell i centred at i;
    clamped to the outermost centres (the border value between the last centre and the edge)."""
    S = m.shape[0]
    u, v = min(max(u, 0.0), S - 1.0), min(max(v, 0.0), S - 1.0)
    i0, j0 = int(math.floor(u)), int(math.floor(v))
    i1, j1 = min(i0 + 1, S - 1), min(j0 + 1, S - 1)
    a, b = u - i0, v - j0
    return ((1 - a) * (1 - b) * m[i0, j0] + (1 - a) * b * m[i0, j1] + a * (1 - b) * m[i1, j0] + a * b * m[i1, j1])


def slow_render(p, f, step=1.0):
    """Loops over batch, group, cell and waypoint; returns P, R like `render_terms`."""
    B, G, S, _ = p.shape
    half = S / 2.0
    K = int(math.floor(half * math.sqrt(2) / step)) + 1
    P = torch.zeros_like(p)
    R = torch.zeros_like(p)
    for b in range(B):
        for g in range(G):
            pm, fm = p[b, g].tolist(), f[b, g].tolist()
            pm, fm = torch.tensor(pm, dtype=torch.float64), torch.tensor(fm, dtype=torch.float64)
            for i in range(S):
                for j in range(S):
                    ci, cj = i + 0.5 - half, j + 0.5 - half  # cell centre relative to the origin, cells
                    r = math.hypot(ci, cj)
                    di, dj = (ci / r, cj / r) if r > 0 else (0.0, 0.0)
                    trans_cell = 1.0  # prod over waypoints strictly nearer than the cell
                    trans = 1.0  # running prod over the previous waypoints of the ray
                    num = den = 0.0
                    for k in range(K):
                        wi, wj = k * step * di, k * step * dj
                        if abs(wi) > half or abs(wj) > half:
                            continue  # beyond the border: not part of the ray
                        pw = float(slow_bilinear(pm, wi + half - 0.5, wj + half - 0.5))
                        fw = float(slow_bilinear(fm, wi + half - 0.5, wj + half - 0.5))
                        cond = pw * trans
                        num += cond * fw
                        den += cond
                        if k * step < r:
                            trans_cell *= 1 - pw
                        trans *= 1 - pw
                    P[b, g, i, j] = pm[i, j] * trans_cell
                    R[b, g, i, j] = num / (den + EPS)
    return P, R


def fast_render(p, f, block=7):
    S = p.shape[-1]
    wp, _, nn_ = bev_rays(S)
    K = wp.shape[0]
    blocks = [(s, e, A.to(p.dtype), At.to(p.dtype)) for s, e, A, At in block_matrices(bilinear_matrix(wp, S), K, S * S, block)]
    return render_terms(p, f, blocks, nn_, K)


@pytest.mark.parametrize("size", [5, 6])
def test_conditional_probability_and_ray_feature_match_slow_loops(size):
    g = torch.Generator().manual_seed(size)
    p = torch.rand(2, 2, size, size, generator=g, dtype=torch.float64) * 0.9 + 0.05
    f = torch.randn(2, 2, size, size, generator=g, dtype=torch.float64)
    P, R = fast_render(p, f)
    P_ref, R_ref = slow_render(p, f)
    assert torch.allclose(P, P_ref, atol=1e-10), (P - P_ref).abs().max()
    assert torch.allclose(R, R_ref, atol=1e-10), (R - R_ref).abs().max()


def test_conditional_probabilities_along_a_ray_sum_to_at_most_one():
    g = torch.Generator().manual_seed(1)
    # Cells on the +y axis ray of a 5x5 map (row 2 = the origin's row) and on the diagonal of a 6x6 map.
    for size, cells in ((5, [(2, 2), (2, 3), (2, 4)]), (6, [(3, 3), (4, 4), (5, 5)])):
        for _ in range(20):
            p = torch.rand(1, 2, size, size, generator=g, dtype=torch.float64)
            p[0, 1] = 1 - 1e-9 * torch.rand(size, size, generator=g)  # near-certain everywhere (clamped to 1 - 1e-6)
            P, R = fast_render(p, torch.randn_like(p))
            s = sum(P[0, :, i, j] for i, j in cells)
            assert (s <= 1 + 1e-9).all(), s
    # The ray feature is a convex combination of f along the ray.
    p = torch.rand(1, 3, 6, 6, generator=g, dtype=torch.float64)
    f = torch.randn(1, 3, 6, 6, generator=g, dtype=torch.float64)
    _, R = fast_render(p, f)
    assert (R >= f.amin() - 1e-9).all() and (R <= f.amax() + 1e-9).all()


def test_cell_behind_a_near_certain_cell_gets_near_zero():
    p = torch.full((1, 1, 5, 5), 0.3, dtype=torch.float64)
    p[0, 0, 2, 3] = 1 - 1e-7  # on the +y ray from the origin (centre of cell (2, 2))
    P, _ = fast_render(p, torch.randn_like(p))
    assert P[0, 0, 2, 4] < 1e-6  # behind it on the same ray
    assert P[0, 0, 2, 3] == pytest.approx((1 - 1e-7) * 0.7)  # itself: only the origin waypoint is nearer
    assert P[0, 0, 2, 1] == pytest.approx(0.3 * 0.7)  # the opposite side is unaffected


def test_fused_backward_matches_autograd_of_the_formulas():
    g = torch.Generator().manual_seed(3)
    for size, groups in ((5, 2), (4, 1)):
        p = (torch.rand(1, groups, size, size, generator=g, dtype=torch.float64) * 0.9 + 0.05).requires_grad_()
        f = torch.randn(1, groups, size, size, generator=g, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda p, f: fast_render(p, f, block=4), (p, f))


def test_module_shapes_batch_chunks_and_no_residual():
    torch.manual_seed(0)
    m = LatentRendering(dim=8, groups=4, size=6, batch_chunk=2)
    x = torch.randn(5, 8, 6, 6, requires_grad=True)
    y = m(x)
    assert y.shape == x.shape
    # Chunking over the batch does not change the result.
    m2 = LatentRendering(dim=8, groups=4, size=6, batch_chunk=8)
    m2.load_state_dict(m.state_dict())
    assert torch.allclose(y, m2(x), atol=1e-6)
    y.sum().backward()
    assert x.grad.abs().sum() > 0 and m.density.weight.grad.abs().sum() > 0
    # Exact output: back( P * R ) with the module's own p and f.
    with torch.no_grad():
        p, f = torch.sigmoid(m.density(x)), m.feature(x)
        P, R = fast_render(p.double(), f.double())
        assert torch.allclose(m.back((P * R).float()), y, atol=1e-5)


def test_bev_rays_geometry():
    wp, inside, nn_ = bev_rays(64)
    assert wp.shape == (46, 4096, 2)  # 32 * sqrt(2) -> 46 waypoints to the farthest corner
    assert inside[0].all()  # the origin is in the map
    assert nn_.min() >= 1 and nn_.max() <= 45

"""The fused CPU kernels (vidar_world/model/csrc) against slow, obviously-correct references.

Each kernel is held to loops written from the formulas (or to the plain-PyTorch path that the
float64 gradchecks of test_latent_rendering validate), in float32 on small inputs.
"""
import math
import os
from pathlib import Path

import pytest
import torch

from vidar_world import raycast
from vidar_world.envs.readout import RigReadout
from vidar_world.geometry import ForecastGrid
from vidar_world.model import fused
from vidar_world.model.latent_rendering import LatentRendering, render_terms
from test_latent_rendering import fast_render, slow_render


@pytest.fixture(scope="module")
def kernel():
    if os.environ.get("VIDAR_FUSED") == "0":
        pytest.skip("VIDAR_FUSED=0: kernels switched off")
    k = fused.kernel()
    assert k is not None, "the C++ kernels did not build (see the RuntimeWarning); CI needs a C++ compiler"
    return k


# ---------------------------------------------------------------- deformable sampling

def slow_deform(value, shapes, ref, off, w, mask):
    """Loops over every (b, n, m, l, p) point and its 4 bilinear corners (zero padding)."""
    B, S, M, D = value.shape
    N, L, R = ref.shape[1:4]
    P = off.shape[4]
    out = torch.zeros(B, N, M, D, dtype=torch.float64)
    starts = [0]
    for h, wd in shapes:
        starts.append(starts[-1] + h * wd)
    for b in range(B):
        for n in range(N):
            for m in range(M):
                for l, (h, wd) in enumerate(shapes):
                    for p in range(P):
                        r = p // (P // R)
                        lo = off[b, n, m, 0 if off.shape[3] == 1 else l, p]
                        gx = float(ref[b, n, l, r, 0] + lo[0] * 2.0 / wd)
                        gy = float(ref[b, n, l, r, 1] + lo[1] * 2.0 / h)
                        a = float(w[b, n, m, 0 if w.shape[3] == 1 else l, p]) * (1.0 if mask is None else float(mask[b, n, l, r]))
                        x, y = (gx + 1) * wd / 2 - 0.5, (gy + 1) * h / 2 - 0.5
                        x0, y0 = math.floor(x), math.floor(y)
                        for xx, yy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                            if 0 <= xx < wd and 0 <= yy < h:
                                bw = (1 - abs(x - xx)) * (1 - abs(y - yy))
                                out[b, n, m] += a * bw * value[b, starts[l] + yy * wd + xx, m].double()
    return out


def _deform_inputs(seed, B=2, N=7, M=2, D=5, shapes=((3, 4), (2, 5)), R=1, P=2, Lo=None, Lw=None, mask=False):
    g = torch.Generator().manual_seed(seed)
    L = len(shapes)
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, M, D, generator=g)
    ref = torch.rand(B, N, L, R, 2, generator=g) * 2.4 - 1.2  # some points fall outside the maps
    off = torch.randn(B, N, M, Lo or L, P, 2, generator=g)
    w = torch.rand(B, N, M, Lw or L, P, generator=g)
    mk = (torch.rand(B, N, L, R, generator=g) > 0.4).float() * 0.5 if mask else None
    return value, list(shapes), ref, off, w, mk


@pytest.mark.parametrize("case", [
    dict(),                                           # two maps, own offsets and weights per map
    dict(D=16, shapes=((4, 4),), P=3),                # one map, a templated head width
    dict(D=8, mask=True, R=2, P=4),                   # the other templated widths, with a mask
    dict(D=32, shapes=((5, 3),), Lo=1, Lw=1),
    dict(shapes=((3, 4),) * 3, R=2, P=4, Lo=1, Lw=1, mask=True),  # spatial cross-attention's layout
])
def test_deform_sample_matches_slow_loops(kernel, case):
    value, shapes, ref, off, w, mask = _deform_inputs(0, **case)
    out = fused.deform_sample(value, shapes, ref, off, w, mask)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), slow_deform(value, shapes, ref, off, w, mask), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("case", [
    dict(),                                           # any head width (the kernel's one-float-at-a-time path)
    dict(D=16, shapes=((4, 4),), P=3),                # the templated widths: 16 is the presets' head
    dict(D=8, mask=True, R=2, P=4),
    dict(D=32, shapes=((5, 3),), Lo=1, Lw=1),
    dict(shapes=((3, 4),) * 3, R=2, P=4, Lo=1, Lw=1, mask=True),  # spatial cross-attention's layout
])
def test_deform_sample_gradients_match_the_pytorch_path(kernel, case):
    value, shapes, ref, off, w, mask = _deform_inputs(1, **case)
    leaves = [t.requires_grad_() for t in (value, ref, off, w)]
    out = fused.deform_sample(value, shapes, ref, off, w, mask)
    go = torch.randn_like(out)
    got = torch.autograd.grad(out, leaves, go)
    ref64 = [t.detach().double().requires_grad_() for t in leaves]
    want = torch.autograd.grad(fused.deform_sample_torch(*ref64[:1], shapes, *ref64[1:],
                                                         None if mask is None else mask.double()), ref64, go.double())
    for name, a, b in zip(("value", "ref", "off", "w"), got, want):
        if name == "w" and mask is not None:
            # a weight whose mask is 0 is skipped: its gradient is 0 by contract (the factor is 0 anyway)
            b = b * (mask.repeat_interleave(off.shape[4] // ref.shape[3], -1)[:, :, None] != 0).any(3, keepdim=True)
        torch.testing.assert_close(a.double(), b, atol=1e-4, rtol=1e-4, msg=name)


def test_torch_path_gradcheck():
    value, shapes, ref, off, w, _ = _deform_inputs(2, N=3, D=2, shapes=((2, 3),), P=2)
    args = [t.double().requires_grad_() for t in (value, ref, off, w)]
    assert torch.autograd.gradcheck(lambda v, r, o, ww: fused.deform_sample_torch(v, shapes, r, o, ww), args)


def test_zero_weight_masks_a_point(kernel):
    value, shapes, ref, off, w, _ = _deform_inputs(3)
    w2 = w.clone()
    w2[:, :, :, 1] = 0.0  # the second map's points off
    out = fused.deform_sample(value, shapes, ref, off, w2)
    only_first = fused.deform_sample(value[:, :12], shapes[:1], ref[:, :, :1], off[:, :, :, :1], w[:, :, :, :1])
    torch.testing.assert_close(out, only_first, atol=1e-6, rtol=1e-6)


def test_deform_sample_names_bad_shapes():
    value, shapes, ref, off, w, _ = _deform_inputs(4)
    with pytest.raises(ValueError, match="off must be"):
        fused.deform_sample(value, shapes, ref, off[:, :, :, :, :, :1], w)
    with pytest.raises(ValueError, match="shapes"):
        fused.deform_sample(value, [(3, 4), (2, 4)], ref, off, w)


# ---------------------------------------------------------------- LayerNorm(x + r)

def slow_add_layer_norm(x, r, gamma, beta, eps):
    """Row by row in float64, from the definition (biased variance, eps inside the root)."""
    s = (x.double() + r.double()).reshape(-1, x.shape[-1])
    out = torch.empty_like(s)
    for i, row in enumerate(s):
        mu = sum(row.tolist()) / len(row)
        var = sum((v - mu) ** 2 for v in row.tolist()) / len(row)
        out[i] = (row - mu) / math.sqrt(var + eps) * gamma.double() + beta.double()
    return out.view(x.shape)


def _norm_inputs(seed, shape=(2, 70, 24)):
    g = torch.Generator().manual_seed(seed)
    x, r = torch.randn(shape, generator=g) * 3 + 1, torch.randn(shape, generator=g)
    norm = torch.nn.LayerNorm(shape[-1])
    with torch.no_grad():
        norm.weight.copy_(torch.rand(shape[-1], generator=g) + 0.5)
        norm.bias.copy_(torch.randn(shape[-1], generator=g))
    return x, r, norm


# 64 and 128: the model's widths, held in vector registers by the kernel; 24: its any-width loop
@pytest.mark.parametrize("width", [24, 64, 128])
def test_add_layer_norm_matches_slow_loops(kernel, width):
    x, r, norm = _norm_inputs(0, (2, 70, width))
    with torch.no_grad():
        out = fused.add_layer_norm(x, r, norm)
    torch.testing.assert_close(out.double(), slow_add_layer_norm(x, r, norm.weight, norm.bias, norm.eps),
                               atol=2e-5, rtol=2e-5)


@pytest.mark.parametrize("width", [16, 64, 128])
def test_add_layer_norm_gradients_match_pytorch(kernel, width):
    x, r, norm = _norm_inputs(1, (3, 130, width))  # more rows than one block of the kernel's partial sums
    leaves = [x.requires_grad_(), r.requires_grad_(), norm.weight, norm.bias]
    out = fused.add_layer_norm(x, r, norm)
    go = torch.randn_like(out)
    got = torch.autograd.grad(out, leaves, go)
    ref = [t.detach().double().requires_grad_() for t in leaves]
    want = torch.autograd.grad(torch.nn.functional.layer_norm(ref[0] + ref[1], (width,), ref[2], ref[3], norm.eps),
                               ref, go.double())
    for name, a, b in zip(("x", "r", "weight", "bias"), got, want):
        torch.testing.assert_close(a.double(), b, atol=1e-4, rtol=1e-4, msg=name)


@pytest.mark.parametrize("width", [32, 64])
def test_add_layer_norm_gradients_do_not_depend_on_threads(kernel, width):
    x, r, norm = _norm_inputs(2, (4, 300, width))
    x.requires_grad_()
    go = torch.randn(4, 300, width, generator=torch.Generator().manual_seed(3))
    before = torch.get_num_threads()
    grads = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            grads.append(torch.autograd.grad(fused.add_layer_norm(x, r, norm), (x, norm.weight), go))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*grads):
        assert torch.equal(a, b)


# ---------------------------------------------------------------- latent rendering

def _kernel_render(p, f):
    m = LatentRendering(4, p.shape[1], p.shape[-1])
    return render_terms(p, f, m._blocks, m.num_nearer, m.K, taps=(m.tap_index, m.tap_weight))


@pytest.mark.parametrize("size", [5, 6])
def test_latent_render_kernel_matches_slow_loops(kernel, size):
    g = torch.Generator().manual_seed(size)
    p = torch.rand(2, 3, size, size, generator=g) * 0.9 + 0.05
    f = torch.randn(2, 3, size, size, generator=g)
    P, R = _kernel_render(p, f)
    P_ref, R_ref = slow_render(p.double(), f.double())
    torch.testing.assert_close(P.double(), P_ref, atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(R.double(), R_ref, atol=2e-6, rtol=1e-5)


def test_latent_render_kernel_backward_matches_the_sparse_path(kernel):
    g = torch.Generator().manual_seed(7)
    p = (torch.rand(2, 3, 8, 8, generator=g) * 0.98 + 0.01).requires_grad_()
    f = torch.randn(2, 3, 8, 8, generator=g, requires_grad=True)
    gP, gR = torch.randn(2, 3, 8, 8, generator=g), torch.randn(2, 3, 8, 8, generator=g)
    P, R = _kernel_render(p, f)
    got = torch.autograd.grad([P, R], [p, f], [gP, gR])
    p64, f64 = p.detach().double().requires_grad_(), f.detach().double().requires_grad_()
    P2, R2 = fast_render(p64, f64)  # the sparse path, gradchecked in float64 in test_latent_rendering
    want = torch.autograd.grad([P2, R2], [p64, f64], [gP.double(), gR.double()])
    for a, b in zip(got, want):
        torch.testing.assert_close(a.double(), b, atol=1e-4, rtol=1e-4)


def test_latent_render_kernel_near_certain_cells(kernel):
    """Transmittance as a running product: a near-certain cell blocks what lies behind it."""
    p = torch.full((1, 1, 5, 5), 0.3)
    p[0, 0, 2, 3] = 1 - 1e-7
    P, _ = _kernel_render(p, torch.randn_like(p))
    assert P[0, 0, 2, 4] < 1e-5
    assert P[0, 0, 2, 1] == pytest.approx(0.3 * 0.7, rel=1e-5)


# ---------------------------------------------------------------- rig read-out

def test_ray_argmax_kernel_equals_the_sparse_read_out(kernel):
    grid = ForecastGrid(bev_size=16, z_bins=4)
    g = torch.Generator().manual_seed(0)
    d = torch.randn(300, 3, generator=g, dtype=torch.float64)
    d[:, 2] = d[:, 2].abs() * -0.3  # mostly downwards-level rays, as a LiDAR's
    ro = RigReadout(d.numpy(), grid)
    assert ro.kernel_ok
    logits = torch.randn(3, 4, 16, 16, generator=g) * 3
    a = ro(logits)
    ro.kernel_ok = False  # the sparse-product path
    b = ro(logits)
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    # and both agree with the generic read-out (float64 waypoints there: compare indices through depth)
    _, depth, valid = raycast.read_out(logits.double(), d, grid)
    assert (valid == a[2]).float().mean() > 0.99
    assert torch.allclose(depth[valid & a[2]].float(), a[1][valid & a[2]], atol=1e-4)


def test_ray_argmax_kernel_short_rays_and_clipped_windows(kernel):
    """Rays of 0, 1, 2 and 6 waypoints along the x axis of a 1 x 1 x 8 volume, window 2: a ray without
    waypoints reads index 0, -inf and offset 0; the others the argmax of their own prefix and the softmax
    offset over the window clipped to that prefix (a slow loop over the same values)."""
    vals = torch.tensor([0.5, 2.0, 1.0, 3.0, 2.5, -1.0, 0.0, 0.0])
    logits = vals.view(1, 1, 1, 8).contiguous()  # [B, Z, H, W]: the column axis holds the values
    count = torch.tensor([0, 1, 2, 6])
    start = torch.zeros(4, 3)
    delta = torch.tensor([[0.0, 1.0, 0.0]]).repeat(4, 1)  # one column per waypoint
    idx, best, off = kernel.ray_argmax(logits, start, delta, count, 2)
    assert idx[0, 0] == 0 and best[0, 0] == float("-inf") and off[0, 0] == 0
    for n, c in enumerate(count.tolist()[1:], start=1):
        v = vals[:c]
        i = int(v.argmax())
        ks = range(max(0, i - 2), min(c - 1, i + 2) + 1)
        e = [math.exp(float(v[k] - v[i])) for k in ks]
        want = sum(w * (k - i) for w, k in zip(e, ks)) / sum(e)
        assert idx[0, n] == i and best[0, n] == v[i]
        assert off[0, n].item() == pytest.approx(want, abs=1e-6)


def test_soft_argmax_window_kernel_equals_sparse_and_a_hand_computed_offset(kernel):
    grid = ForecastGrid(bev_size=16, z_bins=4)
    g = torch.Generator().manual_seed(1)
    d = torch.randn(200, 3, generator=g, dtype=torch.float64)
    d[:, 2] = d[:, 2].abs() * -0.3
    ro = RigReadout(d.numpy(), grid, window=2)
    assert ro.kernel_ok
    logits = torch.randn(2, 4, 16, 16, generator=g) * 3
    a = ro(logits)
    ro.kernel_ok = False
    b = ro(logits)
    torch.testing.assert_close(a[1], b[1], atol=1e-4, rtol=1e-5)
    assert torch.equal(a[2], b[2])
    # offset = sum_k softmax(v_{i+k}) k over the window
    lw = torch.tensor([[0.0, 1.0, 3.0, 2.0, float("-inf")]])
    e = torch.exp(torch.tensor([0.0, 1.0, 3.0, 2.0]) - 3.0)
    want = (e * torch.tensor([-2.0, -1.0, 0.0, 1.0])).sum() / e.sum()
    assert raycast.soft_offset(lw, torch.tensor([2]), 2).item() == pytest.approx(want.item(), rel=1e-6)
    assert raycast.soft_offset(lw, torch.tensor([2]), 0).item() == 0.0


# ---------------------------------------------------------------- the whole model

def test_model_through_the_kernels_equals_the_plain_pytorch_path(kernel, monkeypatch):
    """Encode + two decoder steps + head, and the training loss's gradients, with every kernel on
    against every kernel off (fused._KERNEL = False routes each op to its PyTorch path)."""
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    cfg = preset("tiny")
    model, batch = ViDAR(cfg), synthetic_batch(cfg, batch_size=2, num_future=3, num_points=500)

    def run():
        with torch.no_grad():
            state = model.encode_batch(batch)
            for t in range(2):
                state = model.step(state, batch.future_actions[:, t])
            logits = model.occupancy(state)
        model.zero_grad()
        loss, _ = model.loss(batch, 3, torch.Generator().manual_seed(0))
        loss.backward()
        return logits, loss.detach(), {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}

    fused_logits, fused_loss, fused_grads = run()
    monkeypatch.setattr(fused, "_KERNEL", False)
    plain_logits, plain_loss, plain_grads = run()
    torch.testing.assert_close(fused_logits, plain_logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(fused_loss, plain_loss, atol=1e-5, rtol=1e-5)
    assert fused_grads.keys() == plain_grads.keys()
    for k in fused_grads:
        torch.testing.assert_close(fused_grads[k], plain_grads[k], atol=1e-4, rtol=1e-3, msg=k)


def test_native_kernel_builds_are_kept_apart_per_cpu(monkeypatch):
    """torch's build cache keys a build by sources and flags, and -march=native reads the same everywhere:
    the extension's name carries the CPU, so an AVX2 host never loads an AVX-512 host's build."""
    from vidar_world import precision
    from vidar_world.model import fused

    monkeypatch.setattr(precision, "cpu_info", lambda: ("AMD EPYC", "fma avx avx2"))
    avx2 = fused._build_name(["-O3", "-march=native"])
    monkeypatch.setattr(precision, "cpu_info", lambda: ("Intel Xeon", "fma avx avx2 avx512f amx_bf16"))
    avx512 = fused._build_name(["-O3", "-march=native"])
    assert avx2 != avx512 and avx2.startswith("vidar_kernels_") and avx2.isidentifier()
    portable = fused._build_name(["-O3"])
    assert portable == fused._build_name(["-O3"]) and portable not in (avx2, avx512)  # no CPU in a portable build's name
    monkeypatch.setattr(fused, "_CSRC", fused._CSRC.parent / "elsewhere")  # another checkout: its own build
    assert fused._build_name(["-O3"]) != portable
    monkeypatch.undo()
    name, flags = precision.cpu_info()
    assert name and (flags or not Path("/proc/cpuinfo").exists())
    assert precision.cpu_has_fast_bf16() == any(f in flags.split() for f in ("amx_bf16", "avx512_bf16")) or not flags


def test_first_kernel_build_is_announced_once_on_stderr(tmp_path, capsys):
    """A build that is not cached yet says so (it takes minutes); a cached one is silent."""
    from types import SimpleNamespace

    from vidar_world.model import fused

    ext = SimpleNamespace(_get_build_directory=lambda name, verbose: str(tmp_path / name))
    (tmp_path / "k").mkdir()
    fused._announce_first_build(ext, "k")
    err = capsys.readouterr().err
    assert "building the fused CPU kernels" in err and str(tmp_path / "k") in err and len(err.splitlines()) == 1
    (tmp_path / "k" / "k.so").write_bytes(b"")
    fused._announce_first_build(ext, "k")
    assert capsys.readouterr().err == ""

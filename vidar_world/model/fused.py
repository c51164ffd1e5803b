"""Fused deformable sampling: one op for the location and weight arithmetic, `grid_sample`,
the weighted sum over points and the layout copies around them (Deformable DETR's core).

    out = deform_sample(value, shapes, ref, off, w, mask)      # [B, N, M, D], see its docstring

On the CPU it runs a small C++ kernel (`csrc/deform_sample.cpp`, built once by
`torch.utils.cpp_extension` on first use, about 1 min here, and cached under
`TORCH_EXTENSIONS_DIR`); `benchmarks/bench_model.py` times it against the `grid_sample`
path. Elsewhere (CUDA), without a C++ compiler, or with `VIDAR_FUSED=0`, the same maths
runs as plain PyTorch (`deform_sample_torch`), which is also the reference the tests hold
the kernel to. It computes in float32 whatever the autocast dtype: the sums over points
are accumulations, kept at full precision as the rest of the model's reductions.

The post-norm residual of every encoder / decoder sub-layer goes through the same extension:

    q = add_layer_norm(q, f(q), norm)                            # norm(q + f(q)) in one pass

(`csrc/add_layer_norm.cpp`, forward and backward; `norm(x + r)` itself where the kernels are off).
"""
from __future__ import annotations

import functools
import os
import sys
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

_KERNEL = None  # the loaded extension, False once it failed to build
_CSRC = Path(__file__).with_name("csrc")
_SOURCES = ["bindings.cpp", "add_layer_norm.cpp", "deform_sample.cpp", "latent_render.cpp", "ray_argmax.cpp"]


def _cflags() -> list[str]:
    # simd pragmas vectorise the per-channel loops; no errno lets exp / log vectorise (glibc's libmvec)
    flags = ["-O3", "-fopenmp-simd", "-fno-math-errno"]
    # Built on the machine that runs it (JIT), so tuning for this CPU is safe; the build
    # cache is keyed by the flags and, for -march=native, by the CPU (`_build_name`).
    if os.environ.get("VIDAR_FUSED_NATIVE", "1") != "0":
        flags.append("-march=native")
    return flags


def _build_name(flags: list[str]) -> str:
    """The extension's name: one per source folder, and per CPU where it is built with -march=native.
    torch's build cache (~/.cache/torch_extensions) is keyed by sources and flags only, and
    "-march=native" reads the same on every machine: a home folder shared by an AVX-512 and an AVX2
    host (seen here: the same checkout ran on both) would load AVX-512 code on the AVX2 one and die
    of SIGILL."""
    import hashlib

    # The source folder too: torch rebuilds whenever the sources' paths change, so two checkouts on one
    # machine sharing a name would rebuild each other's kernels (minutes, silently) at every switch.
    key = [str(_CSRC.resolve())]
    if "-march=native" in flags:
        from vidar_world.precision import cpu_info

        key += list(cpu_info())
    return "vidar_kernels_" + hashlib.sha1("\n".join(key).encode()).hexdigest()[:10]


def _announce_first_build(cpp_extension, name: str) -> None:
    """One line on stderr before a build that is not cached yet: it takes 1-2 min on a 2-core CPU,
    and without it the first `gym.make` or `make demo` would sit silent that long."""
    try:
        built = Path(cpp_extension._get_build_directory(name, verbose=False)) / f"{name}.so"
    except Exception:  # a private helper of torch: if it moves, build without the notice
        return
    if not built.exists():
        print(f"vidar_world: building the fused CPU kernels for this CPU, once (1-2 min on 2 cores; cached in "
              f"{built.parent})", file=sys.stderr, flush=True)


def kernel():
    """The compiled CPU kernels (`csrc/`), or None where they are off or cannot be built (warned once)."""
    global _KERNEL
    if os.environ.get("VIDAR_FUSED", "1") == "0":
        return None
    if _KERNEL is None:
        try:
            from torch.utils import cpp_extension

            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                flags = _cflags()
                name = _build_name(flags)
                _announce_first_build(cpp_extension, name)
                _KERNEL = cpp_extension.load(name=name, sources=[str(_CSRC / f) for f in _SOURCES],
                                             extra_cflags=flags, verbose=False)
        except Exception as e:  # no compiler, no ninja, read-only cache...
            warnings.warn(f"vidar_world: the fused CPU kernels could not be built ({type(e).__name__}: "
                          f"{str(e).splitlines()[0] if str(e) else ''}); using the plain PyTorch path (slower). "
                          "Set VIDAR_FUSED=0 to silence this.", RuntimeWarning, stacklevel=2)
            _KERNEL = False
    return _KERNEL or None


def full_precision(t: torch.Tensor) -> torch.Tensor:
    """bfloat16 / float16 -> float32; float32 and float64 as they are."""
    return t.float() if t.dtype in (torch.bfloat16, torch.float16) else t


class _DeformSample(torch.autograd.Function):
    @staticmethod
    def forward(ctx, value, ref, off, w, mask, shapes, starts, scale):
        ctx.save_for_backward(value, ref, off, w, mask, shapes, starts, scale)
        return kernel().deform_sample_forward(value, shapes, starts, ref, off, scale, w, mask)

    @staticmethod
    def backward(ctx, grad_out):
        value, ref, off, w, mask, shapes, starts, scale = ctx.saved_tensors
        need_ref = ctx.needs_input_grad[1]
        gv, gref, goff, gw = kernel().deform_sample_backward(grad_out, value, shapes, starts, ref, off, scale, w, mask, need_ref)
        return gv, (gref.sum(1) if need_ref else None), goff, gw, None, None, None, None


def point_softmax(logits: torch.Tensor, B: int, N: int, M: int, K: int) -> torch.Tensor:
    """Softmax of `logits [B, N, M*K]` over each head's K points -> `[B, N, M, K]` (at least float32).

    Taken over a non-innermost axis (`[B, M, K, N]`) and permuted back: on the CPU a softmax
    over a tiny last axis is ~20x slower than over a long middle one, and the copy is cheap."""
    w = full_precision(logits).view(B, N, M * K).transpose(1, 2).reshape(B, M, K, N).softmax(2)
    return w.permute(0, 3, 1, 2).contiguous()


def _scale(shapes, device) -> torch.Tensor:
    return torch.tensor([[2.0 / w, 2.0 / h] for h, w in shapes], dtype=torch.float32, device=device)


def deform_sample_torch(value, shapes, ref, off, w, mask=None) -> torch.Tensor:
    """The same op with `grid_sample` (any device, float dtype). Arguments as `deform_sample`."""
    B, S, M, D = value.shape
    N, L, R = ref.shape[1], ref.shape[2], ref.shape[3]
    P = off.shape[4]
    rep = P // R
    loc = ref.repeat_interleave(rep, 3)[:, :, None] + off * _scale(shapes, value.device)[:, None]  # [B, N, M, L, P, 2]
    a = w.expand(B, N, M, L, P)
    if mask is not None:
        a = a * mask.repeat_interleave(rep, 3)[:, :, None]
    out, start = 0, 0
    for l, (h, wd) in enumerate(shapes):
        v = value[:, start:start + h * wd].permute(0, 2, 3, 1).reshape(B * M, D, h, wd)
        start += h * wd
        g = loc[:, :, :, l].permute(0, 2, 3, 1, 4).reshape(B * M, P, N, 2)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # [B*M, D, P, N]
        al = a[:, :, :, l].permute(0, 2, 3, 1).reshape(B * M, 1, P, N)
        out = out + (s * al).sum(2)  # [B*M, D, N]
    return out.view(B, M, D, N).permute(0, 3, 1, 2)


def deform_sample(value: torch.Tensor, shapes, ref: torch.Tensor, off: torch.Tensor, w: torch.Tensor,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Multi-map deformable sampling -> `[B, N, M, D]`, float32 (float64 for float64 values).

    `value [B, S, M, D]` (maps stacked along S, `shapes[l] = (H_l, W_l)`), `ref [B, N, L, R, 2]`
    reference points in `grid_sample` coords, `off [B, N, M, Lo, P, 2]` offsets in cells of
    each map (Lo = L, or 1: shared by all maps), `w [B, N, M, Lw, P]` weights (Lw = L or 1),
    `mask [B, N, L, R]` or None (a factor on the weights; point p uses reference and mask
    entry `p // (P / R)`). Location `ref + off * (2 / W_l, 2 / H_l)`, weight `w * mask`; a
    weight of exactly 0 masks its point. No gradient flows to `mask`.
    """
    B, S, M, D = value.shape
    L = len(shapes)
    if ref.dim() != 5 or ref.shape[0] != B or ref.shape[2] != L or ref.shape[4] != 2:
        raise ValueError(f"deform_sample: ref must be [B={B}, N, L={L}, R, 2], got {tuple(ref.shape)}")
    N, R = ref.shape[1], ref.shape[3]
    if off.dim() != 6 or tuple(off.shape[:3]) != (B, N, M) or off.shape[3] not in (1, L) or off.shape[5] != 2:
        raise ValueError(f"deform_sample: off must be [B={B}, N={N}, M={M}, 1 or L={L}, P, 2], got {tuple(off.shape)}")
    P = off.shape[4]
    if P % R:
        raise ValueError(f"deform_sample: points P={P} must be a multiple of the reference points R={R}")
    if w.dim() != 5 or tuple(w.shape[:3]) != (B, N, M) or w.shape[3] not in (1, L) or w.shape[4] != P:
        raise ValueError(f"deform_sample: w must be [B={B}, N={N}, M={M}, 1 or L={L}, P={P}], got {tuple(w.shape)}")
    if mask is not None and tuple(mask.shape) != (B, N, L, R):
        raise ValueError(f"deform_sample: mask must be [B={B}, N={N}, L={L}, R={R}], got {tuple(mask.shape)}")
    if sum(int(h) * int(wd) for h, wd in shapes) != S:
        raise ValueError(f"deform_sample: shapes {list(shapes)} cover {sum(h * wd for h, wd in shapes)} rows, value has S={S}")
    dtype = torch.promote_types(full_precision(value).dtype, torch.float32)
    value, ref, off, w = (t.to(dtype) for t in (value, ref, off, w))
    mask = None if mask is None else mask.to(dtype).detach()
    if value.device.type != "cpu" or dtype != torch.float32 or kernel() is None:
        return deform_sample_torch(value, shapes, ref, off, w, mask)
    sh, starts, scale = _kernel_shapes(tuple((int(h), int(wd)) for h, wd in shapes))
    m = _EMPTY if mask is None else mask.contiguous()
    args = (value.contiguous(), ref.contiguous(), off.contiguous(), w.contiguous(), m, sh, starts, scale)
    if not (torch.is_grad_enabled() and any(t.requires_grad for t in args[:4])):
        # inference (the env's decoder steps): the kernel itself, without autograd's bookkeeping
        return kernel().deform_sample_forward(args[0], sh, starts, args[1], args[2], scale, args[3], m)
    with torch.autocast("cpu", enabled=False):
        return _DeformSample.apply(*args)


_EMPTY = torch.empty(0)


@functools.lru_cache(maxsize=64)
def _kernel_shapes(shapes: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The kernel's `(shapes [L, 2], starts [L], scale [L, 2])` for CPU maps `shapes`, built once per shapes
    (a handful of small tensors per call was a fifth of a decoder attention's time)."""
    sh = torch.tensor(shapes, dtype=torch.long).view(-1, 2)
    starts = torch.cat([torch.zeros(1, dtype=torch.long), (sh[:, 0] * sh[:, 1]).cumsum(0)[:-1]])
    return sh, starts, _scale(shapes, torch.device("cpu"))


# ---------------------------------------------------------------------------- LayerNorm(x + r)


class _AddLayerNorm(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, r, gamma, beta, eps):
        y, mean, rstd = kernel().add_layer_norm_forward(x, r, gamma, beta, eps)
        ctx.save_for_backward(x, r, gamma, mean, rstd)
        return y

    @staticmethod
    def backward(ctx, dy):
        ds, dgamma, dbeta = kernel().add_layer_norm_backward(dy, *ctx.saved_tensors)
        return ds, ds, dgamma, dbeta, None


def add_layer_norm(x: torch.Tensor, r: torch.Tensor, norm: torch.nn.LayerNorm) -> torch.Tensor:
    """`norm(x + r)` for the post-norm residual of a layer, `x, r [..., C]` -> `[..., C]` float32.

    On the CPU one kernel pass (`csrc/add_layer_norm.cpp`) instead of an add and a layer norm;
    elsewhere, for float64, or without the kernels, exactly `norm(x + r)`. Under bf16 autocast the
    sum is taken in float32, as the unfused add promotes and autocast runs layer norms in float32."""
    x, r = full_precision(x), full_precision(r)
    if (x.device.type != "cpu" or x.dtype != torch.float32 or r.dtype != torch.float32 or x.shape != r.shape
            or norm.weight is None or norm.weight.dtype != torch.float32 or kernel() is None):
        return norm(x + r)
    x, r = x.contiguous(), r.contiguous()
    if not (torch.is_grad_enabled() and (x.requires_grad or r.requires_grad or norm.weight.requires_grad)):
        return kernel().add_layer_norm_forward(x, r, norm.weight, norm.bias, norm.eps)[0]
    with torch.autocast("cpu", enabled=False):
        return _AddLayerNorm.apply(x, r, norm.weight, norm.bias, norm.eps)

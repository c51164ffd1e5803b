"""Mixed precision chosen at run time: bfloat16 autocast where the hardware computes it fast.

    dtype = resolve_precision("auto", device)        # torch.bfloat16 or None (float32)
    with autocast(device, dtype):
        loss, stats = model.loss(batch)

"auto" takes bfloat16 on a CPU with AMX-BF16 or AVX512-BF16 (one thread of this project's
machine: bf16 GEMM 464 GFLOP/s against 68 fp32) and on a CUDA GPU that supports it, and
float32 everywhere else: on a CPU without bf16 units, bf16 is emulated and slower than fp32.
Under autocast only matmuls and convolutions run in bf16; the model keeps its reductions in
float32 by itself (the ray-wise log-sum-exp and the loss, latent rendering's transmittance
products and ray expectations, the deformable attention's softmax and sums over points).
"""
from __future__ import annotations

import contextlib
import functools

import torch

PRECISIONS = ("auto", "fp32", "bf16")


@functools.lru_cache(maxsize=None)
def cpu_info() -> tuple[str, str]:
    """(model name, instruction-set flags) of this CPU from /proc/cpuinfo; elsewhere what `platform` knows."""
    import platform

    name, flags = "", ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not name:
                    name = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = value.strip()
    except OSError:
        pass
    return name or platform.processor() or platform.machine(), flags


def cpu_description() -> str:
    """One line for benchmark tables: the CPU model and whether it computes bf16 fast, e.g. "AMD EPYC (no fast bf16)"."""
    return f"{cpu_info()[0]} ({'AMX / AVX512-BF16' if cpu_has_fast_bf16() else 'no fast bf16'})"


@functools.lru_cache(maxsize=None)
def cpu_has_fast_bf16() -> bool:
    """AMX-BF16 or AVX512-BF16 on this CPU (torch's own probes, else /proc/cpuinfo)."""
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(torch.cpu, probe, None)
        if fn is not None:
            try:
                if fn():
                    return True
            except Exception:
                pass
    flags = cpu_info()[1].split()
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device) -> torch.dtype | None:
    """"auto" | "fp32" | "bf16" on `device` -> the autocast dtype, or None for plain float32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    device = torch.device(device)
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    if device.type == "cpu":
        return torch.bfloat16 if cpu_has_fast_bf16() else None
    return None


def autocast(device, dtype: torch.dtype | None):
    """`torch.autocast` for `dtype` on `device`'s type, or a no-op context for None."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


def precision_name(dtype: torch.dtype | None) -> str:
    return "bf16" if dtype == torch.bfloat16 else "fp32"

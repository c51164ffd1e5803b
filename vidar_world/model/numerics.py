"""Denormal floats: the latent-rendering transmittances exp(sum log(1 - p)) underflow
towards 1e-38 and below, where x86 arithmetic on subnormals is ~100x slower (measured: a
[46, 46] @ [46, 4096] matmul 0.12 ms -> 11 ms). `flush_denormals()` turns on
flush-to-zero for a block and restores the previous mode, so the model does not change
the process-wide setting."""
from __future__ import annotations

from contextlib import contextmanager

import torch

_TINY = torch.tensor(1e-40)  # a float32 subnormal


def denormals_flushed() -> bool:
    """Whether flush-to-zero is active now (a subnormal times 1 reads as 0)."""
    return bool((_TINY * 1.0).item() == 0.0)


@contextmanager
def flush_denormals():
    before = denormals_flushed()
    if not before:
        torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if not before:
            torch.set_flush_denormal(False)

"""Fixtures shared by several test files."""
import pytest
import torch

from vidar_world.model import ViDAR, preset


@pytest.fixture(scope="module")
def model():
    """A tiny, randomly initialised ViDAR (fixed seed): fast, and deterministic across runs."""
    torch.manual_seed(0)
    return ViDAR(preset("tiny")).eval()

import numpy as np
import pytest
import torch

from vidar_world.model import BEVState, ModelConfig, ViDAR, preset
from vidar_world.model.synthetic import synthetic_batch


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = preset("tiny")
    return ViDAR(cfg), synthetic_batch(cfg, batch_size=2, num_future=3, num_points=500)


def test_end_to_end_loss_and_read_out(tiny):
    model, batch = tiny
    model.zero_grad()
    loss, stats = model.loss(batch, num_train_futures=3, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and loss.requires_grad
    loss.backward()
    assert set(stats) >= {"loss", "loss_t1", "loss_t2", "loss_t3", "supervised_future", "rays"}
    assert all(isinstance(v, float) for v in stats.values())
    state = model.encode_batch(batch)
    state = model.step(state, batch.future_actions[:, 0])
    logits = model.occupancy(state)
    cfg = model.config
    assert logits.shape == (2, cfg.grid.z_bins, cfg.grid.bev_size, cfg.grid.bev_size)
    pts, depth, valid = model.read_out(logits, torch.randn(50, 3))
    assert pts.shape == (2, 50, 3) and depth.shape == (2, 50) and valid.dtype == torch.bool

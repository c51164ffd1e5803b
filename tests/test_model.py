"""ViDAR end to end on a synthetic Batch: API, gradients, warping, determinism, bad input."""
import dataclasses

import numpy as np
import pytest
import torch

from vidar_world import geometry
from vidar_world.config_utils import from_dict, to_dict
from vidar_world.geometry import ForecastGrid
from vidar_world.model import BEVState, ModelConfig, ViDAR, preset
from vidar_world.model.attention import bev_cell_centres, metric_to_bev_grid, warp_bev, warp_reference_points
from vidar_world.model.synthetic import synthetic_batch


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = preset("tiny")
    return ViDAR(cfg), synthetic_batch(cfg, batch_size=2, num_future=3, num_points=500)


def seed_for_future(s, T=3):
    """A generator seed whose first draw in `loss` supervises future s (1-based)."""
    for seed in range(100):
        if int(torch.randint(T, (1,), generator=torch.Generator().manual_seed(seed))) + 1 == s:
            return seed
    raise AssertionError


def test_end_to_end_loss_and_read_out(tiny):
    model, batch = tiny
    model.zero_grad()
    loss, stats = model.loss(batch, num_train_futures=3, generator=torch.Generator().manual_seed(0), log_futures=True)
    assert torch.isfinite(loss) and loss.requires_grad
    loss.backward()
    assert set(stats) >= {"loss", "loss_t1", "loss_t2", "loss_t3", "supervised_future", "rays"}
    assert all(isinstance(v, float) for v in stats.values())
    assert stats["loss"] == stats[f"loss_t{int(stats['supervised_future'])}"]
    state = model.encode_batch(batch)
    assert isinstance(state, BEVState) and state.batch_size == 2
    state = model.step(state, batch.future_actions[:, 0])
    logits = model.occupancy(state)
    cfg = model.config
    assert logits.shape == (2, cfg.grid.z_bins, cfg.grid.bev_size, cfg.grid.bev_size)
    pts, depth, valid = model.read_out(logits, torch.randn(50, 3))
    assert pts.shape == (2, 50, 3) and depth.shape == (2, 50) and valid.dtype == torch.bool
    assert torch.allclose(pts.norm(dim=-1), depth, atol=1e-4)


@pytest.mark.parametrize("s", [1, 3])
def test_supervised_future_gradient_reaches_action_embedding_encoder_and_backbone(tiny, s):
    model, batch = tiny
    model.zero_grad()
    loss, stats = model.loss(batch, 3, torch.Generator().manual_seed(seed_for_future(s)))
    assert stats["supervised_future"] == s
    loss.backward()
    for name, p in [("action embedding", model.decoder.action_embed.mlp[0].weight),
                    ("image backbone", model.backbone.stem[0].weight),
                    ("encoder queries", model.encoder.queries),
                    ("latent rendering", model.encoder.render.density.weight),
                    ("decoder", model.decoder.layers[0].cross_attn.value.weight)]:
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_action_changes_the_future(tiny):
    model, batch = tiny
    with torch.no_grad():
        state = model.encode_batch(batch)
        a = model.occupancy(model.step(state, torch.tensor([[2.0, 0, 0], [2.0, 0, 0]])))
        b = model.occupancy(model.step(state, torch.tensor([[6.0, 0.5, 0.3], [6.0, 0.5, 0.3]])))
    assert (a - b).abs().max() > 1e-4


def test_carry_bev_is_the_chained_one_step_warps_in_one_lookup():
    from vidar_world.model.attention import carry_bev

    grid = ForecastGrid(bev_size=64, z_bins=16)
    c = bev_cell_centres(grid).view(64, 64, 2)
    field = torch.stack([torch.sin(c[..., 0] / 4), torch.cos(c[..., 1] / 5), torch.sin((c[..., 0] + c[..., 1]) / 6)])
    bev = field[None].repeat(2, 1, 1, 1)  # smooth over a few cells: bilinear reads of it agree
    L = torch.eye(4)[None].repeat(2, 1, 1)
    L[:, :3, 3] = torch.tensor([1.2, 0.1, 1.8])  # a lever arm, with yaw below
    a = torch.tensor([[[4.0, 0.5, 0.3], [3.0, -0.2, -0.1]], [[2.0, 0.0, 0.0], [5.0, 0.3, 0.2]]])
    assert torch.equal(carry_bev(bev, a[:, :0], L, grid), bev)  # no step: the map itself
    assert torch.allclose(carry_bev(bev, a[:, :1], L, grid), warp_bev(bev, a[:, 0], L, grid), atol=1e-5)
    two = warp_bev(warp_bev(bev, a[:, 0], L, grid), a[:, 1], L, grid)
    one = carry_bev(bev, a, L, grid)
    inner = (slice(None), slice(None), slice(12, 52), slice(12, 52))  # away from the zeros carried in from outside
    # two bilinear reads blur a little more than one (0.04 here); the motions in the wrong order are far off (0.26)
    assert (one - two)[inner].abs().max() < 0.05 and (carry_bev(bev, a.flip(1), L, grid) - two)[inner].abs().max() > 0.2
    # whole cells, nearest: a blob two cells forward then one to the left of the ego's path lands where expected
    blob = torch.zeros(1, 1, 64, 64)
    blob[0, 0, 40, 20] = 1.0
    steps = torch.tensor([[[3.2, 0.0, 0.0], [0.0, 1.6, 0.0]]])
    out = carry_bev(blob, steps, torch.eye(4)[None], grid, mode="nearest")
    assert out[0, 0].nonzero().tolist() == [[38, 19]]


def test_warp_shifts_a_blob_by_the_ego_motion():
    grid = ForecastGrid(bev_size=64, z_bins=16)
    prev = torch.zeros(1, 1, 64, 64)
    prev[0, 0, 40, 20] = 1.0  # x = (40.5 - 32) * 1.6 = 13.6 m, y = -19.2 m in frame t-1
    L = torch.eye(4)[None].clone()
    L[0, :3, 3] = torch.tensor([1.0, 0.0, 1.8])  # lever arm: irrelevant without yaw
    out = warp_bev(prev, torch.tensor([[3.2, -1.6, 0.0]]), L, grid)  # 2 cells forward, 1 right
    i, j = divmod(int(out[0, 0].argmax()), 64)
    assert (i, j) == (38, 21) and out[0, 0, i, j].item() == pytest.approx(1.0)
    # With yaw and a lever arm the reference points equal geometry.lidar_motion (numpy).
    action = np.array([4.0, 0.5, 0.3])
    Ln = np.eye(4)
    Ln[:3, 3] = [1.2, 0.1, 1.8]
    ref = warp_reference_points(bev_cell_centres(grid).double(), torch.tensor(action)[None],
                                torch.tensor(Ln)[None], grid)
    T = geometry.lidar_motion(action, Ln)
    c = bev_cell_centres(grid).double().numpy()
    moved = c @ T[:2, :2].T + T[:2, 3]
    expected = metric_to_bev_grid(torch.tensor(moved), grid)
    assert torch.allclose(ref[0].double(), expected, atol=1e-5)


def test_determinism_under_manual_seed():
    cfg = preset("tiny")
    batch = synthetic_batch(cfg, 1, seed=3)
    out = []
    for _ in range(2):
        torch.manual_seed(123)
        m = ViDAR(cfg)
        loss, stats = m.loss(batch, generator=torch.Generator().manual_seed(7))
        out.append((loss.item(), stats))
    assert out[0] == out[1]


def test_bev_state_batch_ops():
    s = BEVState(torch.arange(3.0).view(3, 1, 1, 1).expand(3, 2, 2, 2).clone(), torch.eye(4).repeat(3, 1, 1))
    r = s.repeat_interleave(2)
    assert r.batch_size == 6 and r.bev[:, 0, 0, 0].tolist() == [0, 0, 1, 1, 2, 2]
    sel = r.index_select([5, 0])
    assert sel.bev[:, 0, 0, 0].tolist() == [2, 0] and sel.lidar_to_ego.shape == (2, 4, 4)
    c = BEVState.cat([s, sel])
    assert c.batch_size == 5 and c.bev[:, 0, 0, 0].tolist() == [0, 1, 2, 2, 0]
    with pytest.raises(ValueError):
        BEVState.cat([])


def test_bad_input_raises_value_error_naming_it(tiny):
    model, batch = tiny
    b = batch
    args = dict(images=b.images, intrinsics=b.intrinsics, cam_to_ego=b.cam_to_ego, lidar_to_ego=b.lidar_to_ego,
                history_actions=b.history_actions)
    with pytest.raises(ValueError, match="cameras"):
        model.encode(**{**args, "images": b.images[:, :, :5]})
    with pytest.raises(ValueError, match="intrinsics"):
        model.encode(**{**args, "intrinsics": b.intrinsics[:, :5]})
    with pytest.raises(ValueError, match="intrinsics"):
        model.encode(**{**args, "intrinsics": b.intrinsics[..., :2, :]})
    with pytest.raises(ValueError, match="image_size"):
        model.encode(**{**args, "images": b.images[..., :-1]})
    bad = b.history_actions.clone()
    bad[0, 0, 1] = float("nan")
    with pytest.raises(ValueError, match="history_actions.*NaN"):
        model.encode(**{**args, "history_actions": bad})
    state = model.encode_batch(b)
    with pytest.raises(ValueError, match="action.*NaN"):
        model.step(state, torch.tensor([[1.0, float("nan"), 0.0], [1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="action.*NaN"):
        model.step(state, torch.tensor([[1.0, float("inf"), 0.0], [1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="action must be"):
        model.step(state, torch.zeros(3))
    fut = dataclasses.replace(b, future_actions=b.future_actions.clone())
    fut.future_actions[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="future_actions"):
        model.loss(fut)


def test_placement_between_and_dvr_loss_run():
    cfg = preset("tiny", render_placement="between", loss="dvr")
    torch.manual_seed(0)
    m = ViDAR(cfg)
    loss, _ = m.loss(synthetic_batch(cfg, 1, num_future=2), num_train_futures=3)
    loss.backward()
    assert torch.isfinite(loss) and m.encoder.render.density.weight.grad.abs().sum() > 0


def test_config_round_trip_and_validation():
    cfg = preset("cpu")
    assert from_dict(ModelConfig, to_dict(cfg)) == cfg
    assert cfg.grid == ForecastGrid(64, 16) and cfg.embed_dim == 64 and cfg.render_groups == 16
    assert ModelConfig() == cfg
    with pytest.raises(ValueError, match="render_placement"):
        ModelConfig(render_placement="after")
    with pytest.raises(ValueError, match="loss"):
        ModelConfig(loss="l2")
    with pytest.raises(ValueError, match="embed_dim"):
        ModelConfig(embed_dim=30, num_heads=4)
    with pytest.raises(ValueError, match="preset"):
        preset("huge")
    with pytest.raises(ValueError, match="bogus"):
        preset("tiny", bogus=1)
    with pytest.raises(ValueError, match="unknown config key"):
        from_dict(ModelConfig, {"embed_dims": 3})


def test_inference_chunking_matches_one_pass(tiny):
    model, _ = tiny
    batch = synthetic_batch(model.config, batch_size=5, seed=9)
    a = torch.tensor([[3.0, 0.2, 0.1]]).repeat(5, 1)
    with torch.no_grad():
        model.config.inference_chunk = 8
        whole = model.encode_batch(batch)
        whole_next = model.step(whole, a)
        model.config.inference_chunk = 2
        parts = model.encode_batch(batch)
        parts_next = model.step(whole, a)
    assert torch.allclose(whole.bev, parts.bev, atol=1e-5)
    assert torch.allclose(whole_next.bev, parts_next.bev, atol=1e-5)


def test_channels_last_images_from_collate_layout(tiny):
    model, batch = tiny
    # collate builds images with a permute: same values, channels-last strides.
    cl = batch.images.permute(0, 1, 2, 4, 5, 3).contiguous().permute(0, 1, 2, 5, 3, 4)
    assert not cl.is_contiguous()
    with torch.no_grad():
        a = model.encode(batch.images, batch.intrinsics, batch.cam_to_ego, batch.lidar_to_ego, batch.history_actions)
        b = model.encode(cl, batch.intrinsics, batch.cam_to_ego, batch.lidar_to_ego, batch.history_actions)
    assert torch.allclose(a.bev, b.bev, atol=1e-5)


def test_overfits_one_batch():
    """The learning signal is right: a few AdamW steps on one clip lower the ray CE clearly."""
    torch.manual_seed(0)
    cfg = preset("tiny")
    model = ViDAR(cfg)
    batch = synthetic_batch(cfg, 1, num_future=2, num_points=400, seed=1)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for i in range(40):
        loss, _ = model.loss(batch, 2, torch.Generator().manual_seed(i % 2))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:4]) / 4, sum(losses[-4:]) / 4
    assert last < 0.8 * first, (first, last)


def test_log_futures_changes_only_the_logged_stats(tiny):
    """Skipping the unsupervised futures gives the same loss and gradients (same random draws)."""
    model, batch = tiny
    out = []
    for log in (False, True):
        model.zero_grad()
        torch.manual_seed(0)
        loss, stats = model.loss(batch, 3, torch.Generator().manual_seed(4), log_futures=log)
        loss.backward()
        out.append((loss.detach(), [p.grad.clone() for p in model.parameters() if p.grad is not None], stats))
    (l0, g0, s0), (l1, g1, s1) = out
    assert torch.equal(l0, l1) and len(g0) == len(g1)
    assert all(torch.allclose(a, b, atol=1e-7) for a, b in zip(g0, g1))
    assert {"loss_t1", "loss_t2", "loss_t3"} <= set(s1)
    assert set(s0) == {"loss", "supervised_future", "rays", f"loss_t{int(s0['supervised_future'])}"}


def test_v2_recipe_options_train_and_read_out():
    """null logit, voxel ray sampling, current-frame loss, decoder residual, soft-argmax read-out:
    the loss has gradients for the new parameters and the read-out uses the learned threshold."""
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    cfg = preset("tiny", null_logit=True, ray_sampling="voxel", current_frame_weight=1.0, decoder_residual=True,
                 readout_window=2)
    model = ViDAR(cfg)
    batch = synthetic_batch(cfg, 2, num_future=2, num_points=300)
    loss, stats = model.loss(batch, 2, torch.Generator().manual_seed(0))
    loss.backward()
    assert "loss_t0" in stats and torch.isfinite(loss)
    assert model.null.grad is not None and model.null.grad.abs() > 0
    assert model.decoder.residual_norm.weight.grad.abs().sum() > 0
    with torch.no_grad():
        model.null.fill_(1e6)  # nothing beats this threshold: no ray returns
        state = model.encode_batch(batch)
        _, _, valid = model.read_out(model.occupancy(state), torch.nn.functional.normalize(torch.randn(50, 3), dim=-1))
    assert model.readout_threshold() == 1e6 and not valid.any()


def test_readout_null_offset_moves_the_return_decision():
    """A ray returns iff its peak beats null + readout_null_offset: a lower offset returns a superset of rays,
    the env's read-out follows the model's threshold, and a non-finite offset is refused."""
    from vidar_world.envs.readout import model_readout
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    model = ViDAR(preset("tiny", null_logit=True)).eval()
    batch = synthetic_batch(model.config, 1, num_future=1, num_points=300)
    dirs = torch.nn.functional.normalize(torch.randn(400, 3), dim=-1)
    with torch.no_grad():
        logits = model.occupancy(model.encode_batch(batch))
        null = float(model.null)
        valid = {}
        for off in (-1.0, 0.0, 1.0):
            model.config.readout_null_offset = off
            assert model.readout_threshold() == pytest.approx(null + off)
            valid[off] = model_readout(model, dirs)(logits)[2]
            assert torch.equal(valid[off], model.read_out(logits, dirs)[2])
    model.config.readout_null_offset = 0.0
    assert (valid[-1.0] >= valid[0.0]).all() and (valid[0.0] >= valid[1.0]).all()
    assert valid[-1.0].sum() > valid[1.0].sum()  # the offsets matter on this volume
    with pytest.raises(ValueError, match="readout_null_offset"):
        preset("tiny", null_logit=True, readout_null_offset=float("nan"))


def test_supervise_all_futures_is_the_mean_of_every_futures_loss():
    from vidar_world.model import ViDAR, preset
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    model = ViDAR(preset("tiny", supervise_all_futures=True))
    batch = synthetic_batch(model.config, 1, num_future=3, num_points=200)
    loss, stats = model.loss(batch, 3, torch.Generator().manual_seed(0))
    per = [stats[f"loss_t{t}"] for t in (1, 2, 3)]
    assert loss.item() == pytest.approx(sum(per) / 3, rel=1e-5)
    loss.backward()
    assert model.decoder.queries.grad.abs().sum() > 0


def test_readout_null_offset_per_future_step():
    """A tuple offset is one per future step (the last holds beyond); read-outs then need the step, and the
    config refuses an empty or non-finite one and reads a list (a JSON config) as a tuple."""
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    model = ViDAR(preset("tiny", null_logit=True, readout_null_offset=[-1.0, -0.5])).eval()
    assert model.config.readout_null_offset == (-1.0, -0.5)
    null = float(model.null.detach())
    assert [model.readout_threshold(t) for t in (1, 2, 6)] == pytest.approx([null - 1.0, null - 0.5, null - 0.5])
    with pytest.raises(ValueError, match="per future step"):
        model.readout_threshold()
    dirs = torch.nn.functional.normalize(torch.randn(200, 3), dim=-1)
    with torch.no_grad():
        logits = model.occupancy(model.encode_batch(synthetic_batch_for(model)))
        for t in (1, 2):
            model.config.readout_null_offset = (-1.0, -0.5)
            per_step = model.read_out(logits, dirs, step=t)[2]
            model.config.readout_null_offset = (-1.0, -0.5)[t - 1]
            assert torch.equal(per_step, model.read_out(logits, dirs)[2])
    for bad in ((), (0.0, float("inf")), "x", None):
        with pytest.raises(ValueError, match="readout_null_offset"):
            preset("tiny", null_logit=True, readout_null_offset=bad)


def synthetic_batch_for(model):
    from vidar_world.model.synthetic import synthetic_batch

    return synthetic_batch(model.config, 1, num_future=1, num_points=64)


def test_motion_features_start_as_the_model_without_them_and_can_learn():
    """`motion_features`: zero-initialised, the state equals the plain model's (same other weights); the gradient
    reaches its last layer; a trained model's weights load into it with `new_modules=("motion.",)` only."""
    from vidar_world.checkpoints import load_state_into
    from vidar_world.model.synthetic import synthetic_batch

    torch.manual_seed(0)
    plain = ViDAR(preset("tiny")).eval()
    moving = ViDAR(preset("tiny", motion_features=True)).eval()
    with pytest.raises(ValueError, match="missing"):
        load_state_into(moving, plain.state_dict())
    load_state_into(moving, plain.state_dict(), new_modules=("motion.",))
    batch = synthetic_batch(plain.config, 2, num_history=3)
    with torch.no_grad():
        assert torch.equal(moving.encode_batch(batch).bev, plain.encode_batch(batch).bev)
        one = batch.last_history(1)  # no previous frame: zeros stand in for it
        assert torch.equal(moving.encode_batch(one).bev, plain.encode_batch(one).bev)
    moving.train()
    moving.encode_batch(batch).bev.square().sum().backward()
    assert moving.motion.out.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="unexpected"):
        load_state_into(plain, moving.state_dict(), new_modules=("motion.",))
    with pytest.raises(ValueError, match="render_placement"):
        preset("tiny", motion_features=True, render_placement="between")


def test_motion_features_read_the_frame_before_the_last_warped_by_the_last_history_action():
    from vidar_world.model.attention import warp_bev

    torch.manual_seed(0)
    model = ViDAR(preset("tiny", motion_features=True)).eval()
    batch = synthetic_batch(model.config, 2, num_history=3)
    batch.history_actions = torch.tensor([[[1.0, 0.0, 0.0], [4.0, 0.5, 0.2]], [[2.0, -0.3, -0.1], [3.0, 0.2, 0.1]]])
    frames, seen = [], []
    h1 = model.encoder.register_forward_hook(lambda m, a, out: frames.append(out.detach()))
    h2 = model.motion.register_forward_hook(lambda m, a, out: seen.append([x.detach() for x in a]))
    with torch.no_grad():
        model.encode_batch(batch)
    h1.remove(), h2.remove()
    assert len(frames) == 3 and len(seen) == 1
    bev, prev = seen[0]
    assert torch.equal(bev, frames[2])
    assert torch.allclose(prev, warp_bev(frames[1], batch.history_actions[:, -1], batch.lidar_to_ego, model.config.grid))
    assert not torch.allclose(prev, warp_bev(frames[1], batch.history_actions[:, 0], batch.lidar_to_ego, model.config.grid))

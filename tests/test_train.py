import dataclasses
import json

import numpy as np
import pytest
import torch

from vidar_world import train as T


def tiny(**kw):
    return dataclasses.replace(T.get_preset("tiny"), **kw)


def test_loss_decreases_on_a_fixed_batch(tmp_path):
    # One supervised future (no random choice between futures), so the losses are comparable step to step.
    cfg = tiny(steps=20, num_train_futures=1, lr=5e-3, warmup_steps=0, min_lr_ratio=1.0, ckpt_every=100)
    res = T.train(cfg, tmp_path, fixed_batch=True, progress=False)
    losses = [l for _, l in res.losses]
    assert len(losses) == 20 and all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3]), losses


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    cfg = tiny(steps=6, ckpt_every=100)
    full = T.train(cfg, tmp_path / "full", progress=False)
    part = T.train(cfg, tmp_path / "part", max_steps=3, progress=False)
    assert part.step == 3 and not part.finished
    rest = T.train(cfg, tmp_path / "part", resume=True, progress=False)
    assert rest.finished and [s for s, _ in rest.losses] == [4, 5, 6]
    assert [l for _, l in rest.losses] == pytest.approx([l for _, l in full.losses[3:]], rel=1e-6, abs=1e-7)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "part" / "last.pt", weights_only=True)["model"]
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    # the log has each step once, no duplicates from the killed part
    steps = [json.loads(l)["step"] for l in (tmp_path / "part" / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 6


def test_time_budget_checkpoints_and_stops(tmp_path):
    res = T.train(tiny(steps=50, ckpt_every=100), tmp_path, max_minutes=1e-6, progress=False)
    assert res.step == 1 and not res.finished
    ck = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ck["step"] == 1 and ck["optimizer"] is not None and ck["scheduler"]["last_epoch"] == 1


def test_resume_with_a_different_config_is_refused(tmp_path):
    T.train(tiny(steps=2), tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"different config in \['lr'\]"):
        T.train(tiny(steps=2, lr=1e-3), tmp_path, resume=True, progress=False)
    # where the initial weights lay is read at step 0 only: a resume that names another file (v4's was renamed)
    # goes on, and its weights are the run's own, not that file's
    other = tmp_path / "elsewhere.pt"
    torch.save({"not": "read"}, other)
    res = T.train(tiny(steps=3, init_from=str(other)), tmp_path, resume=True, extend_schedule=True, progress=False)
    assert res.step == 3 and res.finished


def test_configs_and_overrides():
    for name in T.PRESETS:
        T.get_preset(name)
    with pytest.raises(ValueError, match="unknown train config"):
        T.get_preset("huge")
    cfg = T.apply_overrides(T.get_preset("cpu"), ["steps=1234", 'model_overrides={"loss": "dvr"}'])
    assert cfg.steps == 1234 and T.model_config(cfg).loss == "dvr"
    with pytest.raises(ValueError, match="stepz"):
        T.apply_overrides(T.get_preset("cpu"), ["stepz=3"])
    with pytest.raises(ValueError, match="batch_size"):
        tiny(batch_size=0)
    # the world renders cameras at the model's input size
    w = T.world_config(T.get_preset("tiny"))
    assert (w.camera.height, w.camera.width) == T.model_config(T.get_preset("tiny")).image_size


def test_lr_schedule_warmup_then_cosine():
    cfg = tiny(steps=100, warmup_steps=10, warmup_ratio=0.25, min_lr_ratio=0.01)
    f = [T.lr_factor(s, cfg) for s in range(101)]
    assert f[0] == pytest.approx(0.25) and f[10] == pytest.approx(1.0) and f[100] == pytest.approx(0.01)
    assert all(a <= b for a, b in zip(f[:10], f[1:11])) and all(a >= b for a, b in zip(f[10:], f[11:]))


def test_batch_sampler_shards_are_disjoint_and_deterministic():
    ranks = [T.StepBatchSampler(20, 2, 30, seed=3, rank=r, world=2) for r in range(2)]
    for step in (0, 4, 5, 17):  # within an epoch (5 steps of 2 per rank) ranks never share a clip
        a, b = ranks[0].batch(step), ranks[1].batch(step)
        assert len(a) == len(b) == 2 and not set(a) & set(b)
    epoch0 = sum((ranks[r].batch(s) for r in range(2) for s in range(5)), [])
    assert sorted(epoch0) == list(range(20))
    resumed = T.StepBatchSampler(20, 2, 30, start=7, seed=3, rank=1, world=2)
    assert list(resumed)[0] == ranks[1].batch(7)
    with pytest.raises(ValueError, match="fewer than one batch"):
        T.StepBatchSampler(3, 2, 10, world=2)


def test_validation_cd_is_logged(tmp_path):
    T.train(tiny(steps=2, val_every=2, val_clips=3), tmp_path, progress=False)
    recs = [json.loads(l) for l in (tmp_path / "log.jsonl").read_text().splitlines()]
    val = [r["val"] for r in recs if "val" in r]
    assert len(val) == 1 and len(val[0]["cd"]) == T.world_config(tiny()).num_future
    assert np.isfinite(val[0]["cd_mean"]) and val[0]["cd_mean"] > 0


def test_extend_schedule_on_resume(tmp_path):
    T.train(tiny(steps=4), tmp_path, max_steps=2, progress=False)
    with pytest.raises(ValueError, match="steps"):
        T.train(tiny(steps=6), tmp_path, resume=True, progress=False)
    res = T.train(tiny(steps=6), tmp_path, resume=True, extend_schedule=True, progress=False)
    assert res.finished and res.step == 6
    ck = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ck["extra"]["schedule_changes"] == [[2, 4, 6]]
    with pytest.raises(ValueError, match="steps"):  # never shorter than the step already reached
        T.train(tiny(steps=5), tmp_path, resume=True, extend_schedule=True, progress=False)


def test_continue_from_goes_on_in_a_new_folder_as_an_extended_resume_would(tmp_path):
    T.train(tiny(steps=4), tmp_path / "short", progress=False)
    before = (tmp_path / "short" / "last.pt").read_bytes()
    # the same as copying the run by hand and resuming it with a longer schedule
    (tmp_path / "by_hand").mkdir()
    for name in ("last.pt", "log.jsonl"):
        (tmp_path / "by_hand" / name).write_bytes((tmp_path / "short" / name).read_bytes())
    want = T.train(tiny(steps=6), tmp_path / "by_hand", resume=True, extend_schedule=True, progress=False)
    got = T.train(tiny(steps=6), tmp_path / "long", continue_from=tmp_path / "short", progress=False)
    assert got.finished and got.step == 6 and got.losses == want.losses and [s for s, _ in got.losses] == [5, 6]
    assert (tmp_path / "short" / "last.pt").read_bytes() == before  # the source stays the shorter run's record
    ck = torch.load(tmp_path / "long" / "last.pt", weights_only=True)
    assert ck["step"] == 6 and ck["extra"]["schedule_changes"] == [[4, 4, 6]]
    steps = [json.loads(l)["step"] for l in (tmp_path / "long" / "log.jsonl").read_text().splitlines() if '"loss"' in l]
    assert steps[0] == 1 and steps[-1] == 6  # the log goes on from the source's
    # called again (after a kill, say), it resumes its own run and does not copy the source over it
    again = T.train(tiny(steps=8), tmp_path / "long", continue_from=tmp_path / "short", progress=False)
    assert [s for s, _ in again.losses] == [7, 8]
    with pytest.raises(FileNotFoundError, match="no last.pt"):
        T.train(tiny(steps=6), tmp_path / "other", continue_from=tmp_path / "nowhere", progress=False)


def test_resume_accepts_a_renamed_preset(tmp_path):
    T.train(tiny(steps=2), tmp_path, max_steps=1, progress=False)
    res = T.train(tiny(steps=2, name="renamed"), tmp_path, resume=True, progress=False)  # a label only
    assert res.finished and [s for s, _ in res.losses] == [2]


def test_training_into_an_existing_run_without_resume_is_refused(tmp_path):
    cfg = tiny(steps=2, ckpt_every=1)
    T.train(cfg, tmp_path, progress=False)
    before = (tmp_path / "log.jsonl").read_text(), (tmp_path / "last.pt").read_bytes()
    with pytest.raises(FileExistsError, match="--resume"):
        T.train(cfg, tmp_path, progress=False)
    assert ((tmp_path / "log.jsonl").read_text(), (tmp_path / "last.pt").read_bytes()) == before  # nothing lost


def test_divergence_stops_before_stepping_or_saving(tmp_path, monkeypatch):
    cfg = tiny(steps=4, ckpt_every=1)
    T.train(cfg, tmp_path, max_steps=2, progress=False)
    good = torch.load(tmp_path / "last.pt", weights_only=True)
    forward = T._LossModule.forward

    def blow_up(self, *a, **k):  # a blow-up: the loss of step 3 is NaN
        loss, stats = forward(self, *a, **k)
        return loss * float("nan"), stats

    monkeypatch.setattr(T._LossModule, "forward", blow_up)
    with pytest.raises(T.TrainingDiverged, match="diverged at step 3"):
        T.train(cfg, tmp_path, resume=True, progress=False)
    after = torch.load(tmp_path / "last.pt", weights_only=True)
    assert after["step"] == good["step"] == 2
    assert all(torch.equal(after["model"][k], good["model"][k]) for k in good["model"])


def test_resume_drops_a_torn_last_log_line_and_names_a_bad_one(tmp_path):
    cfg = tiny(steps=3, ckpt_every=1)
    T.train(cfg, tmp_path, max_steps=2, progress=False)
    log = tmp_path / "log.jsonl"
    log.write_text(log.read_text() + '{"step": 3, "lo')  # killed mid-write
    res = T.train(cfg, tmp_path, resume=True, progress=False)
    assert res.finished
    assert [json.loads(l)["step"] for l in log.read_text().splitlines()][-1] == 3
    log.write_text('{"step": 1}\nnot json\n{"step": 2}\n')
    with pytest.raises(ValueError, match=r"log.jsonl: line 2"):
        T._truncate_log(log, 2)


@pytest.mark.parametrize("pair, match", [("steps=abc", "steps must be an integer"),
                                         ("batch_size=1.5", "batch_size must be an integer"),
                                         ("lr=Infinity", "lr must be a positive finite"),
                                         ("stepz=3", "not a TrainConfig field")])
def test_bad_overrides_name_the_field(pair, match):
    with pytest.raises(ValueError, match=match):
        T.apply_overrides(T.get_preset("tiny"), [pair])


def test_init_from_starts_a_fine_tune_from_a_checkpoints_weights(tmp_path):
    """`init_from`: a run starts from another run's weights (a fresh optimizer and schedule), and a
    checkpoint of another architecture is refused with a message that names it."""
    T.train(tiny(steps=3, seed=1), tmp_path / "base", progress=False)
    base = torch.load(tmp_path / "base" / "last.pt", weights_only=True)["model"]
    T.train(tiny(steps=1, lr=1e-12, init_from=str(tmp_path / "base" / "last.pt")), tmp_path / "ft", progress=False)
    ft = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)
    assert ft["step"] == 1 and ft["train_config"]["init_from"].endswith("last.pt")
    assert all(torch.allclose(ft["model"][k], base[k], atol=1e-6) for k in base)  # lr 1e-12: still the base weights
    T.train(tiny(steps=1, lr=1e-12), tmp_path / "scratch", progress=False)
    scratch = torch.load(tmp_path / "scratch" / "last.pt", weights_only=True)["model"]
    assert not all(torch.allclose(scratch[k], base[k], atol=1e-6) for k in base)  # the seed's init differs
    with pytest.raises(ValueError, match="init_from.*do not match"):
        T.train(tiny(steps=1, model_overrides={"embed_dim": 48}, init_from=str(tmp_path / "base" / "last.pt")),
                tmp_path / "bad", progress=False)
    # A module the fine-tune adds (motion_features): it starts at its zero init, learns at new_module_lr_scale x lr
    # while the loaded weights barely move (lr 1e-12).
    moving = {**tiny().model_overrides, "motion_features": True}
    T.train(tiny(steps=1, lr=1e-12, new_module_lr_scale=1e10, model_overrides=moving,
                 init_from=str(tmp_path / "base" / "last.pt")), tmp_path / "motion", progress=False)
    mo = torch.load(tmp_path / "motion" / "last.pt", weights_only=True)
    assert all(torch.allclose(mo["model"][k], base[k], atol=1e-6) for k in base)
    assert mo["model"]["motion.out.weight"].abs().max() > 1e-4  # off zero in one step (its lr: 1e-2, warm-up scaled)
    lrs = [g["lr"] for g in mo["optimizer"]["param_groups"]]
    assert len(lrs) == 2 and lrs[1] == pytest.approx(1e10 * lrs[0])
    # at the default scale the optimizer keeps one group, so a motion run written before the option resumes
    T.train(tiny(steps=1, model_overrides=moving, init_from=str(tmp_path / "base" / "last.pt")), tmp_path / "one", progress=False)
    assert len(torch.load(tmp_path / "one" / "last.pt", weights_only=True)["optimizer"]["param_groups"]) == 1
    res = T.train(tiny(steps=2, model_overrides=moving, init_from=str(tmp_path / "base" / "last.pt")), tmp_path / "one",
                  resume=True, extend_schedule=True, progress=False)
    assert torch.load(tmp_path / "one" / "last.pt", weights_only=True)["step"] == 2

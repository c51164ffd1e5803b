import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from vidar_world import checkpoints as ck


@dataclasses.dataclass
class TinyCfg:
    width: int = 4
    depth: int = 2


class Tiny(torch.nn.Module):
    def __init__(self, cfg: TinyCfg):
        super().__init__()
        self.cfg = cfg
        self.layers = torch.nn.Sequential(*[torch.nn.Linear(cfg.width, cfg.width) for _ in range(cfg.depth)])


def _save(path, cfg=TinyCfg(), **kw):
    torch.manual_seed(0)
    m = Tiny(cfg)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    m.layers[0].weight.sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    ck.save_checkpoint(path, model=m, model_config=cfg, step=7, optimizer=opt, scheduler=sched, train_config={"lr": 1e-3}, **kw)
    return m, opt


def test_roundtrip_weights_optimizer_rng(tmp_path):
    p = tmp_path / "a" / "ck.pt"
    m, opt = _save(p)
    torch.manual_seed(123)
    np.random.seed(5)
    state = ck.rng_state()
    ck.save_checkpoint(p, model=m, model_config=m.cfg, step=7, optimizer=opt)
    expect = (torch.rand(3), np.random.rand(3))
    c = ck.load_checkpoint(p, config_cls=TinyCfg)
    assert c["step"] == 7 and c["model_config"] == TinyCfg()
    m2 = Tiny(c["model_config"])
    ck.load_state_into(m2, c["model"])
    assert all(torch.equal(a, b) for a, b in zip(m.state_dict().values(), m2.state_dict().values()))
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-3)
    opt2.load_state_dict(c["optimizer"])
    assert torch.equal(opt2.state_dict()["state"][0]["exp_avg"], opt.state_dict()["state"][0]["exp_avg"])
    ck.set_rng_state(c["rng"])
    assert torch.equal(torch.rand(3), expect[0]) and np.array_equal(np.random.rand(3), expect[1])
    del state


def test_half_export_loads_back_as_float32(tmp_path):
    m, _ = _save(tmp_path / "full.pt")
    ck.save_checkpoint(tmp_path / "half.pt", model=m, model_config=m.cfg, half=True, rng=False)
    c = ck.load_checkpoint(tmp_path / "half.pt", config_cls=TinyCfg)
    assert c["model"]["layers.0.weight"].dtype == torch.float16
    m2 = Tiny(c["model_config"])
    ck.load_state_into(m2, c["model"])
    assert m2.layers[0].weight.dtype == torch.float32
    assert torch.allclose(m2.layers[0].weight, m.layers[0].weight, atol=1e-3)


def test_missing_corrupt_foreign_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        ck.load_checkpoint(tmp_path / "nope.pt", config_cls=TinyCfg)
    p = tmp_path / "ck.pt"
    _save(p)
    data = p.read_bytes()
    bad = tmp_path / "truncated.pt"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="corrupt"):
        ck.load_checkpoint(bad, config_cls=TinyCfg)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="corrupt"):
        ck.load_checkpoint(garbage, config_cls=TinyCfg)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(ValueError, match="not a vidar-world checkpoint"):
        ck.load_checkpoint(foreign, config_cls=TinyCfg)


def test_mismatched_config_and_weights(tmp_path):
    p = tmp_path / "ck.pt"
    ck.save_checkpoint(p, model=Tiny(TinyCfg()), model_config={"width": 4, "depth": 2, "colour": "red"})
    with pytest.raises(ValueError, match=r"model config does not fit.*colour"):
        ck.load_checkpoint(p, config_cls=TinyCfg)
    ck.save_checkpoint(p, model=Tiny(TinyCfg(width=8)), model_config=TinyCfg(width=4))
    c = ck.load_checkpoint(p, config_cls=TinyCfg)
    with pytest.raises(ValueError, match="shape mismatches.*layers.0.weight"):
        ck.load_state_into(Tiny(c["model_config"]), c["model"])
    ck.save_checkpoint(p, model=Tiny(TinyCfg(depth=3)), model_config=TinyCfg(depth=2))
    with pytest.raises(ValueError, match="unexpected.*layers.2"):
        ck.load_state_into(Tiny(ck.load_checkpoint(p, config_cls=TinyCfg)["model_config"]), ck.load_checkpoint(p, config_cls=TinyCfg)["model"])


def test_weights_only_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    p = tmp_path / "evil.pt"
    torch.save({"format": ck.FORMAT, "payload": Evil()}, p)
    with pytest.raises(ValueError, match="corrupt or not a vidar-world checkpoint"):
        ck.load_checkpoint(p, config_cls=TinyCfg)


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    p = tmp_path / "ck.pt"
    _save(p)
    before = p.read_bytes()

    def exploding_save(obj, f):
        f.write(b"partial bytes")
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(ck.torch, "save", exploding_save)
    with pytest.raises(KeyboardInterrupt):
        ck.save_checkpoint(p, model=Tiny(TinyCfg()), model_config=TinyCfg(), step=8)
    assert p.read_bytes() == before  # the previous checkpoint survives intact
    assert sorted(os.listdir(tmp_path)) == ["ck.pt"]  # no temp file left behind
    monkeypatch.undo()
    assert ck.load_checkpoint(p, config_cls=TinyCfg)["step"] == 7


def test_load_model_and_pretrained_with_the_real_model(tmp_path):
    import vidar_world
    from vidar_world.model.config import preset
    from vidar_world.model.vidar import ViDAR

    torch.manual_seed(0)
    m = ViDAR(preset("tiny"))
    p = ck.save_checkpoint(tmp_path / "tiny.pt", model=m, model_config=m.config, half=True)
    loaded = vidar_world.load_pretrained(p)
    assert isinstance(loaded, ViDAR) and not loaded.training and loaded.config == m.config
    with pytest.raises(FileNotFoundError, match="no pretrained checkpoint"):
        vidar_world.load_pretrained(tmp_path / "missing.pt")
    # a checkpoint whose config builds a differently-sized model than its weights
    ck.save_checkpoint(tmp_path / "bad.pt", model=m, model_config=preset("tiny", embed_dim=32))
    with pytest.raises(ValueError, match="do not match"):
        ck.load_model(tmp_path / "bad.pt")


@pytest.mark.skipif(not ck.DEFAULT_CHECKPOINT.is_file(), reason="shipped checkpoint not trained yet")
def test_shipped_checkpoint_loads_without_network():
    import vidar_world

    m = vidar_world.load_pretrained()
    assert not m.training
    size_mb = ck.DEFAULT_CHECKPOINT.stat().st_size / 1e6
    assert size_mb < 20, f"shipped checkpoint is {size_mb:.1f} MB"


def test_fast_checkpoint_is_v4_with_one_decoder_layer():
    """The fast simulator differs from v4, its parent, in its decoder depth only (the recipe, read-out and the
    rest of the architecture are v4's), and its weights are its own, not a cut copy."""
    v4, fast = ck.load_model(ck.V4_CHECKPOINT), ck.load_model(ck.FAST_CHECKPOINT)
    assert v4.config.decoder_layers == 3 and fast.config.decoder_layers == 1
    assert dataclasses.replace(fast.config, decoder_layers=3, collision_threshold=v4.config.collision_threshold) == v4.config
    assert not torch.equal(fast.state_dict()["decoder.layers.0.ffn.net.0.weight"],
                           v4.state_dict()["decoder.layers.2.ffn.net.0.weight"])  # fine-tuned
    assert ck.FAST_CHECKPOINT.stat().st_size / 1e6 < 5


def test_v6_is_v4_fine_tuned_on_larger_cameras():
    """v6 is v4's architecture on 128 x 224 cameras (nothing else differs), and its weights moved."""
    v4, v6 = ck.load_model(ck.V4_CHECKPOINT), ck.load_model(ck.V6_CHECKPOINT)
    assert v4.config.image_size == (64, 112) and v6.config.image_size == (128, 224)
    assert dataclasses.replace(v6.config, image_size=(64, 112), collision_threshold=v4.config.collision_threshold) == v4.config
    name = "backbone.stem.0.weight"
    assert not torch.equal(v4.state_dict()[name], v6.state_dict()[name])


def test_v7_is_v6_fine_tuned_on_counterfactual_futures():
    """v7 is v6's model (the same config but for its own collision threshold), trained on counterfactual futures
    from v6's file, and its weights moved."""
    v6, v7 = ck.load_model(ck.V6_CHECKPOINT), ck.load_model(ck.V7_CHECKPOINT)
    assert dataclasses.replace(v7.config, collision_threshold=v6.config.collision_threshold) == v6.config
    tc = ck.load_checkpoint(ck.V7_CHECKPOINT)["train_config"]
    assert tc["counterfactual_futures"] == 0.5 and tc["init_from"] == "vidar_world/assets/vidar_v6.pt"
    name = "decoder.layers.0.ffn.net.0.weight"
    assert not torch.equal(v6.state_dict()[name], v7.state_dict()[name])


def test_v8_is_v7_fine_tuned_with_the_column_bce():
    """v8 is v7's model trained with the column BCE (nothing else in the config differs but the threshold), from
    v7's file, and its weights moved."""
    v7, v8 = ck.load_model(ck.V7_CHECKPOINT), ck.load_model(ck.V8_CHECKPOINT)
    assert v7.config.occupancy_weight == 0.0 and v8.config.occupancy_weight == 1.0
    assert dataclasses.replace(v8.config, occupancy_weight=0.0, collision_threshold=v7.config.collision_threshold,
                               observed_collision_threshold=None, observed_moving_collision_threshold=None) == v7.config
    tc = ck.load_checkpoint(ck.V8_CHECKPOINT)["train_config"]
    assert tc["counterfactual_futures"] == 0.5 and tc["init_from"] == "vidar_world/assets/vidar_v7.pt"
    name = "head.proj.weight"
    assert not torch.equal(v7.state_dict()[name], v8.state_dict()[name])


def test_default_checkpoint_is_v8_trained_on_all_six_futures():
    """v9 is v8's model (the same config but the read-out thresholds) trained from v8's file with the supervised
    future drawn from all 6 of a clip, and its weights moved."""
    v8, v9 = ck.load_model(ck.V8_CHECKPOINT), ck.load_model(ck.DEFAULT_CHECKPOINT)
    keep = {k: getattr(v8.config, k) for k in ("collision_threshold", "observed_collision_threshold",
                                               "observed_moving_collision_threshold")}
    assert dataclasses.replace(v9.config, **keep) == v8.config
    tc8, tc9 = (ck.load_checkpoint(p)["train_config"] for p in (ck.V8_CHECKPOINT, ck.DEFAULT_CHECKPOINT))
    assert tc8["num_train_futures"] == 3 and tc9["num_train_futures"] == 6
    assert tc9["init_from"] == "vidar_world/assets/vidar_v8.pt" and tc9["seed"] == 1
    name = "decoder.layers.0.ffn.net.0.weight"
    assert not torch.equal(v8.state_dict()[name], v9.state_dict()[name])


@pytest.mark.parametrize("checkpoint, preset_name, free", [("FAST_CHECKPOINT", "cpu-fast", {"name", "init_from"}),
                                                          ("V6_CHECKPOINT", "cpu-v6", {"name"}),
                                                          ("V7_CHECKPOINT", "cpu-v7", {"name"}),
                                                          ("V8_CHECKPOINT", "cpu-v8", {"name"}),
                                                          ("DEFAULT_CHECKPOINT", "cpu-v9", {"name"})])
def test_make_targets_train_the_recipe_the_shipped_checkpoints_record(checkpoint, preset_name, free):
    """`make checkpoint` trains `cpu-v9`, `make checkpoint-v8` `cpu-v8`, `make checkpoint-v7` `cpu-v7`, `make checkpoint-v6` `cpu-v6` and `make
    checkpoint-fast` `cpu-fast`: each must be the run that made the shipped file (its recorded train config, all but
    the preset's label and, for the fast one, where the cut weights lay: the Makefile passes them) and build its model, and the Makefile's export must set the file's
    collision threshold (tuned on validation starts after training)."""
    import re

    from vidar_world.config_utils import to_dict
    from vidar_world.train import get_preset, model_config, recorded_train_config

    path = getattr(ck, checkpoint)
    ckpt = ck.load_checkpoint(path)
    preset = get_preset(preset_name)
    recorded = recorded_train_config(ckpt)
    differ = {k for k, v in to_dict(preset).items() if recorded.get(k) != v}
    assert differ == free, differ
    mc = ckpt["model_config"]
    thresholds = {k: getattr(mc, k) for k in ("collision_threshold", "observed_collision_threshold",
                                              "observed_moving_collision_threshold")}
    assert dataclasses.replace(model_config(preset), **thresholds) == mc
    makefile = (Path(__file__).resolve().parents[1] / "Makefile").read_text().replace("\\\n", " ")  # join continued lines
    exports = re.findall(r"checkpoints export \S+ vidar_world/assets/" + path.name + r"(.*)", makefile)
    assert len(exports) == 1, exports
    given = dict(kv.split("=", 1) for kv in exports[0].split() if "_threshold=" in kv)
    assert given == {k: f"{v:g}" for k, v in thresholds.items() if v is not None}, (given, thresholds)


def test_export_sets_read_out_keys_only(tmp_path, capsys):
    """`export SRC DST --readout readout_null_offset=-0.5` changes that read-out setting of the shipped config
    and nothing else; a key that shapes the model, or a bad value, is refused with a message that names it."""
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    model = ViDAR(preset("tiny", null_logit=True))
    src = tmp_path / "train.pt"
    ck.save_checkpoint(src, model=model, model_config=model.config, step=3)
    assert ck._main(["export", str(src), str(tmp_path / "a.pt"), "--readout", "readout_null_offset=-0.5"]) == 0
    a = ck.load_model(tmp_path / "a.pt")
    assert a.config.readout_null_offset == -0.5
    assert dataclasses.replace(a.config, readout_null_offset=0.0) == model.config
    assert a.readout_threshold() == pytest.approx(float(model.null.detach()) - 0.5, abs=1e-3)  # fp16 weights
    assert ck._main(["export", str(src), str(tmp_path / "b.pt"), "--readout", "embed_dim=8"]) == 2
    assert "not read-out settings" in capsys.readouterr().err and not (tmp_path / "b.pt").exists()
    assert ck._main(["export", str(src), str(tmp_path / "c.pt"), "--readout", "readout_null_offset=nan"]) == 2
    assert "readout_null_offset must be finite" in capsys.readouterr().err and not (tmp_path / "c.pt").exists()
    # one offset per future step, as JSON: read back as a tuple from the weights-only checkpoint
    assert ck._main(["export", str(src), str(tmp_path / "d.pt"), "--readout", "readout_null_offset=[-1, -0.75, -0.5]"]) == 0
    d = ck.load_model(tmp_path / "d.pt")
    assert d.config.readout_null_offset == (-1.0, -0.75, -0.5)
    assert d.readout_threshold(2) == pytest.approx(float(model.null.detach()) - 0.75, abs=1e-3)


def test_keep_decoder_layers_runs_the_kept_layers_in_order(tmp_path, capsys):
    """`keep-decoder-layers SRC DST --keep 2 0` gives a 2-layer decoder whose step is the source's layer 2
    then its layer 0 (run by hand below), with every other weight unchanged; bad layer lists are refused."""
    from vidar_world.model import ViDAR, preset

    torch.manual_seed(0)
    src_model = ViDAR(preset("tiny", decoder_layers=3, decoder_residual=True)).eval()
    src = ck.save_checkpoint(tmp_path / "src.pt", model=src_model, model_config=src_model.config, step=5)
    assert ck._main(["keep-decoder-layers", str(src), str(tmp_path / "cut.pt"), "--keep", "2", "0"]) == 0
    cut = ck.load_model(tmp_path / "cut.pt")
    assert cut.config == dataclasses.replace(src_model.config, decoder_layers=2)
    own = src_model.state_dict()
    assert all(torch.equal(v, own[k]) for k, v in cut.state_dict().items() if not k.startswith("decoder.layers."))

    dec = src_model.decoder
    S, C = dec.cfg.grid.bev_size, dec.cfg.embed_dim
    prev, action = torch.randn(1, C, S, S), torch.tensor([[1.0, 0.1, 0.05]])
    lidar_to_ego = torch.eye(4)[None]
    layers = dec.layers
    with torch.no_grad():
        dec.layers = torch.nn.ModuleList([layers[2], layers[0]])  # the same maths, by hand
        want = dec(prev, action, lidar_to_ego)
        dec.layers = layers
        got = cut.decoder(prev, action, lidar_to_ego)
        full = dec(prev, action, lidar_to_ego)
    torch.testing.assert_close(got, want)
    assert not torch.allclose(got, full, atol=1e-4)  # dropping a layer changes the step

    for keep in (["3"], ["1", "1"]):
        assert ck._main(["keep-decoder-layers", str(src), str(tmp_path / "bad.pt"), "--keep", *keep]) == 2
        assert "distinct layers of the 3" in capsys.readouterr().err and not (tmp_path / "bad.pt").exists()
    assert ck._main(["keep-decoder-layers", str(src), str(tmp_path / "bad.pt"), "--keep", "a"]) == 2
    assert "must be layer numbers, got ['a']" in capsys.readouterr().err
    with pytest.raises(ValueError, match="layer numbers"):
        ck.keep_decoder_layers(src, tmp_path / "bad.pt", [2.7])
    with pytest.raises(ValueError, match="same file"):
        ck.keep_decoder_layers(src, src, [0])

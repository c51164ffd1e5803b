"""Checkpoints: atomic save, safe load, config validation.

A checkpoint is one `torch.save` dict:

    {"format": "vidar-world-checkpoint", "version": 1, "step": int,
     "model_config": dict (ModelConfig as plain data), "train_config": dict | None,
     "model": state_dict, "optimizer": state_dict | None, "scheduler": state_dict | None,
     "rng": {"torch": ByteTensor, "numpy": [...], "python": (...)} | None, "extra": dict}

Only plain data and tensors, so `torch.load(weights_only=True)` reads it: a
checkpoint file cannot run code when loaded. Writes go to a temp file in the
same folder, are fsync'ed, then `os.replace`d over the target, so a kill
mid-write leaves the previous checkpoint intact.

The shipped default (`vidar_world/assets/vidar_default.pt`) is the same
format with only the model weights (fp16) and the config.
"""
from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vidar_world.atomic import make_temp
from vidar_world.config_utils import from_dict, to_dict

FORMAT = "vidar-world-checkpoint"
VERSION = 1
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "vidar_default.pt"
# v4, the default until v6 (docs/fidelity.md): v6 and the fast simulator were both fine-tuned from it.
V4_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vidar_v4.pt")
# v6, the default until v7: v4 fine-tuned on 128 x 224 cameras.
V6_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vidar_v6.pt")
# v7, the default until v8: v6 fine-tuned on counterfactual futures (docs/fidelity.md, "v7").
V7_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vidar_v7.pt")
# v8, the default until v9: v7 fine-tuned with the column BCE (docs/fidelity.md, "v8"); v9 (the default) is v8
# fine-tuned on futures drawn from all 3 s (docs/fidelity.md, "v9").
V8_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vidar_v8.pt")
# The fast simulator (v5): v4's weights with a 1-layer Future Decoder, fine-tuned; an imagined step costs about
# half of v4's, its clouds are up to 11 % further from the truth than v4's (docs/fidelity.md, "v5").
FAST_CHECKPOINT = DEFAULT_CHECKPOINT.with_name("vidar_fast.pt")
_REQUIRED = ("format", "version", "step", "model_config", "model")
# ModelConfig keys added after the v1 checkpoints (vidar_world/assets/*.pt were written without them) whose
# defaults reproduce v1 behaviour: a checkpoint may lack these. Any other missing key is an error, never a
# silent default. A new ModelConfig field belongs here only if its default keeps the old checkpoints' model.
POST_V1_MODEL_KEYS = frozenset({"null_logit", "ray_sampling", "ray_voxel", "current_frame_weight", "decoder_residual",
                                "readout_window", "supervise_all_futures", "readout_null_offset",
                                "collision_threshold", "occupancy_weight", "occupancy_range", "moving_weight",
                                "motion_features", "observed_collision_threshold",
                                "observed_moving_collision_threshold"})


def rng_state() -> dict[str, Any]:
    """Global RNG states (torch, numpy, python) as weights_only-loadable data."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]), int(np_state[3]), float(np_state[4])],
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Inverse of `rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def _plain(cfg) -> dict[str, Any] | None:
    if cfg is None:
        return None
    if dataclasses.is_dataclass(cfg):
        return to_dict(cfg)
    if isinstance(cfg, dict):
        return dict(cfg)
    raise TypeError(f"config must be a dataclass or a dict, got {type(cfg).__name__}")


def save_checkpoint(
    path,
    *,
    model: torch.nn.Module | dict,
    model_config,
    step: int = 0,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler=None,
    train_config=None,
    rng: bool = True,
    extra: dict | None = None,
    half: bool = False,
) -> Path:
    """Write a checkpoint atomically to `path` (parents created); returns the path.

    `model` is a module (DDP wrappers are unwrapped) or a state dict.
    `half=True` stores floating weights as fp16 (the shipped file; loading casts back).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if hasattr(model, "module") and isinstance(model, torch.nn.parallel.DistributedDataParallel):
        model = model.module
    state = model.state_dict() if isinstance(model, torch.nn.Module) else dict(model)
    state = {k: (v.detach().cpu().half() if half and v.is_floating_point() else v.detach().cpu()) for k, v in state.items()}
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "step": int(step),
        "model_config": _plain(model_config),
        "train_config": _plain(train_config),
        "model": state,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "rng": rng_state() if rng else None,
        "extra": dict(extra or {}),
    }
    # temp file `.<name>.<pid>.<random>.tmp`, umask mode; orphans of killed writes of this target are removed
    fd, tmp = make_temp(path, ".tmp", legacy=(rf"\.{re.escape(path.name)}\.[a-z0-9_]{{8}}\.tmp",))
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)  # atomic on POSIX: readers see the old file or the new one, never half
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _model_config_cls():
    from vidar_world.model.config import ModelConfig

    return ModelConfig


def _missing_config_keys(cls, data: dict, optional=frozenset(), where: str = "") -> list[str]:
    """Fields of dataclass `cls` (recursing into nested dataclass fields given as dicts) absent from `data`."""
    missing = []
    for f in dataclasses.fields(cls):
        name = f"{where}{f.name}"
        if f.name not in data:
            if f.name not in optional:
                missing.append(name)
            continue
        sub = f.type if dataclasses.is_dataclass(f.type) else (
            type(f.default_factory()) if f.default_factory is not dataclasses.MISSING else None)
        if isinstance(data[f.name], dict) and sub is not None and dataclasses.is_dataclass(sub):
            missing += _missing_config_keys(sub, data[f.name], frozenset(), f"{name}.")
    return missing


def check_finite_weights(state: dict, where: str) -> None:
    """`ValueError` naming the first floating tensor of `state` with a NaN or infinite value."""
    for name, t in state.items():
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()) and not torch.isfinite(t).all():
            bad = int((~torch.isfinite(t)).sum())
            kinds = [k for k, m in (("NaN", torch.isnan(t)), ("inf", torch.isinf(t))) if bool(m.any())]
            raise ValueError(
                f"{where}: non-finite weights: {name!r} has {bad} of {t.numel()} values {' and '.join(kinds)} "
                "(a diverged training run?); load an earlier checkpoint (e.g. a step<N>.pt snapshot) or retrain")


def load_checkpoint(path, *, config_cls=None, map_location="cpu", allow_nonfinite: bool = False) -> dict[str, Any]:
    """Read and validate a checkpoint. Returns the dict of the module docstring with
    `"model_config"` rebuilt as a `config_cls` dataclass (default `ModelConfig`).

    Raises `FileNotFoundError` if missing, `ValueError` if the file is corrupt, not a
    vidar-world checkpoint, from a newer format, has no model_config or one that lacks keys
    (other than `POST_V1_MODEL_KEYS`) or does not fit `config_cls`, or (unless
    `allow_nonfinite`) holds NaN / infinite model weights.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, foreign pickle, code objects rejected by weights_only
        raise ValueError(f"checkpoint {path} is corrupt or not a vidar-world checkpoint ({type(e).__name__}: {str(e)[:300]})") from e
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"checkpoint {path} is not a vidar-world checkpoint (no format={FORMAT!r} marker)")
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {path} is incomplete: missing {missing}")
    if int(ckpt["version"]) > VERSION:
        raise ValueError(f"checkpoint {path} has format version {ckpt['version']}; this vidar-world reads up to {VERSION}")
    cls = config_cls or _model_config_cls()
    mc = ckpt["model_config"]
    if mc is None:
        raise ValueError(f"checkpoint {path} has no model_config (None): the model it holds cannot be rebuilt")
    if not isinstance(mc, dict):
        raise ValueError(f"checkpoint {path}: model_config must be a dict, got {type(mc).__name__}")
    missing = _missing_config_keys(cls, mc, POST_V1_MODEL_KEYS if cls is _model_config_cls() else frozenset())
    if missing:
        raise ValueError(f"checkpoint {path}: model_config is missing key(s) {missing}; refusing to fill them with "
                         f"this version's defaults (they may not be the ones the weights were trained with); a key added "
                         f"to ModelConfig after this checkpoint, whose default keeps the old model, belongs in "
                         f"vidar_world.checkpoints.POST_V1_MODEL_KEYS")
    try:
        ckpt["model_config"] = from_dict(cls, mc)
    except (ValueError, TypeError) as e:
        raise ValueError(f"checkpoint {path}: its model config does not fit this version's {cls.__name__}: {e}") from e
    if not allow_nonfinite:
        check_finite_weights(ckpt["model"], f"checkpoint {path}")
    return ckpt


def load_state_into(model: torch.nn.Module, state: dict[str, torch.Tensor], where: str = "checkpoint",
                    new_modules: tuple[str, ...] = ()) -> None:
    """`load_state_dict(strict=True)` with an error that names the mismatched keys and shapes. Weights of the
    `new_modules` (name prefixes, e.g. `"motion."`) may be missing from `state`: they keep their initialisation
    (a fine-tune that adds a zero-initialised module to a trained model)."""
    own = model.state_dict()
    missing = sorted(k for k in set(own) - set(state) if not k.startswith(tuple(new_modules)))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: {tuple(state[k].shape)} vs model {tuple(own[k].shape)}" for k in own if k in state and own[k].shape != state[k].shape]
    if missing or unexpected or shapes:
        raise ValueError(
            f"{where}: weights do not match the model built from its config: "
            f"missing {missing[:8]}{'...' if len(missing) > 8 else ''}, unexpected {unexpected[:8]}{'...' if len(unexpected) > 8 else ''}, "
            f"shape mismatches {shapes[:8]}"
        )
    model.load_state_dict(state, strict=not new_modules)  # copy_ casts fp16 weights back to the model's fp32


def load_model(path, device="cpu"):
    """Build a `ViDAR` from a checkpoint's config and load its weights; returns it in eval mode."""
    from vidar_world.model.vidar import ViDAR

    ckpt = load_checkpoint(path)
    model = ViDAR(ckpt["model_config"])
    load_state_into(model, ckpt["model"], where=f"checkpoint {path}")
    return model.to(device).eval()


def load_pretrained(path=None, device="cpu"):
    """The shipped default world model (`vidar_world/assets/vidar_default.pt`), no network."""
    path = Path(path) if path is not None else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(
            f"no pretrained checkpoint at {path}; train one with `vidar-world train --config cpu` "
            "and export it with `python -m vidar_world.checkpoints export RUN/last.pt DEST.pt`"
        )
    return load_model(path, device)


def _same_file(a: Path, b: Path) -> bool:
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)
    return a.resolve() == b.resolve()


# ModelConfig fields that only choose how the occupancy is read out (no weight depends on them), which an
# export may set: the read-out of a trained model is tuned on validation clips after training.
READOUT_KEYS = ("readout_window", "readout_min_logit", "readout_null_offset", "collision_threshold",
                "observed_collision_threshold", "observed_moving_collision_threshold")


def export_weights(src, dst, half: bool = True, readout: dict | None = None) -> Path:
    """Strip a training checkpoint down to config + weights (fp16 by default) for shipping.

    `readout`: new values of `READOUT_KEYS` for the exported model config (validated by ModelConfig).
    `ValueError` when `dst` is `src` (same path, another spelling, a link to it): the export
    would replace the training checkpoint and lose its optimizer, scheduler and RNG state.
    """
    bad = sorted(set(readout or {}) - set(READOUT_KEYS))
    if bad:
        raise ValueError(f"export: {bad} are not read-out settings; an export may set only {list(READOUT_KEYS)}")
    src, dst = Path(src), Path(dst)
    if _same_file(src, dst):
        other = src.with_name(f"{src.stem}-weights{src.suffix or '.pt'}")
        raise ValueError(f"export: {dst} is the same file as {src}; exporting over it would replace the training "
                         f"checkpoint (optimizer, scheduler and RNG state lost). Write to another file: "
                         f"python -m vidar_world.checkpoints export {src} {other}")
    ckpt = load_checkpoint(src)
    mcfg = dataclasses.replace(ckpt["model_config"], **(readout or {})) if readout else ckpt["model_config"]
    return save_checkpoint(
        dst,
        model=ckpt["model"],
        model_config=mcfg,
        step=ckpt["step"],
        train_config=ckpt.get("train_config"),
        rng=False,
        extra={"exported_from": str(src), **{k: v for k, v in (ckpt.get("extra") or {}).items() if isinstance(v, (int, float, str))}},
        half=half,
    )


def keep_decoder_layers(src, dst, keep: list[int], half: bool = False) -> Path:
    """Write a copy of checkpoint `src` whose Future Decoder keeps only layers `keep` (in that order).

    The starting point of a lighter decoder: layer `keep[i]` of `src` becomes layer `i`, the model
    config gets `decoder_layers=len(keep)`, every other weight is kept; fine-tune it with
    `TrainConfig.init_from` and `model_overrides={"decoder_layers": len(keep)}` (docs/fidelity.md).
    Without fine-tuning the shortened decoder is not a good model: its later layers were trained on
    the dropped layers' output. Writes weights and model config only: no optimizer, scheduler or train
    config (the source's would describe the deeper model); `extra` records where the layers came from.
    """
    src, dst = Path(src), Path(dst)
    if _same_file(src, dst):
        raise ValueError(f"keep_decoder_layers: {dst} is the same file as {src}; write to another file")
    ckpt = load_checkpoint(src)
    n = ckpt["model_config"].decoder_layers
    if not all(isinstance(k, int) or (isinstance(k, str) and k.strip().isdigit()) for k in keep):
        raise ValueError(f"keep_decoder_layers: keep must be layer numbers, got {list(keep)}")
    keep = [int(k) for k in keep]
    if not keep or len(set(keep)) != len(keep) or not all(0 <= k < n for k in keep):
        raise ValueError(f"keep_decoder_layers: keep must name distinct layers of the {n} in {src} "
                         f"(0 to {n - 1}), got {keep}")
    prefix = "decoder.layers."
    state = {}
    for name, value in ckpt["model"].items():
        if not name.startswith(prefix):
            state[name] = value
            continue
        layer, rest = name[len(prefix):].split(".", 1)
        if int(layer) in keep:
            state[f"{prefix}{keep.index(int(layer))}.{rest}"] = value
    return save_checkpoint(
        dst,
        model=state,
        model_config=dataclasses.replace(ckpt["model_config"], decoder_layers=len(keep)),
        step=ckpt["step"],
        rng=False,
        extra={"decoder_layers_kept_from": f"{src}: layers {keep} of {n}"},
        half=half,
    )


def _number_or_null(text: str):
    """A --readout value: JSON (`-0.5`, `2`, `null`), else a float (`nan` reaches ModelConfig's check)."""
    try:
        return json.loads(text)
    except ValueError:
        return float(text)


def _write(make) -> int:
    """Run `make()` (which writes a checkpoint and returns its path): exit code 0 and its size, or 2 and the error."""
    try:
        out = make()
    except (ValueError, FileNotFoundError) as e:
        print(f"vidar_world.checkpoints: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


def _readout_pairs(args: list[str]) -> dict | None:
    pairs = [a.split("=", 1) for a in args]
    if any(len(p) != 2 for p in pairs):
        raise ValueError(f"--readout expects KEY=VALUE, got {args}")
    return {k: _number_or_null(v) for k, v in pairs} or None


def _main(argv: list[str]) -> int:
    usage = ("usage: python -m vidar_world.checkpoints export SRC.pt DST.pt [--readout KEY=VALUE ...]\n"
             "       python -m vidar_world.checkpoints keep-decoder-layers SRC.pt DST.pt --keep I [J ...]")
    if argv[:1] == ["keep-decoder-layers"] and len(argv) >= 5 and argv[3] == "--keep":
        return _write(lambda: keep_decoder_layers(argv[1], argv[2], argv[4:]))
    if argv[:1] == ["export"] and len(argv) >= 3 and (len(argv) == 3 or argv[3] == "--readout"):
        return _write(lambda: export_weights(argv[1], argv[2], readout=_readout_pairs(argv[4:])))
    print(usage, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))

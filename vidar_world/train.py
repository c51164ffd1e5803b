"""`vidar-world train`: train a ViDAR world model on CPU, one GPU, or many through torchrun.

    vidar-world train --config cpu --out runs/cpu --max-minutes 80 --threads 2
    vidar-world train --config cpu --out runs/cpu --resume          # continue after a kill
    torchrun --nproc_per_node 8 -m vidar_world.cli train --config gpu --out runs/gpu

Recipe as the paper: AdamW (lr 2e-4, weight decay 0.01), linear warm-up then
cosine annealing, gradient-norm clipping (35, as the official BEVFormer-based
configs), 3 training futures with one supervised per step (the model's loss).

Determinism and resume: the batch of step s and every random draw inside it
come from `(seed, s, rank)` alone, so a run resumed from a checkpoint at step s
computes exactly the step s an uninterrupted run would. Checkpoints hold the
model, optimizer, scheduler and RNG states and are written atomically.

DDP: under torchrun (WORLD_SIZE > 1) each rank trains on its own shard of every
epoch's permutation; gradients are averaged by `DistributedDataParallel`
(gloo on CPU, nccl on CUDA). Without torchrun the same code runs in one process.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vidar_world.clip import collate
from vidar_world.config_utils import from_dict, to_dict
from vidar_world.precision import PRECISIONS, autocast, precision_name, resolve_precision


@dataclass
class TrainConfig:
    """Everything that defines a training run (stored in every checkpoint)."""

    name: str = "cpu"
    model: str = "cpu"  # ModelConfig preset (vidar_world.model.config.preset)
    model_overrides: dict = field(default_factory=dict)  # e.g. {"loss": "dvr"} for the ablation
    world_overrides: dict = field(default_factory=dict)  # WorldConfig fields; camera size follows the model
    data: str = "synthtown"  # "synthtown", "nuscenes:/path", or "random" (shape-only fake clips, for tests)
    cache_dir: str | None = "cache/synthtown"  # pre-rendered clips (vidar-world make-cache); None: render on the fly
    train_clips: int = 1536
    val_clips: int = 16
    batch_size: int = 2  # per rank
    steps: int = 3000  # total optimizer steps: the cosine schedule ends here
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    warmup_ratio: float = 1.0 / 3.0  # lr starts at lr * warmup_ratio
    min_lr_ratio: float = 1e-3  # cosine floor
    grad_clip: float = 35.0
    num_train_futures: int = 3
    val_every: int = 500  # steps between validation CD (0: off)
    ckpt_every: int = 100  # steps between checkpoints
    log_every: int = 10
    seed: int = 0
    num_workers: int = 0  # DataLoader workers
    # "auto": bf16 autocast where the CPU has AMX / AVX512-BF16 or the GPU supports bf16, else fp32
    # (vidar_world.precision); "fp32" or "bf16" to force.
    precision: str = "auto"
    # Train on random history lengths: each step keeps the last h frames, h uniform in
    # [min_history, the clips' num_history] from the step's seed (0: always the full history).
    min_history: int = 0
    # Start from these weights (a checkpoint's model, fp16 exports included) instead of the seed's random
    # init: a fine-tune, with a fresh optimizer and schedule. A resume of the run itself ignores it.
    init_from: str | None = None
    # Share of the training clips (fixed per clip) whose future is a counterfactual drive rendered by SynthTown
    # (vidar_world/data/counterfactual.py): random speed and yaw rate from the clip's now. 0: logged futures only.
    counterfactual_futures: float = 0.0
    # Learning-rate multiplier for the weights of modules a fine-tune adds to its init_from model (zero-initialised,
    # `NEW_MODULES`): at a fine-tune's small lr they would barely leave zero in a few hundred steps.
    new_module_lr_scale: float = 1.0

    def __post_init__(self):
        for name in ("train_clips", "val_clips", "batch_size", "steps", "num_train_futures", "ckpt_every", "log_every",
                     "warmup_steps", "val_every", "num_workers", "seed", "min_history"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"TrainConfig.{name} must be an integer, got {v!r}")
        for name in ("train_clips", "val_clips", "batch_size", "steps", "num_train_futures", "ckpt_every", "log_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        for name in ("lr", "grad_clip", "new_module_lr_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ValueError(f"TrainConfig.{name} must be a positive finite number, got {v!r}")
        if self.min_history < 0:
            raise ValueError(f"TrainConfig.min_history must be >= 0, got {self.min_history}")
        cf = self.counterfactual_futures
        if isinstance(cf, bool) or not isinstance(cf, (int, float)) or not 0.0 <= cf <= 1.0:
            raise ValueError(f"TrainConfig.counterfactual_futures must be a share in [0, 1], got {cf!r}")
        if cf > 0 and self.data != "synthtown":
            raise ValueError(f"TrainConfig.counterfactual_futures needs data='synthtown' (SynthTown renders the truth of "
                             f"a drive the log never took), got data={self.data!r}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {PRECISIONS}, got {self.precision!r}")
        if self.warmup_steps < 0 or self.val_every < 0 or self.num_workers < 0:
            raise ValueError("TrainConfig: warmup_steps, val_every and num_workers must be >= 0")


PRESETS: dict[str, TrainConfig] = {
    # CI: a few steps in seconds on shape-only random clips.
    "tiny": TrainConfig(
        name="tiny", model="tiny", data="random", cache_dir=None, train_clips=8, val_clips=2, batch_size=2, steps=4,
        warmup_steps=1, val_every=0, ckpt_every=2, log_every=1,
        world_overrides={"lidar": {"beams": 8, "azimuths": 64}},
    ),
    # The shipped checkpoint: 2 shared CPU cores, about 80 minutes. Steps come from the measured step time
    # (1.3-2.5 s at batch 2 on one thread while the machine was shared), so the cosine
    # schedule completes inside the budget. One DataLoader worker renders/caches clips beside the step.
    "cpu": TrainConfig(name="cpu", model="cpu", train_clips=1536, val_clips=8, batch_size=2, steps=3000,
                       warmup_steps=100, val_every=500, ckpt_every=50, num_workers=1),
    # The DVR ablation (4D-Occ loss), same model and data, a third of the steps (it ran beside the main run,
    # at lower priority, and got a fraction of a core while the machine was shared).
    "cpu-dvr": TrainConfig(name="cpu-dvr", model="cpu", model_overrides={"loss": "dvr"}, train_clips=1536,
                           val_clips=8, batch_size=2, steps=1000, warmup_steps=15, val_every=0, ckpt_every=25,
                           num_workers=1),
    # The v2 shipped checkpoint (docs/fidelity.md): the v1 model with what the matched 400-step runs kept
    # (null logit, voxel ray sampling, decoder residual; current-frame supervision did not pay), trained on
    # random 2-6-frame histories of 6-frame clips; soft-argmax read-out (window 2). Sized to ~65 min on one thread.
    "cpu-v2": TrainConfig(name="cpu-v2", model="cpu", cache_dir="cache/synthtown",
                          model_overrides={"null_logit": True, "ray_sampling": "voxel", "decoder_residual": True,
                                           "readout_window": 2},
                          world_overrides={"num_history": 6}, min_history=2, train_clips=1536, val_clips=8,
                          batch_size=2, steps=3200, warmup_steps=100, val_every=0, ckpt_every=50, num_workers=1),
    # v3: v2 with every training future supervised (the paper's ablation; the matched 400-step runs had it
    # 0.21 m^2 better in mean CD than one random future). Same data, steps and seed as cpu-v2.
    "cpu-v3": TrainConfig(name="cpu-v3", model="cpu", cache_dir="cache/synthtown",
                          model_overrides={"null_logit": True, "ray_sampling": "voxel", "decoder_residual": True,
                                           "readout_window": 2, "supervise_all_futures": True},
                          world_overrides={"num_history": 6}, min_history=2, train_clips=1536, val_clips=8,
                          batch_size=2, steps=3200, warmup_steps=100, val_every=0, ckpt_every=50, num_workers=1),
    # One GPU (or torchrun over several): larger model, more data, paper-like schedule.
    "gpu": TrainConfig(name="gpu", model="gpu", cache_dir="cache/synthtown-gpu", train_clips=24000, val_clips=64,
                       batch_size=8, steps=60000, warmup_steps=500, val_every=2000, ckpt_every=500, log_every=50,
                       num_workers=4),
}

# The fast simulator (vidar_world/assets/vidar_fast.pt; docs/fidelity.md, "v5"): the shipped v4 cut to its last
# decoder layer (`python -m vidar_world.checkpoints keep-decoder-layers`, passed as init_from) and fine-tuned with
# cpu-v2's data and seeds: 450 steps, then continued to 1500 with --continue-from (`make checkpoint-fast`).
PRESETS["cpu-fast"] = dataclasses.replace(
    PRESETS["cpu-v2"], name="cpu-fast", steps=1500, warmup_steps=20, lr=1e-4,
    world_overrides=dict(PRESETS["cpu-v2"].world_overrides),
    model_overrides={**PRESETS["cpu-v2"].model_overrides, "readout_null_offset": -0.5, "decoder_layers": 1})

# v6 (vidar_world/assets/vidar_v6.pt, the default until v7; docs/fidelity.md, "v6"): v4 fine-tuned on cameras
# of twice the resolution, 128 x 224, with cpu-v2's data, seeds and cube rays: 400 steps, then continued to 800
# with --continue-from (`make checkpoint-v6`). Rendering the larger clips is the step's bottleneck, hence two workers.
PRESETS["cpu-v6"] = dataclasses.replace(
    PRESETS["cpu-v2"], name="cpu-v6", steps=800, warmup_steps=20, lr=6e-5, num_workers=2,
    init_from="vidar_world/assets/vidar_v4.pt", world_overrides=dict(PRESETS["cpu-v2"].world_overrides),
    model_overrides={**PRESETS["cpu-v2"].model_overrides, "readout_null_offset": -0.5, "image_size": [128, 224]})

# v7 (vidar_world/assets/vidar_v7.pt, the default until v8; docs/fidelity.md, "v7"): v6 fine-tuned 400 steps with the
# same schedule, half of the training clips (fixed per clip) driven along a counterfactual future that SynthTown
# renders (vidar_world/data/counterfactual.py), so the model learns what its action does (`make checkpoint-v7`).
PRESETS["cpu-v7"] = dataclasses.replace(
    PRESETS["cpu-v6"], name="cpu-v7", steps=400, init_from="vidar_world/assets/vidar_v6.pt", counterfactual_futures=0.5,
    world_overrides=dict(PRESETS["cpu-v6"].world_overrides), model_overrides=dict(PRESETS["cpu-v6"].model_overrides))

# v8 (vidar_world/assets/vidar_v8.pt, shipped until v9; docs/fidelity.md, "v8"): v7 fine-tuned 400 more steps of its
# own recipe with the column BCE added (ModelConfig.occupancy_weight), which trains what the planners' map and the
# env's collision flag read (`make checkpoint-v8`).
PRESETS["cpu-v8"] = dataclasses.replace(
    PRESETS["cpu-v7"], name="cpu-v8", init_from="vidar_world/assets/vidar_v7.pt",
    world_overrides=dict(PRESETS["cpu-v7"].world_overrides),
    model_overrides={**PRESETS["cpu-v7"].model_overrides, "occupancy_weight": 1.0})

# v9, the shipped default (vidar_world/assets/vidar_default.pt; docs/fidelity.md, "v9"): v8 fine-tuned 400 more
# steps of its recipe (new draws: seed 1), the supervised future drawn from all 6 of a clip (3 s, the horizon the
# env rolls out) instead of the first 3 (`make checkpoint`).
PRESETS["cpu-v9"] = dataclasses.replace(
    PRESETS["cpu-v8"], name="cpu-v9", init_from="vidar_world/assets/vidar_v8.pt", seed=1, num_train_futures=6,
    world_overrides=dict(PRESETS["cpu-v8"].world_overrides), model_overrides=dict(PRESETS["cpu-v8"].model_overrides))

# Fields that may change between a run and its resume without changing what is computed.
# precision: a resume on another machine may resolve "auto" differently; each log record names the one used.
# name: a preset's label (the v5 runs were started as cpu-v2 with overrides before cpu-fast named them).
# init_from: read at step 0 only (v4's file was renamed from vidar_default.pt to vidar_v4.pt under its fine-tunes).
_RESUME_FREE = {"name", "val_every", "ckpt_every", "log_every", "num_workers", "cache_dir", "val_clips", "precision",
                "init_from"}
# TrainConfig fields added after runs were written without them, with the value that reproduces those runs.
ADDED_TRAIN_KEYS = {"counterfactual_futures": 0.0, "new_module_lr_scale": 1.0}
# Modules (parameter name prefixes) a fine-tune may add to its init_from model, zero-initialised (ModelConfig.motion_features).
NEW_MODULES = ("motion.",)


def recorded_train_config(ckpt: dict) -> dict:
    """A checkpoint's train config as a dict, with the fields added since it was written at their old value."""
    return {**ADDED_TRAIN_KEYS, **(ckpt.get("train_config") or {})}


def get_preset(name: str) -> TrainConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown train config {name!r}; known: {sorted(PRESETS)}")
    return dataclasses.replace(PRESETS[name])


def model_config(cfg: TrainConfig):
    from vidar_world.model.config import preset

    return preset(cfg.model, **cfg.model_overrides)


def world_config(cfg: TrainConfig, mcfg=None):
    """WorldConfig for this run: the camera renders at the model's image size unless overridden."""
    from vidar_world.world.config import WorldConfig

    mcfg = mcfg or model_config(cfg)
    over = json.loads(json.dumps(cfg.world_overrides))  # deep copy
    cam = over.setdefault("camera", {})
    cam.setdefault("height", int(mcfg.image_size[0]))
    cam.setdefault("width", int(mcfg.image_size[1]))
    return from_dict(WorldConfig, over)


def build_model(mcfg):
    from vidar_world.model.vidar import ViDAR

    return ViDAR(mcfg)


# ---------------------------------------------------------------------------- data


class RandomClips(torch.utils.data.Dataset):
    """Shape-only fake clips (random images, points inside the volume), deterministic per index.

    For tests and smoke runs of the training machinery without rendering a town.
    """

    def __init__(self, num_clips: int, world_cfg, seed: int = 0, num_points: int = 512):
        self.n, self.w, self.seed, self.num_points = num_clips, world_cfg, seed, num_points

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        from vidar_world.clip import Clip
        from vidar_world.geometry import apply_action, se2_matrix

        rng = np.random.default_rng([self.seed, i])
        H, F = self.w.num_history, self.w.num_future
        h, w = self.w.camera.height, self.w.camera.width
        K = np.array([[w / 2, 0, w / 2], [0, w / 2, h / 2], [0, 0, 1]], np.float32)
        cams = []
        for yaw in np.linspace(0, 2 * np.pi, 6, endpoint=False):
            m = se2_matrix(0, 0, yaw)
            m[:3, :3] = m[:3, :3] @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # OpenCV axes
            m[2, 3] = 1.6
            cams.append(m)
        L = np.eye(4, dtype=np.float32)
        L[:3, 3] = self.w.lidar.mount
        actions = np.stack([rng.uniform([2, -0.2, -0.1], [6, 0.2, 0.1]) for _ in range(H + F - 1)]).astype(np.float32)
        poses = [np.eye(4)]
        for a in actions:
            poses.append(apply_action(poses[-1], a))

        def cloud(k):
            d = rng.normal(size=(self.num_points, 3))
            d[:, 2] = -np.abs(d[:, 2]) * 0.3
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            return (d * rng.uniform(3, 40, size=(self.num_points, 1))).astype(np.float32)[None].repeat(k, 0)

        return Clip(
            images=rng.integers(0, 255, size=(H, 6, h, w, 3), dtype=np.uint8),
            intrinsics=np.stack([K] * 6),
            cam_to_ego=np.stack(cams).astype(np.float32),
            lidar_to_ego=L,
            ego_poses=np.stack(poses),
            history_points=cloud(H),
            history_valid=np.ones((H, self.num_points), bool),
            future_points=cloud(F),
            future_valid=np.ones((F, self.num_points), bool),
            actions=actions,
            meta={"index": int(i), "fake": True},
        )


def make_dataset(spec: str, split: str, num_clips: int, world_cfg, cache_dir: str | None, seed: int = 0):
    """`spec` -> torch Dataset of Clip: "random", "synthtown" or "nuscenes:/path" (via data.sources)."""
    if spec == "random":
        return RandomClips(num_clips, world_cfg, seed={"train": 0, "val": 1, "test": 2}[split] + 1000 * seed)
    try:
        from vidar_world.data.sources import dataset_from_spec
    except ImportError:  # the source registry has not landed: SynthTown only
        if spec != "synthtown":
            raise ValueError(f"unknown data spec {spec!r} (only 'synthtown' and 'random' are available)")
        from vidar_world.data.dataset import SynthTownDataset

        return SynthTownDataset(split, num_clips, world_cfg, cache_dir=cache_dir)
    return dataset_from_spec(spec, split, num_clips, world_cfg, cache_dir)


class StepBatchSampler(torch.utils.data.Sampler):
    """Yields the index lists of steps `start .. steps-1` for one rank.

    Epoch e's order is a permutation seeded by (seed, e); rank r takes every
    world-th index of it (equal shares, the remainder dropped), so the batch of
    any step is a pure function of (seed, step, rank).
    """

    def __init__(self, n: int, batch_size: int, steps: int, start: int = 0, seed: int = 0, rank: int = 0, world: int = 1):
        self.n, self.bs, self.steps, self.start, self.seed, self.rank, self.world = n, batch_size, steps, start, seed, rank, world
        self.per_rank = n // world
        if self.per_rank < batch_size:
            raise ValueError(f"{n} clips over {world} rank(s) is fewer than one batch of {batch_size}")
        self.per_epoch = self.per_rank // batch_size

    def batch(self, step: int) -> list[int]:
        epoch, k = divmod(step, self.per_epoch)
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        mine = perm[self.rank :: self.world][: self.per_rank]
        return [int(i) for i in mine[k * self.bs : (k + 1) * self.bs]]

    def __iter__(self):
        for s in range(self.start, self.steps):
            yield self.batch(s)

    def __len__(self):
        return max(0, self.steps - self.start)


# ---------------------------------------------------------------------------- schedule


def lr_factor(step: int, cfg: TrainConfig) -> float:
    """Linear warm-up from `warmup_ratio` to 1 over `warmup_steps`, then cosine down to `min_lr_ratio` at `steps`."""
    if step < cfg.warmup_steps:
        return cfg.warmup_ratio + (1.0 - cfg.warmup_ratio) * step / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    t = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


class _LossModule(torch.nn.Module):
    """DDP hooks into forward(), so the loss call goes through one."""

    def __init__(self, model, num_train_futures: int):
        super().__init__()
        self.model, self.num_train_futures = model, num_train_futures

    def forward(self, batch, generator, log_futures=False):
        return self.model.loss(batch, num_train_futures=self.num_train_futures, generator=generator,
                               log_futures=log_futures)


def _step_seed(seed: int, step: int, rank: int) -> int:
    return int(np.random.default_rng([seed, step, rank]).integers(0, 2**62))


def param_fingerprint(model: torch.nn.Module) -> str:
    """sha256 of every parameter's bytes, in state-dict order (replica comparison)."""
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------- the run


@dataclass
class RunResult:
    step: int  # steps completed
    finished: bool  # reached cfg.steps (False: stopped by the time budget or max_steps)
    losses: list  # (step, loss) of the steps this process ran
    wall_s: float
    out: Path


def _dist_info():
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def _device(device: str | None, local: int) -> torch.device:
    """`None` -> this rank's GPU if there is one, else the CPU; `"cuda"` -> the current CUDA device."""
    if device is None:
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        torch.cuda.set_device(dev)
    return dev


def _restore(cfg: TrainConfig, ckpt_path: Path, model, opt, sched, dev, extend_schedule: bool) -> tuple[int, list]:
    """Load `ckpt_path` into model / optimizer / scheduler / RNGs after checking that it was trained
    with the same config (up to `_RESUME_FREE`). Returns `(start step, schedule_changes)`."""
    from vidar_world.checkpoints import load_checkpoint, load_state_into, set_rng_state

    ck = load_checkpoint(ckpt_path, map_location=dev)
    old = recorded_train_config(ck)
    free = _RESUME_FREE | ({"steps"} if extend_schedule and cfg.steps >= int(ck["step"]) else set())
    diff = sorted(k for k, v in to_dict(cfg).items() if k not in free and old.get(k) != v)
    if diff:
        raise ValueError(
            f"--resume: {ckpt_path} was trained with a different config in {diff}: "
            + ", ".join(f"{k}={old.get(k)!r} (now {getattr(cfg, k)!r})" for k in diff)
        )
    load_state_into(model, ck["model"], where=f"checkpoint {ckpt_path}")
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    if ck.get("rng"):
        set_rng_state(ck["rng"])
    start = int(ck["step"])
    changes = list((ck.get("extra") or {}).get("schedule_changes", []))
    if old.get("steps") != cfg.steps:
        changes.append([start, int(old.get("steps")), int(cfg.steps)])
    return start, changes


def _continue_source(path) -> Path:
    src = Path(path)
    if not (src / "last.pt").is_file():
        raise FileNotFoundError(f"--continue-from {src}: no last.pt there to continue from")
    return src


def _copy_run(src: Path, out: Path) -> None:
    """`src/last.pt` and `src/log.jsonl` into `out`, each through a temp file, the log first: a copy killed
    half-way leaves no `last.pt`, so the next call copies again."""
    from vidar_world.atomic import make_temp

    out.mkdir(parents=True, exist_ok=True)
    for name in ("log.jsonl", "last.pt"):
        if not (src / name).is_file():
            continue
        fd, tmp = make_temp(out / name)
        try:
            with os.fdopen(fd, "wb") as f, open(src / name, "rb") as g:
                shutil.copyfileobj(g, f)
                f.flush()
                os.fsync(f.fileno())  # as save_checkpoint: on disk before the name points to it
            os.replace(tmp, out / name)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _loader(cfg: TrainConfig, wcfg, start: int, rank: int, world: int, fixed_batch: bool):
    """The DataLoader of steps `start .. cfg.steps - 1` for this rank (`StepBatchSampler`)."""
    ds = make_dataset(cfg.data, "train", cfg.train_clips, wcfg, cfg.cache_dir, cfg.seed)
    if cfg.counterfactual_futures > 0:
        from vidar_world.data.counterfactual import CounterfactualClips

        ds = CounterfactualClips(ds, cfg.counterfactual_futures, cfg.seed)
    sampler = StepBatchSampler(len(ds), cfg.batch_size, cfg.steps, start, cfg.seed, rank, world)
    if fixed_batch:
        first = sampler.batch(0)
        sampler.batch = lambda s: first
    return torch.utils.data.DataLoader(
        ds, batch_sampler=sampler, collate_fn=collate, num_workers=cfg.num_workers,
        persistent_workers=False, prefetch_factor=2 if cfg.num_workers else None,
    )


def _step_batch(batch, cfg: TrainConfig, step: int, rank: int, dev):
    """The batch as step `step` trains on it: on the device, with its random history length."""
    batch = batch.to(dev)
    if cfg.min_history:
        H = int(batch.images.shape[1])
        h = int(np.random.default_rng([cfg.seed + 2, step, rank]).integers(min(cfg.min_history, H), H + 1))
        batch = batch.last_history(h)
    batch.images = batch.images.contiguous()  # collate's permute leaves them channels-last in memory
    return batch


def _optimizer_step(net, model, opt, sched, batch, gen, cfg: TrainConfig, amp_dtype, log_futures: bool, step: int,
                    ckpt_path: Path):
    """Loss, backward, clipping and one optimizer + scheduler step -> `(loss, stats, grad norm)`.
    A non-finite loss or gradient norm raises `TrainingDiverged` before the weights change."""
    with autocast(batch.images.device, amp_dtype):
        loss, stats = net(batch, gen, log_futures)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    if not (torch.isfinite(loss.detach()) and torch.isfinite(gnorm)):
        # The optimizer step would write NaNs into the weights and the next checkpoint over last.pt.
        raise TrainingDiverged(f"training diverged at step {step + 1}: loss {float(loss.detach())}, "
                               f"grad norm {float(gnorm)}; {ckpt_path} still holds the last checkpoint "
                               f"(lower lr, then --resume)")
    opt.step()
    sched.step()
    return loss, stats, gnorm


def train(
    cfg: TrainConfig,
    out,
    *,
    resume: bool = False,
    max_minutes: float | None = None,
    max_steps: int | None = None,
    device: str | None = None,
    progress: bool = True,
    fixed_batch: bool = False,
    snapshot_at: tuple = (),
    extend_schedule: bool = False,
    continue_from=None,
) -> RunResult:
    """Run (or resume) training into folder `out`: `last.pt`, `log.jsonl`, `config.json`.

    `max_minutes`: wall-time budget; on expiry the run checkpoints and returns cleanly.
    `max_steps`: stop after this global step (the schedule still spans `cfg.steps`).
    `fixed_batch`: every step trains on the first batch (overfitting test).
    `snapshot_at`: steps at which a copy `step<N>.pt` is kept (e.g. an equal-steps comparison).
    `extend_schedule`: on resume, accept another `steps` (>= the checkpoint's step) than the checkpoint's;
    the cosine is stretched or shortened from the current step on; recorded in `extra["schedule_changes"]`.
    `continue_from`: another run folder to go on from in `out`, which keeps the source as the record of the
    shorter run: where `out` has no `last.pt` yet, the source's `last.pt` and `log.jsonl` are copied there
    (atomically), then the run resumes with `extend_schedule` (a longer `steps` re-times the cosine).
    """
    from tqdm import tqdm

    from vidar_world.checkpoints import save_checkpoint

    # ---- setup: ranks, device, model, optimizer, schedule
    t_start = time.time()
    out = Path(out)
    rank, world, local = _dist_info()
    ddp = world > 1
    if ddp:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if torch.cuda.is_available() and device != "cpu" else "gloo")
    dev = _device(device, local)
    mcfg = model_config(cfg)
    wcfg = world_config(cfg, mcfg)
    torch.manual_seed(cfg.seed)  # identical initial weights on every rank (DDP also broadcasts rank 0's)
    model = build_model(mcfg).to(dev)
    params = model.parameters()  # one group: the layout every run before new_module_lr_scale resumes into
    if cfg.new_module_lr_scale != 1.0:
        new = [p for n, p in model.named_parameters() if n.startswith(NEW_MODULES)]
        rest = [p for n, p in model.named_parameters() if not n.startswith(NEW_MODULES)]
        params = [{"params": rest}] + ([{"params": new, "lr": cfg.lr * cfg.new_module_lr_scale}] if new else [])
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, cfg))

    # ---- resume, or refuse to start over a run that is already there
    start, schedule_changes = 0, []
    ckpt_path = out / "last.pt"
    if continue_from is not None:
        resume = extend_schedule = True
        src = _continue_source(continue_from)  # on every rank, before rank 0 copies and the others wait for it
        if ckpt_path.is_file():
            if rank == 0:
                print(f"--continue-from: {out} already holds its own run (last.pt): resuming that, not {src}",
                      file=sys.stderr)
        elif rank == 0:
            _copy_run(src, out)
        if ddp:
            dist.barrier()
    if resume and ckpt_path.is_file():
        start, schedule_changes = _restore(cfg, ckpt_path, model, opt, sched, dev, extend_schedule)
    elif resume and rank == 0:
        print(f"--resume: no checkpoint at {ckpt_path}, starting from step 0", file=sys.stderr)
    if start == 0 and cfg.init_from:
        from vidar_world.checkpoints import load_checkpoint, load_state_into

        load_state_into(model, load_checkpoint(cfg.init_from, map_location=dev)["model"],
                        where=f"TrainConfig.init_from {cfg.init_from}", new_modules=NEW_MODULES)
    if not resume and rank == 0 and (ckpt_path.exists() or (out / "log.jsonl").exists()):
        # Starting over would empty log.jsonl now and overwrite last.pt at the first checkpoint.
        raise FileExistsError(f"{out} already holds a run (last.pt / log.jsonl): add --resume to continue it, "
                              f"or pass another --out (or move {out} aside) to start a new one")
    amp_dtype = resolve_precision(cfg.precision, dev)
    net = _LossModule(model, cfg.num_train_futures)
    if ddp:
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[dev.index] if dev.type == "cuda" else None)

    # ---- data and the run folder
    loader = _loader(cfg, wcfg, start, rank, world, fixed_batch)
    val_batches = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({"train": to_dict(cfg), "model": to_dict(mcfg), "world": to_dict(wcfg)}, indent=2))
        _truncate_log(out / "log.jsonl", start)

    def save(step):
        if rank == 0:
            save_checkpoint(ckpt_path, model=model, model_config=mcfg, step=step, optimizer=opt, scheduler=sched,
                            train_config=cfg, extra={"wall_s": time.time() - t_start,
                                                     "schedule_changes": schedule_changes})

    # ---- the loop: step, log, validate, checkpoint
    deadline = t_start + 60.0 * max_minutes if max_minutes is not None else None
    stop_at = min(cfg.steps, max_steps) if max_steps else cfg.steps
    losses, step, t_last = [], start, time.time()
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress or rank != 0, desc=f"train {cfg.name}",
               unit="step", dynamic_ncols=True, file=sys.stderr)
    log = open(out / "log.jsonl", "a") if rank == 0 else None
    try:
        model.train()
        for batch in loader:
            if step >= stop_at:
                break
            torch.manual_seed(_step_seed(cfg.seed, step, rank))  # dropout etc.: a function of the step
            gen = torch.Generator().manual_seed(_step_seed(cfg.seed + 1, step, rank))
            batch = _step_batch(batch, cfg, step, rank, dev)
            logging = (step + 1) % cfg.log_every == 0 or step == 0  # the record written after this step
            loss, stats, gnorm = _optimizer_step(net, model, opt, sched, batch, gen, cfg, amp_dtype, logging, step,
                                                 ckpt_path)
            step += 1
            lval = float(loss.detach())
            if ddp:  # log the mean over ranks
                t = torch.tensor([lval], device=dev)
                torch.distributed.all_reduce(t)
                lval = float(t) / world
            losses.append((step, lval))
            now = time.time()
            dt, t_last = now - t_last, now
            bar.update(1)
            bar.set_postfix(loss=f"{lval:.3f}", s_step=f"{dt:.2f}")
            if log and (step % cfg.log_every == 0 or step == 1):
                rec = {"step": step, "loss": lval, "lr": sched.get_last_lr()[0], "grad_norm": float(gnorm),
                       "sec_per_step": dt, "elapsed_s": now - t_start, "precision": precision_name(amp_dtype)}
                rec.update({k: float(v) for k, v in (stats or {}).items()})
                log.write(json.dumps(rec) + "\n")
                log.flush()
            if cfg.val_every and step % cfg.val_every == 0:
                if rank == 0:
                    if val_batches is None:
                        val_batches = _val_batches(cfg, wcfg)
                    res = validate(model, val_batches, mcfg.grid)
                    model.train()
                    log.write(json.dumps({"step": step, "val": res, "elapsed_s": time.time() - t_start}) + "\n")
                    log.flush()
                    bar.write(f"step {step}: val CD per horizon {['%.2f' % v for v in res['cd']]} mean {res['cd_mean']:.3f}")
                if ddp:
                    torch.distributed.barrier()
            out_of_time = deadline is not None and time.time() > deadline
            if ddp:  # all ranks stop together
                f = torch.tensor([float(out_of_time)], device=dev)
                torch.distributed.all_reduce(f, op=torch.distributed.ReduceOp.MAX)
                out_of_time = bool(f.item())
            if step % cfg.ckpt_every == 0 or step >= stop_at or out_of_time or step in snapshot_at:
                save(step)
            if step in snapshot_at and rank == 0:
                shutil.copyfile(ckpt_path, out / f"step{step}.pt")
            if out_of_time:
                if rank == 0:
                    bar.write(f"time budget of {max_minutes} min reached at step {step}/{cfg.steps}; "
                              f"checkpoint {ckpt_path}; continue with --resume")
                break
        if step >= stop_at:
            save(step)
        if ddp:
            (out / f"replica_rank{rank}.json").write_text(json.dumps({"step": step, "sha256": param_fingerprint(model)}))
            torch.distributed.barrier()
    finally:
        bar.close()
        if log:
            log.close()
    return RunResult(step=step, finished=step >= cfg.steps, losses=losses, wall_s=time.time() - t_start, out=out)


class TrainingDiverged(FloatingPointError):
    """Non-finite loss or gradient norm: training stopped without stepping or saving."""


def _truncate_log(path: Path, start: int) -> None:
    """On resume, drop log lines of steps after the checkpoint (they will be recomputed).

    A torn last line (a kill during a write) is dropped with a note; a bad line elsewhere is an
    error that names the file and the line."""
    if not path.is_file():
        return
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    keep = []
    for i, ln in enumerate(lines):
        try:
            rec = json.loads(ln)
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                print(f"note: {path}: dropped a torn last line (a write was interrupted)", file=sys.stderr)
                break
            raise ValueError(f"{path}: line {i + 1} is not JSON ({e.msg}); fix or remove it to resume") from None
        if rec.get("step", 0) <= start:
            keep.append(ln)
    path.write_text("".join(ln + "\n" for ln in keep))


def _val_batches(cfg: TrainConfig, wcfg, batch_size: int = 4):
    ds = make_dataset(cfg.data, "val", cfg.val_clips, wcfg, cfg.cache_dir, cfg.seed)
    clips = [ds[i] for i in range(len(ds))]
    return [collate(clips[i : i + batch_size]) for i in range(0, len(clips), batch_size)]


@torch.no_grad()
def validate(model, batches, grid) -> dict:
    """Mean Chamfer distance per future horizon on logged actions, `{"cd": [F], "cd_mean": float}`."""
    from vidar_world.forecast import forecast_batch
    from vidar_world.metrics import chamfer_distance

    model.eval()
    per = None
    for b in batches:
        b = b.to(next(model.parameters()).device)
        preds = forecast_batch(model, b, b.future_actions, b.future_points, b.future_valid)
        F = b.future_actions.shape[1]
        per = per or [[] for _ in range(F)]
        for i in range(b.batch_size):
            for t in range(F):
                gt = b.future_points[i, t][b.future_valid[i, t]].cpu().numpy()
                per[t].append(chamfer_distance(preds["points"][i][t], gt, grid))
    cd = [float(np.nanmean(v)) if v else float("nan") for v in per]
    return {"cd": cd, "cd_mean": float(np.nanmean(cd))}


# ---------------------------------------------------------------------------- CLI


def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(cfg: TrainConfig, pairs: list[str]) -> TrainConfig:
    """`["steps=2000", "model_overrides={\\"loss\\": \\"dvr\\"}"]` -> a new TrainConfig (unknown keys -> ValueError)."""
    d = to_dict(cfg)
    for p in pairs:
        if "=" not in p:
            raise ValueError(f"--set expects KEY=VALUE, got {p!r}")
        k, v = p.split("=", 1)
        if k.strip() not in d:
            raise ValueError(f"--set {k.strip()}: not a TrainConfig field; known: {', '.join(sorted(d))}")
        d[k.strip()] = _parse_value(v)
    return from_dict(TrainConfig, d)


def add_arguments(parser) -> None:
    parser.add_argument("--config", default="cpu", help=f"preset: {', '.join(PRESETS)} (default cpu)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="override TrainConfig fields, values as JSON (e.g. steps=2000 batch_size=4)")
    parser.add_argument("--data", default=None, help="data source: synthtown (default), nuscenes:/path, random")
    parser.add_argument("--out", default=None, help="run folder (default runs/<config name>)")
    parser.add_argument("--resume", action="store_true", help="continue from <out>/last.pt if it exists")
    parser.add_argument("--max-minutes", type=float, default=None, help="wall-time budget: checkpoint and exit cleanly")
    parser.add_argument("--max-steps", type=int, default=None, help="stop after this step (schedule unchanged)")
    parser.add_argument("--snapshot-at", type=int, nargs="*", default=[], help="keep a copy step<N>.pt at these steps")
    parser.add_argument("--extend-schedule", action="store_true",
                        help="with --resume: accept another steps (>= the step reached) than the checkpoint's; re-times the cosine")
    parser.add_argument("--continue-from", default=None, metavar="DIR",
                        help="go on from the run in DIR in --out (DIR is left as it was): copies its last.pt and "
                             "log.jsonl where --out has no last.pt yet, then resumes with --extend-schedule")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    parser.add_argument("--device", default=None, help="cpu or cuda[:i] (default: cuda:LOCAL_RANK if available)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--print-config", action="store_true", help="print the resolved configs as JSON and exit")


def run(args) -> int:
    if args.max_steps is not None and args.max_steps < 1:
        raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
    cfg = get_preset(args.config)
    if args.data:
        cfg = dataclasses.replace(cfg, data=args.data)
    cfg = apply_overrides(cfg, args.set)
    if args.print_config:
        mcfg = model_config(cfg)
        print(json.dumps({"train": to_dict(cfg), "model": to_dict(mcfg), "world": to_dict(world_config(cfg, mcfg))}, indent=2))
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out or f"runs/{cfg.name}")
    if args.continue_from:
        try:
            _continue_source(args.continue_from)
        except FileNotFoundError as e:  # only this one: other missing files keep their traceback
            print(f"vidar-world train: {e}", file=sys.stderr)
            return 1
    try:
        res = train(cfg, out, resume=args.resume, max_minutes=args.max_minutes, max_steps=args.max_steps,
                    device=args.device, progress=not args.no_progress, snapshot_at=tuple(args.snapshot_at),
                    extend_schedule=args.extend_schedule, continue_from=args.continue_from)
    except (TrainingDiverged, FileExistsError) as e:
        print(f"vidar-world train: {e}", file=sys.stderr)
        return 1
    if int(os.environ.get("RANK", "0")) == 0:
        state = "finished" if res.finished else "stopped (resume with --resume)"
        last = f", last loss {res.losses[-1][1]:.4f}" if res.losses else ""
        print(f"{state} at step {res.step}/{cfg.steps} in {res.wall_s / 60:.1f} min{last}; checkpoint {out / 'last.pt'}")
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        torch.distributed.destroy_process_group()
    return 0

"""Benchmark of the ViDAR model on this CPU: parameters, FLOPs, times, peak memory.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_model.py --baseline   # "cpu" preset, 1 thread, A/B table
    .venv/bin/python benchmarks/bench_model.py --threads 2 --config tiny

`--baseline` times the training step three ways side by side in one run: the baseline
(plain PyTorch ops: `grid_sample` deformable attention and sparse-matrix latent rendering,
float32, every future rolled out and scored each step, as the v1 code did), the fused CPU
kernels in float32, and the fused kernels with the run-time precision (`--precision`,
default auto: bf16 on AMX / AVX512-BF16 CPUs), and prints the speed-up over the baseline.

Every phase runs in its own subprocess so that its peak resident memory (ru_maxrss from
os.wait4) is its own. FLOPs are counted with the formulas of torch.utils.flop_counter (FlopCounterMode's
registry), which cover matmuls and convolutions only (grid_sample, sparse reads and elementwise ops are
not counted), so "achieved FLOP/s" is a lower bound on the work done. The matmul FLOP/s of
this CPU (float32 GEMM at the same thread count) is the reference limit.
Timings are wall-clock and CPU (process) time, best of `--repeats`; on a shared machine the
CPU time is the steadier figure.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def flop_counter():
    """A TorchDispatchMode counting FLOPs with FlopCounterMode's formulas (torch.utils.flop_counter).

    FlopCounterMode itself trips over modules run under no_grad inside a grad-enabled step
    (its module tracker asserts), so the same registry is applied by a plain dispatch mode.
    Sparse products (latent rendering's fixed bilinear reads) are not counted."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import flop_registry

    class Count(TorchDispatchMode):
        total = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            out = func(*args, **kwargs)
            f = flop_registry.get(func._overloadpacket)
            if f is not None and not any(getattr(a, "layout", None) not in (None, torch.strided) for a in args):
                self.total += f(*args, **kwargs, out_val=out)
            return out

    import torch

    return Count()


def _setup(threads: int):
    import torch

    torch.set_num_threads(threads)
    return torch


def _timeit(fn, repeats):
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": min(wall), "cpu_s": min(cpu), "wall_mean_s": sum(wall) / len(wall), "cpu_mean_s": sum(cpu) / len(cpu)}


def phase(name: str, args) -> dict:
    torch = _setup(args.threads)
    from vidar_world.model import ViDAR
    from vidar_world.model.synthetic import synthetic_batch

    if name in ("matmul", "matmul_bf16"):
        n = 1024
        dt = torch.bfloat16 if name == "matmul_bf16" else torch.float32
        a, b = torch.randn(n, n, dtype=dt), torch.randn(n, n, dtype=dt)
        r = _timeit(lambda: a @ b, 20)
        from vidar_world.precision import cpu_has_fast_bf16

        return {"flops_per_s": 2 * n ** 3 / r["cpu_s"], **({"native": cpu_has_fast_bf16()} if name == "matmul_bf16" else {})}
    torch.manual_seed(0)
    cfg = model_config(args)
    model = ViDAR(cfg)
    if name == "params":
        return {"params": sum(p.numel() for p in model.parameters())}
    if name.startswith("train"):
        from vidar_world.precision import autocast, resolve_precision

        # train: fused kernels, --precision; train_fp32: fused, float32; train_baseline: run with
        # VIDAR_FUSED=0 (plain PyTorch ops), float32, every future rolled out and scored (v1's work per step)
        dt = resolve_precision(args.precision, "cpu") if name == "train" else None
        all_futures = name == "train_baseline"
        batch = synthetic_batch(cfg, args.train_batch, num_future=3, num_points=max(cfg.rays_per_future * 2, 8192))
        opt = torch.optim.AdamW(model.parameters(), 1e-4)
        gen = torch.Generator().manual_seed(0)

        def step():
            with autocast("cpu", dt):
                loss, _ = model.loss(batch, 3, gen, log_futures=all_futures)
            opt.zero_grad()
            loss.backward()
            opt.step()

        r = _timeit(step, args.repeats * 3)
        # The supervised future (1..3) changes the cost of a step: report the mean, not the best.
        r["wall_s"], r["cpu_s"] = r["wall_mean_s"], r["cpu_mean_s"]
        with flop_counter() as fc:
            g2 = torch.Generator().manual_seed(seed_for(torch, 2))  # future 2 = the mean cost of 1..3
            model.loss(batch, 3, g2, log_futures=all_futures)[0].backward()
        r["flops"] = fc.total
        return r
    B = args.large_batch if name.endswith("_large") else 1
    batch = synthetic_batch(cfg, B, num_future=1, num_points=16)
    model.eval()
    with torch.no_grad():
        if name.startswith("encode"):
            fn = lambda: model.encode_batch(batch)
            reps = args.repeats if B == 1 else 1
        elif name.startswith("step"):
            state = model.encode_batch(batch)
            fn = lambda: model.occupancy(model.step(state, batch.future_actions[:, 0]))
            reps = args.repeats if B == 1 else max(1, args.repeats // 2)
        elif name.startswith("readout"):
            state = model.encode_batch(batch)
            logits = model.occupancy(state)
            dirs = torch.nn.functional.normalize(torch.randn(args.rays, 3), dim=-1)
            fn = lambda: model.read_out(logits, dirs)
            reps = args.repeats if B == 1 else 1
        else:
            raise ValueError(name)
        r = _timeit(fn, reps)
        with flop_counter() as fc:
            fn()
        r["flops"] = fc.total
    return r


def model_config(args):
    """The preset of `--config`, with `--bev-size` cells per side over the same volume if given."""
    import dataclasses

    from vidar_world.model import preset

    cfg = preset(args.config)
    return dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, bev_size=args.bev_size)) if args.bev_size else cfg


def seed_for(torch, s, T=3):
    for seed in range(100):
        if int(torch.randint(T, (1,), generator=torch.Generator().manual_seed(seed))) + 1 == s:
            return seed
    raise RuntimeError


def run_phase(name, argv) -> dict:
    """Run one phase in a child process; attach its peak RSS."""
    env = dict(os.environ, OMP_NUM_THREADS=str(_threads(argv)))
    if name.endswith("_baseline"):
        env["VIDAR_FUSED"] = "0"
    p = subprocess.Popen([sys.executable, __file__, "--phase", name, *argv], stdout=subprocess.PIPE, env=env)
    out = p.stdout.read()
    _, status, usage = os.wait4(p.pid, 0)
    if status != 0:
        raise RuntimeError(f"phase {name} failed with status {status}")
    r = json.loads(out.decode().strip().splitlines()[-1])
    r["peak_rss_mb"] = usage.ru_maxrss / 1024.0  # Linux: KiB
    return r


def _threads(argv):
    return argv[argv.index("--threads") + 1] if "--threads" in argv else "1"


def markdown(res: dict, rows) -> list[str]:
    """The Markdown table of the timed phases `rows` [(key, label)] (docs/performance.md holds it, generated
    from the `--json` file: tests/test_docs.py). FLOP/s per CPU second, against the measured matmul peaks."""
    fp32, bf16 = res["matmul"]["flops_per_s"], res["matmul_bf16"]["flops_per_s"]
    # without AMX / AVX512-BF16, bf16 matmuls are emulated: no peak to compare with (files before 2026-12-17: by speed)
    native_bf16 = res["matmul_bf16"].get("native", bf16 > fp32)
    out = [f"| phase | cpu s | GFLOP | GFLOP/s | of fp32 peak ({fp32 / 1e9:.0f}) | of bf16 peak "
           f"({f'{bf16 / 1e9:.0f}' if native_bf16 else f'none: emulated, {bf16 / 1e9:.1f}'}) |",
           "|---|---:|---:|---:|---:|---:|"]
    for key, label in rows:
        r = res[key]
        gf = r.get("flops", 0) / 1e9
        rate = gf / r["cpu_s"] if r["cpu_s"] > 0 else 0.0
        of_bf16 = f"{rate * 1e9 / bf16:.1%}" if native_bf16 else "-"
        cells = f"{gf:.2f} | {rate:.1f} | {rate * 1e9 / fp32:.1%} | {of_bf16}" if gf > 0 else "- | - | - | -"
        out.append(f"| {label} | {r['cpu_s']:.3f} | {cells} |")
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="cpu", help="ModelConfig preset: tiny | cpu | gpu")
    ap.add_argument("--bev-size", type=int, default=None,
                    help="BEV cells per side over the preset's volume (e.g. 128: the cost of a finer grid)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--train-batch", type=int, default=2, help="the shipped recipe trains at batch 2")
    ap.add_argument("--large-batch", type=int, default=64)
    ap.add_argument("--rays", type=int, default=16384, help="rays for the read-out (the env's LiDAR rig)")
    ap.add_argument("--skip-large", action="store_true", help="skip the batch-64 phases")
    ap.add_argument("--baseline", action="store_true", help="also time the training step in the baseline and fused-fp32 paths")
    ap.add_argument("--precision", default="auto", help="auto | fp32 | bf16 for the training step (default auto)")
    ap.add_argument("--json", default=None, help="also write the phases to this JSON file (docs/results/bench_model.json)")
    ap.add_argument("--phase", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.phase:
        print(json.dumps(phase(args.phase, args)))
        return
    argv = [a for a in sys.argv[1:]]
    names = ["matmul", "matmul_bf16", "params", "train", "encode", "step", "readout"]
    if args.baseline:
        names[3:3] = ["train_baseline", "train_fp32"]
    if not args.skip_large:
        names += ["encode_large", "step_large", "readout_large"]
    res = {n: run_phase(n, argv) for n in names}
    peak = res["matmul"]["flops_per_s"]
    B = args.large_batch
    grid = model_config(args).grid
    print(f"ViDAR benchmark: config={args.config}, BEV {grid.bev_size}^2 cells of {grid.cell_xy:.2f} m, "
          f"threads={args.threads}, {os.cpu_count()} CPUs visible")
    from vidar_world.precision import precision_name, resolve_precision

    bf16_peak = res["matmul_bf16"]["flops_per_s"]
    print(f"measured matmul (1024^3, per CPU second): float32 {peak / 1e9:.1f} GFLOP/s (the 'of peak' reference), "
          f"bf16 {bf16_peak / 1e9:.1f} GFLOP/s")
    print(f"training precision: {args.precision} -> {precision_name(resolve_precision(args.precision, 'cpu'))}")
    print(f"parameters: {res['params']['params']:,}")
    print()
    hdr = f"{'phase':<36}{'wall s':>9}{'cpu s':>9}{'GFLOP':>9}{'GFLOP/s':>9}{'of peak':>9}{'peak RSS MB':>13}"
    print(hdr)
    print("-" * len(hdr))
    prec = precision_name(resolve_precision(args.precision, "cpu"))
    rows = [("train", f"train step, fused, {prec} (batch {args.train_batch})"), ("encode", "encode (batch 1)"),
            ("step", "decoder step + head (batch 1)"), ("readout", f"read_out (batch 1, {args.rays} rays)")]
    if args.baseline:
        rows[0:0] = [("train_baseline", f"train step, baseline (batch {args.train_batch})"),
                     ("train_fp32", f"train step, fused, fp32 (batch {args.train_batch})")]
    if not args.skip_large:
        rows += [("encode_large", f"encode (batch {B})"), ("step_large", f"decoder step + head (batch {B})"),
                 ("readout_large", f"read_out (batch {B}, {args.rays} rays)")]
    for key, label in rows:
        r = res[key]
        gf = r.get("flops", 0) / 1e9
        rate = gf / r["cpu_s"] if r["cpu_s"] > 0 else 0
        print(f"{label:<36}{r['wall_s']:>9.3f}{r['cpu_s']:>9.3f}{gf:>9.2f}{rate:>9.2f}{rate * 1e9 / peak:>8.1%}"
              f"{r['peak_rss_mb']:>13.0f}")
    print()
    print("\n".join(markdown(res, rows)))
    print()
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from vidar_world.precision import cpu_description

        Path(args.json).write_text(json.dumps({"cpu": cpu_description(), "command": "bench_model.py " + " ".join(argv), "rows": rows, "phases": res},
                                              indent=2))
    if args.baseline:
        base = res["train_baseline"]["cpu_s"]
        print(f"training step speed-up over the baseline (CPU time): fused fp32 {base / res['train_fp32']['cpu_s']:.2f}x, "
              f"fused {prec} {base / res['train']['cpu_s']:.2f}x; fused {prec} at "
              f"{res['train']['flops'] / res['train']['cpu_s'] / (bf16_peak if prec == 'bf16' else peak):.1%} of the {prec} matmul peak")
    print("GFLOP: matmul/conv FLOPs counted with FlopCounterMode's formulas (training step: forward + backward with future 2")
    print("supervised, the mean of 1..3). GFLOP/s = GFLOP / cpu s; 'of peak' = that / the measured matmul FLOP/s")
    print("(both per CPU second, so other processes on a shared machine do not distort the ratio).")
    if not args.skip_large:
        cpu = res['step_large']['cpu_s'] + res['readout_large']['cpu_s']
        print(f"imagined env steps per CPU second at batch {B} (decoder step + head + read_out): {B / cpu:.1f}")


if __name__ == "__main__":
    main()

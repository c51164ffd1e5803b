"""The return decision's offset, tuned on validation clips: simulator CD per offset of the null logit.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/tune_readout.py --clips 16 \
        --offsets -2 -1.5 -1 -0.75 -0.5 -0.25 0 0.5 1

A model with a learned null logit returns a ray iff its peak logit beats `null + readout_null_offset`
(`ViDAR.readout_threshold`). The offset is a choice of the read-out, not of the weights, so it is
tuned after training: for each offset this scores what `ViDAR-Imagine-v0` returns
(`evaluate.evaluate_simulator`, logged actions, 1 s of history) on validation clips (val towns,
never used by the test tables), prints a Markdown table and the best offset overall and per horizon
(`ModelConfig.readout_null_offset` takes one per future step). Ship the chosen value with
`python -m vidar_world.checkpoints export SRC DST --readout readout_null_offset=X` (or `=[X1, X2, ...]`).
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="default: the shipped vidar_world/assets/vidar_default.pt")
    ap.add_argument("--clips", type=int, default=16, help="validation clips")
    ap.add_argument("--offsets", type=float, nargs="+", default=[-1.0, -0.5, 0.0, 0.5, 1.0])
    ap.add_argument("--cache-dir", default="cache/synthtown")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from vidar_world.checkpoints import DEFAULT_CHECKPOINT, load_model
    from vidar_world.evaluate import _world_of_checkpoint, evaluate_simulator
    from vidar_world.train import make_dataset

    path = args.checkpoint or DEFAULT_CHECKPOINT
    model = load_model(path)
    if not model.config.null_logit:
        ap.error(f"{path}: the model has no null logit, so there is no return offset to tune")
    wcfg = dataclasses.replace(_world_of_checkpoint(path, model), num_history=2)
    ds = make_dataset("synthtown", "val", args.clips, wcfg, args.cache_dir)
    clips = [ds[i] for i in range(len(ds))]
    print(f"checkpoint {path}; {len(clips)} validation clips, 1 s of history, logged actions; "
          f"simulator CD (m^2) per horizon, return precision / recall per rig ray\n")
    print("| offset | " + " | ".join(f"{0.5 * (t + 1):g} s" for t in range(clips[0].num_future)) + " | mean | precision / recall |")
    print("|---:|" + "---:|" * clips[0].num_future + "---:|---|")
    cds = []
    for off in args.offsets:
        model.config.readout_null_offset = float(off)
        r = evaluate_simulator(model, clips, wcfg, model.config.grid, ("logged",), batch_size=4)["ViDAR, logged"]
        cds.append(r["cd"])
        cells = " | ".join(f"{v:.3f}" for v in r["cd"])
        print(f"| {off:+.2f} | {cells} | {np.nanmean(r['cd']):.3f} | {r['precision_all']:.3f} / {r['recall_all']:.3f} |",
              flush=True)
    best, per_step = best_offsets(args.offsets, np.array(cds))
    print(f"\none offset for every horizon: {best:+.2f}; one per horizon (each horizon's lowest CD): "
          f"{', '.join(f'{o:+.2f}' for o in per_step)}")
    print(f"ship the per-horizon ones with: python -m vidar_world.checkpoints export SRC DST --readout "
          f"'readout_null_offset=[{', '.join(f'{o:g}' for o in per_step)}]'")
    return 0


def best_offsets(offsets, cd) -> tuple[float, list[float]]:
    """`cd [offsets, horizons]` -> (the offset of the lowest mean CD, the offset of the lowest CD per horizon)."""
    cd = np.asarray(cd, dtype=np.float64)
    return float(offsets[int(np.nanargmin(np.nanmean(cd, 1)))]), [float(offsets[i]) for i in np.nanargmin(cd, 0)]


if __name__ == "__main__":
    raise SystemExit(main())

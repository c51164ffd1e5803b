"""Training curves of several runs on one plot, and a table of their final losses.

    .venv/bin/python benchmarks/plot_runs.py runs/ab/a_v1 runs/ab/a_v1_fp32 --out docs/bf16_vs_fp32.png

Reads each run's `log.jsonl` (one record every `log_every` steps), plots the loss against
the step (raw and a moving mean over `--smooth` records) and prints, per run, the mean
loss over the last `--tail` records with its standard error, so "within noise" is a number.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def read_log(run: Path) -> tuple[np.ndarray, np.ndarray]:
    steps, losses = [], []
    for ln in (run / "log.jsonl").read_text().splitlines():
        try:
            rec = json.loads(ln)
        except json.JSONDecodeError:
            continue  # a torn last line
        if "loss" in rec:
            steps.append(rec["step"])
            losses.append(rec["loss"])
    return np.asarray(steps), np.asarray(losses)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--labels", nargs="*", default=None)
    ap.add_argument("--tail", type=int, default=10, help="records averaged for the final loss")
    ap.add_argument("--smooth", type=int, default=5)
    ap.add_argument("--out", default=None, help="PNG path")
    args = ap.parse_args()
    labels = args.labels or [Path(r).name for r in args.runs]
    print("| run | steps | final loss (mean of last records) | std. error |")
    print("|---|---:|---:|---:|")
    curves = []
    for run, label in zip(args.runs, labels):
        s, l = read_log(Path(run))
        tail = l[-args.tail:]
        print(f"| {label} | {int(s[-1])} | {tail.mean():.4f} | {tail.std(ddof=1) / np.sqrt(len(tail)):.4f} |")
        curves.append((label, s, l))
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for label, s, l in curves:
            k = max(1, args.smooth)
            sm = np.convolve(l, np.ones(k) / k, mode="valid")
            line, = ax.plot(s[k - 1:], sm, label=f"{label} (mean of {k})")
            ax.plot(s, l, color=line.get_color(), alpha=0.25, lw=0.8)
        ax.set_xlabel("step")
        ax.set_ylabel("training loss (ray CE)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

#!/bin/bash
# docs/fidelity.md "Fine-tuning v4": matched fine-tunes of v4 (400 steps, same data / seeds / schedule): without and with the current-frame loss.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
V=.venv/bin/vidar-world
BASE='"null_logit": true, "ray_sampling": "voxel", "decoder_residual": true, "readout_window": 2, "readout_null_offset": -0.5'
COMMON="steps=400 warmup_steps=20 lr=6e-5 init_from=vidar_world/assets/vidar_v4.pt"
$V train --config cpu-v2 --set $COMMON "model_overrides={$BASE}" --out runs/ft/a_plain --threads 1 --no-progress
$V train --config cpu-v2 --set $COMMON "model_overrides={$BASE, \"current_frame_weight\": 1.0}" --out runs/ft/b_current --threads 1 --no-progress
mkdir -p runs/ft/v4 && cp vidar_world/assets/vidar_v4.pt runs/ft/v4/last.pt
.venv/bin/python benchmarks/ablate_recipe.py runs/ft/v4 runs/ft/a_plain runs/ft/b_current --clips 16 --windows 2 --out docs/results/finetune_current_frame.md
echo FT DONE

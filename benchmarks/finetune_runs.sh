#!/bin/bash
# docs/fidelity.md "Fine-tuning v4": matched fine-tunes of v4 (400 steps, same data / seeds / schedule): without and with the current-frame loss.
source "$(dirname "$0")/finetune_common.sh"
$V train --config cpu-v2 --set $COMMON "model_overrides={$BASE}" --out runs/ft/a_plain --threads 1 --no-progress
$V train --config cpu-v2 --set $COMMON "model_overrides={$BASE, \"current_frame_weight\": 1.0}" --out runs/ft/b_current --threads 1 --no-progress
mkdir -p runs/ft/v4 && cp $V4 runs/ft/v4/last.pt
$PY benchmarks/ablate_recipe.py runs/ft/v4 runs/ft/a_plain runs/ft/b_current --clips 16 --windows 2 --out docs/results/finetune_current_frame.md
echo FT DONE

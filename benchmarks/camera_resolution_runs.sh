#!/bin/bash
# docs/fidelity.md "Camera resolution": is the far band (true returns beyond 40 m) what 64 x 112 cameras can place?
# A fine-tune of v4 matched to runs/ft/a_plain (benchmarks/finetune_runs.sh: 400 steps, same data / seeds /
# schedule / cube rays) on cameras of twice the resolution, 128 x 224 (the backbone is convolutional and the
# encoder samples image features at projected points, so v4's weights load unchanged), scored by range on the
# validation clips beside a_plain, then on the test towns. The 128 x 224 clips are rendered on the fly into their
# own cache folder. Resumes after a kill.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
V=.venv/bin/vidar-world
COMMON="steps=400 warmup_steps=20 lr=6e-5 init_from=vidar_world/assets/vidar_default.pt"
BASE='"null_logit": true, "ray_sampling": "voxel", "decoder_residual": true, "readout_window": 2, "readout_null_offset": -0.5'
[ -f runs/ft/a_plain/last.pt ] || bash benchmarks/finetune_runs.sh
$V train --config cpu-v2 --set $COMMON "model_overrides={$BASE, \"image_size\": [128, 224]}" \
    --out runs/ft/g_cam128 --threads 1 --resume --no-progress
.venv/bin/python benchmarks/cd_by_range.py --split val --clips 16 --histories 2 --horizons 0.5 1 3 \
    --model voxel=runs/ft/a_plain/last.pt cam128=runs/ft/g_cam128/last.pt --out docs/results/camera_resolution_val.md
$V evaluate --checkpoint runs/ft/g_cam128/last.pt --num-clips 16 --histories 2 6 --threads 1 --out out/eval-ft-cam128
cp out/eval-ft-cam128/results.json docs/results/eval_ft_cam128.json
echo CAM DONE

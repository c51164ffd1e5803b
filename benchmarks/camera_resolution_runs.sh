#!/bin/bash
# docs/fidelity.md "Camera resolution": is the far band (true returns beyond 40 m) what 64 x 112 cameras can place?
#   bash benchmarks/camera_resolution_runs.sh          a fine-tune of v4 matched to runs/ft/a_plain
#       (benchmarks/finetune_runs.sh: 400 steps, same data / seeds / schedule / cube rays) on cameras of twice the
#       resolution, 128 x 224 (the backbone is convolutional and the encoder samples image features at projected
#       points, so v4's weights load unchanged), scored by range on the validation clips beside a_plain, then on
#       the test towns.
#   bash benchmarks/camera_resolution_runs.sh longer   that run continued to 800 steps (the cosine re-timed
#       from step 400: --continue-from; two DataLoader workers, since rendering 128 x 224 clips is the step's
#       bottleneck), scored the same way.
# The 128 x 224 clips are rendered on the fly into their own cache folder. Every run resumes after a kill.
set -e
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
V=.venv/bin/vidar-world
COMMON="steps=400 warmup_steps=20 lr=6e-5 init_from=vidar_world/assets/vidar_v4.pt"
BASE='"null_logit": true, "ray_sampling": "voxel", "decoder_residual": true, "readout_window": 2, "readout_null_offset": -0.5'
CAM="model_overrides={$BASE, \"image_size\": [128, 224]}"
if [ "$1" == "longer" ]; then
    $V train --config cpu-v2 --set $COMMON "$CAM" steps=800 num_workers=2 --continue-from runs/ft/g_cam128 \
        --out runs/ft/g_cam128_800 --threads 1 --no-progress
    run=runs/ft/g_cam128_800 name=cam128_800
    models="cam128=runs/ft/g_cam128/last.pt cam128_800=$run/last.pt"
else
    [ -f runs/ft/a_plain/last.pt ] || bash benchmarks/finetune_runs.sh
    $V train --config cpu-v2 --set $COMMON "$CAM" --out runs/ft/g_cam128 --threads 1 --resume --no-progress
    run=runs/ft/g_cam128 name=cam128
    models="voxel=runs/ft/a_plain/last.pt cam128=$run/last.pt"
fi
.venv/bin/python benchmarks/cd_by_range.py --split val --clips 16 --histories 2 --horizons 0.5 1 3 \
    --model $models --out docs/results/camera_resolution_val${1:+_$1}.md
$V evaluate --checkpoint $run/last.pt --num-clips 16 --histories 2 6 --threads 1 --out out/eval-ft-$name
cp out/eval-ft-$name/results.json docs/results/eval_ft_$name.json
echo CAM DONE

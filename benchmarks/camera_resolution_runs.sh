#!/bin/bash
# docs/fidelity.md "v6: cameras of twice the resolution": is the far band (true returns beyond 40 m) what 64 x 112
# cameras can place?
#   bash benchmarks/camera_resolution_runs.sh          v4 fine-tuned on cameras of twice the resolution, 128 x 224
#       (the cpu-v6 preset's first 400 steps: matched to runs/ft/a_plain of benchmarks/finetune_runs.sh, the same
#       data / seeds / schedule / cube rays on v4's cameras; the backbone is convolutional and the encoder samples
#       image features at projected points, so v4's weights load unchanged), scored by range on the validation
#       clips beside a_plain, then on the test towns.
#   bash benchmarks/camera_resolution_runs.sh longer   that run continued to the preset's 800 steps (the cosine
#       re-timed from step 400: --continue-from; that is v6), scored the same way.
# The 128 x 224 clips are rendered on the fly into their own cache folder (two DataLoader workers: rendering is the
# step's bottleneck). Every run resumes after a kill.
source "$(dirname "$0")/finetune_common.sh"
if [ "$1" == "longer" ]; then
    $V train --config cpu-v6 --continue-from runs/ft/g_cam128 --out runs/ft/g_cam128_800 --threads 1 --no-progress
    run=runs/ft/g_cam128_800 name=cam128_800
    models="cam128=runs/ft/g_cam128/last.pt cam128_800=$run/last.pt"
else
    [ -f runs/ft/a_plain/last.pt ] || bash benchmarks/finetune_runs.sh
    $V train --config cpu-v6 --set steps=400 --out runs/ft/g_cam128 --threads 1 --resume --no-progress
    run=runs/ft/g_cam128 name=cam128
    models="voxel=runs/ft/a_plain/last.pt cam128=$run/last.pt"
fi
$PY benchmarks/cd_by_range.py --split val --clips 16 --histories 2 --horizons 0.5 1 3 \
    --model $models --out docs/results/camera_resolution_val${1:+_$1}.md
$V evaluate --checkpoint $run/last.pt --num-clips 16 --histories 2 6 --threads 1 --out out/eval-ft-$name
cp out/eval-ft-$name/results.json docs/results/eval_ft_$name.json
echo CAM DONE

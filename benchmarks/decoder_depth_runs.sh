#!/bin/bash
# docs/fidelity.md, "v5: one decoder layer instead of three".
#   bash benchmarks/decoder_depth_runs.sh        v4 with its Future Decoder cut to 2 layers (kept: 0, 2) and to
#       1 layer (kept: 2), each fine-tuned 450 steps on the cpu-v2 recipe (same data, seeds and schedule), then
#       scored beside v4 and the cut models before fine-tuning, on the 16 validation clips of the ablation.
#   bash benchmarks/decoder_depth_runs.sh long   the 1-layer run resumed to 1500 steps (cosine re-timed from
#       step 450: --continue-from), scored beside v4 and the 450-step run.
#   bash benchmarks/decoder_depth_runs.sh longer   that run (v5) continued to 3000 steps, scored beside v4 and v5.
# Every run resumes after a kill.
source "$(dirname "$0")/finetune_common.sh"
mkdir -p runs/dd/v4 runs/dd/l2_cut runs/dd/l1_cut
cp $V4 runs/dd/v4/last.pt
[ -f runs/dd/l2_cut/last.pt ] || $PY -m vidar_world.checkpoints keep-decoder-layers $V4 runs/dd/l2_cut/last.pt --keep 0 2
[ -f runs/dd/l1_cut/last.pt ] || $PY -m vidar_world.checkpoints keep-decoder-layers $V4 runs/dd/l1_cut/last.pt --keep 2
# Every run is the cpu-fast preset: cpu-v2 with BASE plus "decoder_layers": 1, warm-up 20, lr 1e-4 (2 layers: its override).
$V train --config cpu-fast --set steps=450 init_from=runs/dd/l1_cut/last.pt --out runs/dd/l1 --threads 1 --resume --no-progress
if [ -z "$1" ]; then
    $V train --config cpu-fast --set steps=450 init_from=runs/dd/l2_cut/last.pt "model_overrides={$BASE, \"decoder_layers\": 2}" \
        --out runs/dd/l2 --threads 1 --resume --no-progress
    $PY benchmarks/ablate_recipe.py runs/dd/v4 runs/dd/l2 runs/dd/l1 runs/dd/l2_cut runs/dd/l1_cut --clips 16 --windows 2 \
        --out docs/results/decoder_depth.md
elif [ "$1" == "long" ]; then
    $V train --config cpu-fast --set init_from=runs/dd/l1_cut/last.pt --continue-from runs/dd/l1 --out runs/dd/l1_long \
        --threads 1 --no-progress
    $PY benchmarks/ablate_recipe.py runs/dd/v4 runs/dd/l1 runs/dd/l1_long --clips 16 --windows 2 --out docs/results/decoder_depth_long.md
else  # longer: the 1500-step run (v5) continued to 3000 steps
    $V train --config cpu-fast --set steps=3000 init_from=runs/dd/l1_cut/last.pt --continue-from runs/dd/l1_long \
        --out runs/dd/l1_3000 --threads 1 --no-progress
    $PY benchmarks/ablate_recipe.py runs/dd/v4 runs/dd/l1_long runs/dd/l1_3000 --clips 16 --windows 2 \
        --out docs/results/decoder_depth_3000.md
fi
echo DD DONE

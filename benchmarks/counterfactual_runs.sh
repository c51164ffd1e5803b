#!/bin/bash
# docs/fidelity.md "Counterfactual training futures": does a world model that planners steer need futures the log
# never drove? v6 fine-tuned 400 more steps (cpu-v6: 128 x 224 cameras, the matched schedule: warm-up 20, lr 6e-5,
# cosine) twice, the same data, seeds and steps:
#   logged   the logged futures only (the control: what 400 more steps alone buy)
#   cf50     half of the training clips (fixed per clip) with a counterfactual future: a random speed ramp and yaw
#            rate from the clip's now, its LiDAR rendered by SynthTown (vidar_world/data/counterfactual.py)
# then each, and v6 itself, scored by `vidar-world evaluate` on 16 validation clips (simulator CD for logged, left
# and right drives, 1 s and 3 s of history). The arms are exported with v6's collision threshold (a fine-tune takes
# its read-out from the preset, and its own threshold is tuned after training), so the crash counts compare.
# Every run resumes after a kill.
#   bash benchmarks/counterfactual_runs.sh
source "$(dirname "$0")/finetune_common.sh"
V6=vidar_world/assets/vidar_v6.pt
TH=$($PY -c "from vidar_world.checkpoints import load_model; print(load_model('$V6').config.collision_threshold)")
for arm in logged:0 cf50:0.5; do
    name=${arm%%:*} share=${arm##*:}
    $V train --config cpu-v6 --set steps=400 init_from=$V6 counterfactual_futures=$share \
        --out runs/ft/h_v6_$name --threads 1 --resume --no-progress
    $PY -m vidar_world.checkpoints export runs/ft/h_v6_$name/last.pt runs/ft/h_v6_$name/export.pt \
        --readout collision_threshold=$TH
done
for m in v6:$V6 logged:runs/ft/h_v6_logged/export.pt cf50:runs/ft/h_v6_cf50/export.pt; do
    $V evaluate --checkpoint ${m#*:} --split val --num-clips 16 --histories 2 6 --threads 1 --cache-dir cache/synthtown --out out/eval-val-cf-${m%%:*}
    cp out/eval-val-cf-${m%%:*}/results.json docs/results/eval_val_cf_${m%%:*}.json
done
echo COUNTERFACTUAL DONE

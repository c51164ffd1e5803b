#!/bin/bash
# docs/fidelity.md "v8: the column BCE": does a BCE on each BEV column's obstacle-band score, against what the true
# sweep saw there (ModelConfig.occupancy_weight), improve what the planners and the env flag read? v7 fine-tuned 400
# more steps of its own recipe (cpu-v7: counterfactual futures, warm-up 20, lr 6e-5, cosine), the same data, seeds
# and steps, three times (the run folders the docs cite):
#   v7_cf50_more  no BCE (the control; docs/fidelity.md "v7 + 400 more steps")
#   v7_occ1       occupancy_weight 1 (shipped as v8: the cpu-v8 preset)
#   v7_occ3       occupancy_weight 3
# each exported at v7's collision threshold, calibrated (default and test towns) and scored by `vidar-world
# evaluate` on the test towns; then the collision threshold of v7_occ1 chosen on 48 + 96 validation starts
# (examples/collision_agreement.py, --pool). The training runs resume after a kill; the scoring steps rerun.
#   bash benchmarks/column_bce_runs.sh
source "$(dirname "$0")/finetune_common.sh"
V7=vidar_world/assets/vidar_v7.pt
MO='"null_logit": true, "ray_sampling": "voxel", "decoder_residual": true, "readout_window": 2, "readout_null_offset": -0.5, "image_size": [128, 224]'
for arm in v7_cf50_more:0 v7_occ1:1.0 v7_occ3:3.0; do
    name=${arm%%:*} w=${arm##*:}
    $V train --config cpu-v7 --set init_from=$V7 "model_overrides={$MO, \"occupancy_weight\": $w}" \
        --out runs/ft/$name --threads 1 --resume --no-progress
    C=runs/ft/$name/export.pt
    $PY -m vidar_world.checkpoints export runs/ft/$name/last.pt $C --readout collision_threshold=0.75
    $PY examples/calibrate_occupancy.py --checkpoint $C --fit-clips 32 --test-clips 16 --threads 1 \
        --save runs/ft/$name/export.calibration.json --out out/cal-$name
    $PY examples/calibrate_occupancy.py --checkpoint $C --fit-clips 32 --test-clips 16 --threads 1 \
        --test-towns 2000000,2000001,2000002,2000003 --out out/cal-$name-test
    $V evaluate --checkpoint $C --num-clips 16 --histories 2 6 --threads 1 --out out/eval-$name
done
C=runs/ft/v7_occ1/export.pt
$PY examples/collision_agreement.py --checkpoint $C --episodes 48 --seed 1000 --threads 1 --out out/agree-occ1-val48
$PY examples/collision_agreement.py --checkpoint $C --episodes 96 --seed 1000 --threads 1 \
    --town-seeds 1000004,1000005,1000006,1000007,1000008,1000009,1000010,1000011 --out out/agree-occ1-val96
$PY examples/collision_agreement.py --pool out/agree-occ1-val48/collision_agreement.json \
    out/agree-occ1-val96/collision_agreement.json --out out/agree-occ1-pooled
echo COLUMN BCE DONE

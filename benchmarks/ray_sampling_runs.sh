#!/bin/bash
# docs/fidelity.md "Near obstacles": does the training rays' sampling decide whether the env's clouds read
# through near obstacles? A fine-tune of v4 matched to runs/ft/a_plain (benchmarks/finetune_runs.sh: 400 steps,
# same data / seeds / schedule) with rays drawn uniformly from the raw points (the rig's own ray density)
# instead of one per 1 m cube, and one with half the rays drawn so and the rest one per cube that half does
# not hold ("mixed"), then all scored by range on the validation clips, with the planners' map and predicted
# collisions. Resumes after a kill.
source "$(dirname "$0")/finetune_common.sh"
[ -f runs/ft/a_plain/last.pt ] || bash benchmarks/finetune_runs.sh
for run in uniform mixed; do
    $V train --config cpu-v2 --set $COMMON "model_overrides={$RECIPE, \"ray_sampling\": \"$run\"}" \
        --out runs/ft/c_$run --threads 1 --resume --no-progress
done
$PY benchmarks/cd_by_range.py --split val --clips 16 --histories 2 --horizons 0.5 1 3 \
    --model v4=$V4 voxel=runs/ft/a_plain/last.pt uniform=runs/ft/c_uniform/last.pt mixed=runs/ft/c_mixed/last.pt \
    --out docs/results/ray_sampling_val.md
# what the planners read: the calibrated occupancy map (fit towns; map F1 on the test towns) and the env's
# predicted collisions from the 16 validation episode starts
for arm in voxel=runs/ft/a_plain uniform=runs/ft/c_uniform mixed=runs/ft/c_mixed; do
    run=${arm%%=*} dir=${arm#*=}
    [ -f docs/results/collision_agreement_ft_${run}_val.md ] && [ docs/results/collision_agreement_ft_${run}_val.md -nt $dir/last.pt ] && continue
    $PY examples/calibrate_occupancy.py --checkpoint $dir/last.pt --fit-clips 32 --test-clips 16 --threads 1 \
        --save $dir/last.calibration.json --out out/cal-ft-$run
    cp out/cal-ft-$run/calibration.md docs/results/calibration_ft_$run.md
    $PY examples/collision_agreement.py --checkpoint $dir/last.pt --seed 1000 --episodes 16 --threads 1 \
        --out out/agree-ft-$run
    cp out/agree-ft-$run/collision_agreement.md docs/results/collision_agreement_ft_${run}_val.md
done
echo RS DONE

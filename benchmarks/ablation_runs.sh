#!/usr/bin/env bash
# The matched 400-step runs of docs/fidelity.md (and the bf16 / fp32 pair of docs/performance.md), one at a
# time: same model preset, data, order, steps and seed; only the named options differ. About 6 min each on one
# thread of the 2-core development machine. A run that fails resumes from its last checkpoint.
#   bash benchmarks/ablation_runs.sh [name ...]      # default: all; results in runs/ab/<name>/
set -u
cd "$(dirname "$0")/.."
V2='"null_logit": true, "ray_sampling": "voxel", "decoder_residual": true'
declare -A RUNS=(
  [a_v1]='{}'
  [b_v2]="{$V2, \"current_frame_weight\": 1.0}"
  [c_no_residual]='{"null_logit": true, "ray_sampling": "voxel", "current_frame_weight": 1.0}'
  [d_no_null]='{"ray_sampling": "voxel", "current_frame_weight": 1.0, "decoder_residual": true}'
  [e_no_voxel]='{"null_logit": true, "current_frame_weight": 1.0, "decoder_residual": true}'
  [f_no_current]="{$V2}"
  [g_v2_all_futures]="{$V2, \"supervise_all_futures\": true}"
  [a_v1_fp32]='{}'
)
names=("$@")
[ ${#names[@]} -eq 0 ] && names=(a_v1 b_v2 c_no_residual d_no_null e_no_voxel f_no_current g_v2_all_futures a_v1_fp32)
for name in "${names[@]}"; do
  prec='"auto"'
  [ "$name" = a_v1_fp32 ] && prec='"fp32"'
  echo "== $name $(date +%T)"
  for try in 1 2 3; do
    OMP_NUM_THREADS=1 .venv/bin/vidar-world train --config cpu --threads 1 --no-progress --resume \
      --set steps=400 warmup_steps=50 val_every=0 ckpt_every=50 precision="$prec" "model_overrides=${RUNS[$name]}" \
      --out "runs/ab/$name" >> "runs/ab/$name.log" 2>&1 && break
  done
  tail -1 "runs/ab/$name.log"
done

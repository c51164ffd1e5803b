# Sourced by the fine-tune scripts of docs/fidelity.md (finetune_runs.sh, ray_sampling_runs.sh,
# camera_resolution_runs.sh, decoder_depth_runs.sh): from the repository root, one thread, and what their runs
# share: v4's file, the matched 400-step schedule from it, and v2's recipe with v4's read-out offset
# (RECIPE; BASE adds v2's cube rays). Each script puts its arm on top.
set -e
cd "$(dirname "${BASH_SOURCE[0]}")/.."
export OMP_NUM_THREADS=1
V=.venv/bin/vidar-world
PY=.venv/bin/python
V4=vidar_world/assets/vidar_v4.pt
COMMON="steps=400 warmup_steps=20 lr=6e-5 init_from=$V4"
RECIPE='"null_logit": true, "decoder_residual": true, "readout_window": 2, "readout_null_offset": -0.5'
BASE="$RECIPE, \"ray_sampling\": \"voxel\""

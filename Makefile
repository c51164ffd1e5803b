# Two commands for a fresh machine (see README):  make demo  |  make test
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean checkpoint checkpoint-v4 checkpoint-v6 checkpoint-v7 checkpoint-v8 checkpoint-fast

# A resumable run must be newer than the weights it started from: $(call refuse_stale,<run folder>,<start file>,<folders to remove>)
refuse_stale = @[ ! -f $(1)/last.pt ] || [ $(1)/last.pt -nt $(2) ] || \
	(echo "$(1) was trained from an older $(2): remove $(3)" >&2; false)

# Each export sets the env's collision threshold chosen for that checkpoint on 48 validation starts (the highest
# min(precision, recall): examples/collision_agreement.py --checkpoint <asset> --episodes 48 --seed 1000); v8's and
# v9's on 144 validation starts (those 48 and 96 of towns 1000004-1000011, pooled with --pool), with those of the
# flags with the ego's sweeps, observed_collisions="still" ("env flag or returns") and observed_collisions=True
# ("env flag or returns, moving"; docs/envs.md).

# The occupancy calibration shipped beside a checkpoint: $(call calibrate,<asset name>,<report folder>)
calibrate = OMP_NUM_THREADS=1 $(BIN)/python examples/calibrate_occupancy.py --checkpoint vidar_world/assets/$(1).pt \
	--fit-clips 32 --test-clips 16 --threads 1 --save vidar_world/assets/$(1).calibration.json --out $(2)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# The CPU wheel first: a bare `torch` requirement would pull a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/vidar-world demo --out out/demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

# v4 from scratch (vidar_world/assets/vidar_v4.pt, the start of v6 and of the fast model): the cpu-v2 recipe for
# 3200 steps (that is v2), then the same run continued to 6000 steps in runs/cpu-v4 with the cosine re-timed from
# step 3200 (--continue-from), exported (fp16 weights, with the read-out offset tuned on validation clips:
# benchmarks/tune_readout.py) and its occupancy calibration refitted. About 100 min on one thread here; every
# phase resumes after a kill. `vidar-world make-cache` first (docs/fidelity.md) saves time.
checkpoint-v4: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v2 --out runs/cpu-v2 --resume --threads 1
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v2 --set steps=6000 --continue-from runs/cpu-v2 --out runs/cpu-v4 --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v4/last.pt vidar_world/assets/vidar_v4.pt \
		--readout readout_null_offset=-0.5 collision_threshold=0.45
	$(call calibrate,vidar_v4,out/calibration-v4)

# v6 (vidar_world/assets/vidar_v6.pt, the start of v7) from vidar_world/assets/vidar_v4.pt (the shipped one,
# or the one `make checkpoint-v4` rebuilt; `make checkpoint-v4 checkpoint-v6 checkpoint-v7 checkpoint` is everything from scratch):
# v4 fine-tuned on 128 x 224 cameras (the cpu-v6 preset: 400 steps, continued to 800; the clips render on the fly
# into their own cache folder), exported and its occupancy calibration refitted. About 40 min on one thread here;
# both phases resume, so a run older than v4's file stops the target (remove runs/cpu-v6-400 and runs/cpu-v6).
checkpoint-v6: $(STAMP)
	$(call refuse_stale,runs/cpu-v6-400,vidar_world/assets/vidar_v4.pt,runs/cpu-v6-400 and runs/cpu-v6)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v6 --set steps=400 --out runs/cpu-v6-400 --resume --threads 1
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v6 --continue-from runs/cpu-v6-400 --out runs/cpu-v6 --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v6/last.pt vidar_world/assets/vidar_v6.pt \
		--readout collision_threshold=0.6
	$(call calibrate,vidar_v6,out/calibration-v6)

# v7 (vidar_world/assets/vidar_v7.pt, the start of v8) from vidar_world/assets/vidar_v6.pt: v6 fine-tuned
# 400 steps with half of the training clips driven along counterfactual futures SynthTown renders (the cpu-v7
# preset), exported and its occupancy calibration refitted. About 16 min on one thread here; the run resumes, so a
# run older than v6's file stops the target (remove runs/cpu-v7 to retrain).
checkpoint-v7: $(STAMP)
	$(call refuse_stale,runs/cpu-v7,vidar_world/assets/vidar_v6.pt,runs/cpu-v7)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v7 --out runs/cpu-v7 --resume --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v7/last.pt vidar_world/assets/vidar_v7.pt \
		--readout collision_threshold=0.75
	$(call calibrate,vidar_v7,out/calibration-v7)

# v8 (vidar_world/assets/vidar_v8.pt, the start of the shipped v9) from vidar_world/assets/vidar_v7.pt: v7 fine-tuned
# 400 more steps of the same recipe with the column BCE (the cpu-v8 preset), exported and its occupancy calibration
# refitted. About 12 min on one thread here; the run resumes, so a run older than v7's file stops the target
# (remove runs/cpu-v8).
checkpoint-v8: $(STAMP)
	$(call refuse_stale,runs/cpu-v8,vidar_world/assets/vidar_v7.pt,runs/cpu-v8)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v8 --out runs/cpu-v8 --resume --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v8/last.pt vidar_world/assets/vidar_v8.pt \
		--readout collision_threshold=0.25 observed_collision_threshold=0.35 observed_moving_collision_threshold=0.7
	$(call calibrate,vidar_v8,out/calibration-v8)

# The shipped checkpoint (v9) from vidar_world/assets/vidar_v8.pt: v8 fine-tuned 400 more steps of its recipe, the
# supervised future drawn from all 6 (3 s; the cpu-v9 preset), exported as the default and its occupancy
# calibration refitted. About 12 min on one thread here; the run resumes, so a run older than v8's file stops the
# target (remove runs/cpu-v9).
checkpoint: $(STAMP)
	$(call refuse_stale,runs/cpu-v9,vidar_world/assets/vidar_v8.pt,runs/cpu-v9)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v9 --out runs/cpu-v9 --resume --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v9/last.pt vidar_world/assets/vidar_default.pt \
		--readout collision_threshold=0.15 observed_collision_threshold=0.3 observed_moving_collision_threshold=0.75
	$(call calibrate,vidar_default,out/calibration)

# The fast simulator (vidar_world/assets/vidar_fast.pt, v5) from v4: its Future Decoder cut
# to the last of its 3 layers, fine-tuned 450 steps, then continued to 1500 with the cosine re-timed
# (docs/fidelity.md, "v5"), exported and its occupancy calibration refitted. About 41 min on one thread here.
# The cut is remade when v4 is newer; the runs resume, so a run older than its cut
# stops the target (remove runs/fast-450 and runs/fast to retrain from the new cut).
runs/fast-cut.pt: vidar_world/assets/vidar_v4.pt | $(STAMP)
	$(BIN)/python -m vidar_world.checkpoints keep-decoder-layers $< $@ --keep 2

checkpoint-fast: runs/fast-cut.pt
	$(call refuse_stale,runs/fast-450,runs/fast-cut.pt,runs/fast-450 and runs/fast)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-fast --set steps=450 init_from=runs/fast-cut.pt --out runs/fast-450 --resume --threads 1
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-fast --set init_from=runs/fast-cut.pt --continue-from runs/fast-450 --out runs/fast --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/fast/last.pt vidar_world/assets/vidar_fast.pt \
		--readout collision_threshold=0.55
	$(call calibrate,vidar_fast,out/calibration-fast)

clean:
	rm -rf $(VENV) out

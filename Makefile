# Two commands for a fresh machine (see README):  make demo  |  make test
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean checkpoint checkpoint-fast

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

# The shipped checkpoint (v4) from scratch: the cpu-v2 recipe for 3200 steps (that is v2), then the
# same run resumed to 6000 steps with the cosine re-timed from step 3200 (--extend-schedule), exported
# (fp16 weights, with the read-out offset tuned on validation clips: benchmarks/tune_readout.py) and its
# occupancy calibration refitted. About 100 min on one thread here; every
# phase resumes after a kill. `vidar-world make-cache` first (docs/fidelity.md) saves time.
checkpoint: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v2 --out runs/cpu-v2 --resume --threads 1
	[ -f runs/cpu-v4/log.jsonl ] || (mkdir -p runs/cpu-v4 && cp runs/cpu-v2/last.pt runs/cpu-v4/.last.tmp && \
		mv runs/cpu-v4/.last.tmp runs/cpu-v4/last.pt && cp runs/cpu-v2/log.jsonl runs/cpu-v4/)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-v2 --set steps=6000 --out runs/cpu-v4 --resume --extend-schedule --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/cpu-v4/last.pt vidar_world/assets/vidar_default.pt \
		--readout readout_null_offset=-0.5
	OMP_NUM_THREADS=1 $(BIN)/python examples/calibrate_occupancy.py --checkpoint vidar_world/assets/vidar_default.pt \
		--fit-clips 32 --test-clips 16 --threads 1 --save vidar_world/assets/vidar_default.calibration.json --out out/calibration

# The fast simulator (vidar_world/assets/vidar_fast.pt, v5) from the shipped checkpoint: its Future Decoder cut
# to the last of its 3 layers, fine-tuned 450 steps, then resumed to 1500 with the cosine re-timed
# (docs/fidelity.md, "v5"), exported and its occupancy calibration refitted. About 41 min on one thread here.
checkpoint-fast: $(STAMP)
	[ -f runs/fast-cut.pt ] || $(BIN)/python -m vidar_world.checkpoints keep-decoder-layers vidar_world/assets/vidar_default.pt runs/fast-cut.pt --keep 2
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-fast --set steps=450 init_from=runs/fast-cut.pt --out runs/fast-450 --resume --threads 1
	[ -f runs/fast/log.jsonl ] || (mkdir -p runs/fast && cp runs/fast-450/last.pt runs/fast/.last.tmp && \
		mv runs/fast/.last.tmp runs/fast/last.pt && cp runs/fast-450/log.jsonl runs/fast/)
	OMP_NUM_THREADS=1 $(BIN)/vidar-world train --config cpu-fast --set init_from=runs/fast-cut.pt --out runs/fast --resume --extend-schedule --threads 1
	$(BIN)/python -m vidar_world.checkpoints export runs/fast/last.pt vidar_world/assets/vidar_fast.pt
	OMP_NUM_THREADS=1 $(BIN)/python examples/calibrate_occupancy.py --checkpoint vidar_world/assets/vidar_fast.pt \
		--fit-clips 32 --test-clips 16 --threads 1 --save vidar_world/assets/vidar_fast.calibration.json --out out/calibration-fast

clean:
	rm -rf $(VENV) out

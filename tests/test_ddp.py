"""Two CPU processes under torchrun (gloo): a few DDP steps, replicas stay identical."""
import json
import os
import subprocess
import sys

import torch


def test_two_process_gloo_replicas_identical(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "vidar_world.cli", "train", "--config", "tiny", "--set", "steps=3", "--out", str(out),
           "--no-progress", "--device", "cpu"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reps = [json.loads((out / f"replica_rank{r}.json").read_text()) for r in range(2)]
    assert reps[0]["step"] == reps[1]["step"] == 3
    assert reps[0]["sha256"] == reps[1]["sha256"]  # bit-identical parameters on both ranks
    # and training moved them: the checkpoint differs from the seed's initial weights
    from vidar_world.train import build_model, get_preset, model_config

    torch.manual_seed(get_preset("tiny").seed)
    init = build_model(model_config(get_preset("tiny"))).state_dict()
    final = torch.load(out / "last.pt", weights_only=True)["model"]
    assert any(not torch.equal(init[k], final[k]) for k in init if init[k].is_floating_point())

"""DistributedDataParallel through torchrun: 2 CPU processes with gloo on a tiny dataset.

Two processes with 4 samples each per step average their gradients, which is one process
with 8 samples per step over the same shuffled order (no dropout, no augmentation): the
losses and weights must agree up to float rounding.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from train_support import write_shards

from calq_train.checkpoint import load_checkpoint
from calq_train.config import load_config
from calq_train.fit import fit

CONFIG = "epochs: 2\nbatch_size: 4\nworkers: 0\ndropout: 0.0\naugment: {enabled: false}\n"


def test_two_process_gloo_run_matches_one_process(tmp_path):
    root = write_shards(tmp_path / "shards", {"train": 16, "test": 6}, seed=4)
    config_path = tmp_path / "ddp.yaml"
    config_path.write_text(CONFIG)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "calq_train.cli", "fit", "--shards", str(root), "--config", str(config_path),
        "--out", str(tmp_path / "ddp"), "--no-progress", "--device", "cpu",
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("best epoch 2") == 1, "only rank 0 reports"
    ddp = load_checkpoint(tmp_path / "ddp" / "last.pt")
    assert ddp["world_size"] == 2 and len(ddp["rng"]) == 2
    assert ddp["data"]["train_samples"] == 16

    single = load_config(config_path, {"batch_size": 8})
    fit(root, tmp_path / "one", single, log=lambda s: None)
    one = load_checkpoint(tmp_path / "one" / "last.pt")
    for a, b in zip(ddp["history"], one["history"], strict=True):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
        assert a["test_loss"] == pytest.approx(b["test_loss"], rel=1e-4)
    # Adam moves each weight by about lr per step: agreement far below 4 steps * 1e-4.
    diff = max(float((ddp["model"][k] - one["model"][k]).abs().max()) for k in one["model"])
    assert diff < 1e-4
    assert torch.any(one["model"]["head.5.bias"] != 0), "training moved the zero-initialised bias"

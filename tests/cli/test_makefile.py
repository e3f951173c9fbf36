"""The Makefile's own interface: ``make help`` names the variables, ``make train`` takes RUN=,
RESUME=1 and OVERWRITE=1, ``make dataset`` a pipeline name (dry runs: nothing is executed)."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from conftest import REPO_ROOT

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="no make")


def _make(*args: str) -> list[str]:
    done = subprocess.run(
        ["make", "-n", "--no-print-directory", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stdout.splitlines()


def _fit(*args: str) -> str:
    return next(line for line in _make("train", *args) if "calq-train fit " in line).rstrip()


def test_train_takes_run_resume_and_overwrite():
    assert _fit().endswith("--out runs/synthetic")
    assert _fit("RUN=/tmp/r", "RESUME=1").endswith("--out /tmp/r --resume")
    assert _fit("OVERWRITE=1").endswith("--out runs/synthetic --overwrite")
    evaluate = next(line for line in _make("train", "RUN=/tmp/r") if "calq-train eval " in line)
    assert "--checkpoint /tmp/r/best.pt" in evaluate


def test_dataset_takes_a_pipeline_name():
    lines = _make("dataset", "SEQ=euroc_v101", "DATA_ROOT=/data")
    generate = next(line for line in lines if "calq-datagen generate " in line)
    assert "generate euroc_v101 --data-root /data --out data/shards/euroc_v101" in generate
    assert any("calq-datagen stats --shards data/shards/euroc_v101" in line for line in lines)


def test_help_names_the_variables():
    done = subprocess.run(["make", "help"], cwd=REPO_ROOT, capture_output=True, text=True)
    assert done.returncode == 0
    for word in ("RUN=", "RESUME=", "OVERWRITE=", "SEQ=", "DATA_ROOT=", "make train"):
        assert word in done.stdout, word

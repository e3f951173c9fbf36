"""Issue 28, Ctrl-C in the long verbs of calq-datagen and calq-train (``generate``, ``fit``,
``eval``, ``odometry``, ``sweep``): exit 130 and one line, nothing half-written under a final
name, and where the verb resumes, a state it resumes from.

``generate`` and ``fit`` get a real Ctrl-C: SIGINT to the whole process group of a run in its
own session (as a terminal sends it, to the pool workers too) once it is writing. The others
get a ``KeyboardInterrupt`` from a patched inner function at the point where they work.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import KITTI_CALIB, KITTI_DATE, KITTI_EXTRACT, KITTI_ROOT, KITTI_SYNC, REPO_ROOT
from interrupt_support import interruptible
from train_support import write_shards

from calq_common import commit
from calq_train.checkpoint import load_checkpoint

ENV = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}


def _lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.strip()]


def _interrupt_when(cmd: list[str], ready, timeout_s: float = 120) -> subprocess.CompletedProcess:
    """Run ``cmd`` in its own session; once ``ready()`` holds, send SIGINT to its process
    group (a terminal's Ctrl-C); the finished process."""
    kw: dict = {"env": ENV, "stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}
    with interruptible(cmd, **kw) as p:
        end = time.monotonic() + timeout_s
        while not ready():
            assert p.poll() is None, f"finished before it was interrupted: {p.communicate()}"
            assert time.monotonic() < end, "never got to work"
            time.sleep(0.05)
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=120)
        return subprocess.CompletedProcess(cmd, p.returncode, out, err)


def _leftovers(root: Path) -> list[str]:
    return sorted(str(p) for p in root.rglob("*") if ".tmp-" in p.name)


def _main(capsys, main, *args) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


# -- generate: a real Ctrl-C, the loky workers too; the same command resumes ---------------------


def test_ctrl_c_in_generate_resumes(shared_data, tmp_path):
    out = tmp_path / "out"
    cmd = [sys.executable, "-c", "from calq_datagen.cli import main; main()", "generate"]
    cmd += [str(REPO_ROOT / "pipelines" / "kitti_0926.yaml"), "--data-root", str(KITTI_ROOT)]
    cmd += ["--out", str(out), "--workers", "2", "--no-progress", "--output-size", "64x24"]
    cmd += ["--samples-per-frame", "24", "--samples-per-shard", "3"]
    run = _interrupt_when(cmd, lambda: any((out / ".partial").glob("*shard*.json")))
    assert run.returncode == 130, run.stderr
    assert _lines(run.stderr) == ["calq-datagen: interrupted"]  # no worker's traceback
    assert not (out / "manifest.json").exists() and not _leftovers(out)
    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert "kept" in again.stdout
    check = subprocess.run(
        [
            sys.executable,
            "-c",
            "from calq_datagen.cli import main; main()",
            "verify",
            "--shards",
            str(out),
        ],
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert check.returncode == 0, check.stdout + check.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    assert (
        manifest["totals"]["train"] + manifest["totals"]["test"]
        == 24 * manifest["frames"]["train"] + 24 * manifest["frames"]["test"]
    )


# -- fit: a real Ctrl-C, DataLoader workers too; fit --resume continues -------------------------


def _epochs(run: Path) -> list[int]:
    if not (run / "metrics.csv").is_file():
        return []
    with open(run / "metrics.csv") as f:
        return [int(r["epoch"]) for r in csv.DictReader(f)]


def test_ctrl_c_in_fit_resumes(tmp_path, capsys):
    from calq_train.cli import main

    shards = write_shards(tmp_path / "shards", {"train": 16, "test": 4}, seed=3)
    run = tmp_path / "run"
    cmd = [sys.executable, "-c", "from calq_train.cli import main; main()", "fit"]
    cmd += ["--shards", str(shards), "--out", str(run), "--epochs", "200", "--workers", "2"]
    cmd += ["--batch-size", "4", "--no-progress"]
    interrupted = _interrupt_when(cmd, lambda: len(_epochs(run)) >= 1)
    assert interrupted.returncode == 130, interrupted.stderr
    assert _lines(interrupted.stderr) == ["calq-train: interrupted"]
    done = load_checkpoint(run / "last.pt")["epoch"]  # whole under its final name
    assert done >= 1 and load_checkpoint(run / "best.pt")["epoch"] <= done
    base = ["fit", "--shards", shards, "--out", run, "--workers", "0", "--no-progress"]
    code, _, err = _main(capsys, main, *base, "--resume", "--epochs", done + 1)
    assert code == 0, err
    rows = _epochs(run)
    assert rows == list(range(1, done + 2))  # none lost, none twice
    with open(run / "metrics.csv") as f:
        losses = [float(r["test_loss"]) for r in csv.DictReader(f)]
    assert load_checkpoint(run / "best.pt")["epoch"] == 1 + losses.index(min(losses))


# -- eval: nothing written; --store-sigma interrupted in its commit leaves a loadable file -------


def test_ctrl_c_in_eval(tmp_path_factory, tmp_path, capsys, monkeypatch):
    import shutil

    from train_support import trained_run

    from calq_train import evaluate
    from calq_train.cli import main

    trained = trained_run(tmp_path_factory)
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    best = run / "best.pt"
    args = ["eval", "--checkpoint", best, "--shards", trained.parent / "shards", "--workers", "0"]
    args += ["--device", "cpu", "--out", tmp_path / "e"]

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "predict", interrupted)
    code, _, err = _main(capsys, main, *args)
    assert code == 130 and _lines(err) == ["calq-train: interrupted"]
    assert not (tmp_path / "e").exists() or not list((tmp_path / "e").iterdir())
    monkeypatch.undo()
    before = load_checkpoint(best)
    real_move = commit._move

    def move_once(src, dst):  # the first rename of the store goes, then Ctrl-C
        real_move(src, dst)
        raise KeyboardInterrupt

    monkeypatch.setattr(commit, "_move", move_once)
    code, _, err = _main(capsys, main, *args, "--store-sigma")
    assert code == 130 and _lines(err) == ["calq-train: interrupted"]
    monkeypatch.undo()
    stored = load_checkpoint(best)  # the new bytes, vouched for by the pending commit
    assert stored["epoch"] == before["epoch"] and stored["sigma_source"].startswith("eval: test")
    code, _, err = _main(capsys, main, *args, "--store-sigma")
    assert code == 0, err
    assert not list(run.glob("*.staged")) and not (run / commit.JOURNAL).exists()
    assert load_checkpoint(best)["sigma_source"].startswith("eval: test")


# -- sweep: nothing written ---------------------------------------------------------------------


def test_ctrl_c_in_sweep(shared_data, tmp_path, capsys, monkeypatch):
    from calq_datagen.analysis import sweep
    from calq_datagen.cli import main

    calls = {"n": 0}
    real = sweep._evaluate

    def evaluate(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(sweep, "_evaluate", evaluate)
    frame = "0000000005.png"
    out = tmp_path / "sweep"
    args = ["sweep", "--calib", KITTI_CALIB, "--d-thr", "0.05", "--steps", "3", "--workers", "1"]
    args += ["--left", KITTI_EXTRACT / "image_02" / "data" / frame, "--output-size", "232x85"]
    args += ["--right", KITTI_EXTRACT / "image_03" / "data" / frame, "--out", out]
    code, _, err = _main(capsys, main, *args)
    assert code == 130 and _lines(err) == ["calq-datagen: interrupted"]
    assert not out.exists() or not list(out.iterdir())


# -- odometry: the finished trials are kept, the same command resumes ----------------------------


def test_ctrl_c_in_odometry_resumes(shared_data, tmp_path, capsys, monkeypatch):
    import shutil

    import numpy as np

    from calq_datagen.cli import main
    from calq_datagen.odometry import runner
    from calq_datagen.odometry.store import write_result
    from calq_datagen.odometry.trial import crashed_result

    date = tmp_path / "kitti" / "2011_09_26"
    shutil.copytree(KITTI_SYNC, date / KITTI_SYNC.name)
    shutil.copy(KITTI_DATE / "calib_cam_to_cam.txt", date)
    line = " ".join(f"{v:.1f}" for v in np.eye(4)[:3].ravel())
    (date / KITTI_SYNC.name / "poses.txt").write_text((line + "\n") * 5)
    pipeline = tmp_path / "pipeline.yaml"
    pipeline.write_text(
        f"name: odo\nsource: {{kind: kitti, root: {tmp_path / 'kitti'}, prefer: sync}}\n"
        "d_thr: 0.003\nsamples_per_frame: 1\n"
    )
    ran: list[int] = []

    def trial(run, out, t, timeout_s, stop_at=None):
        if t == stop_at:
            raise KeyboardInterrupt
        ran.append(t)
        result = crashed_result(run, t, out, "crashed")  # a recorded result, as a worker's
        write_result(out, result, run.settings.key())
        return result

    out = tmp_path / "o"
    args = ["odometry", pipeline, "--trials", "3", "--d-thr", "0.003", "--workers", "1"]
    args += ["--out", out, "--no-progress"]
    monkeypatch.setattr(runner, "run_in_process", lambda *a: trial(*a, stop_at=2))
    code, _, err = _main(capsys, main, *args)
    assert code == 130 and _lines(err) == ["calq-datagen: interrupted"], err
    assert ran == [0, 1] and not (out / "trials.csv").exists() and not _leftovers(out)
    monkeypatch.setattr(runner, "run_in_process", lambda *a: trial(*a))
    code, _, err = _main(capsys, main, *args)
    assert code == 0, err
    assert ran == [0, 1, 2, 3]  # trials 0 and 1 kept, not run again
    assert (out / "trials.csv").is_file() and not _leftovers(out)

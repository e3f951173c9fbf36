"""``calq-train`` end to end (fit, eval, export) and its one-line errors (exit 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from train_support import kitti_run, write_shards

from calq_datagen import shards
from calq_train.checkpoint import load_checkpoint
from calq_train.cli import main


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    """``calq-train args`` in this process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("calq-train") and "error:" in lines[0]
    for n in needles:
        assert n in lines[0], lines[0]


def test_fit_and_resume_on_the_command_line(capsys, tmp_path):
    root = write_shards(tmp_path / "shards", {"train": 8, "test": 4}, seed=5)
    out = tmp_path / "run"
    common = ["fit", "--shards", root, "--out", out, "--batch-size", 4, "--workers", 0]
    code, stdout, err = run_cli(capsys, *common, "--epochs", 1, "--no-progress")
    assert code == 0, err
    assert "1,111,137 parameters" in stdout and "best epoch 1" in stdout
    code, stdout, err = run_cli(capsys, *common, "--epochs", 2, "--resume", "--no-progress")
    assert code == 0, err
    assert "resuming" in stdout and load_checkpoint(out / "last.pt")["epoch"] == 2
    assert len((out / "metrics.csv").read_text().strip().splitlines()) == 3
    code, stdout, err = run_cli(capsys, *common, "--epochs", 3, "--resume", "--json")
    doc = json.loads(stdout.strip().splitlines()[-1])
    assert code == 0, err
    assert doc["epochs"] == 3 and doc["best"] == str(out / "best.pt")
    assert "wode" in doc["best_sigma"]


@pytest.mark.usefixtures("shared_data")
def test_eval_export_on_generated_kitti_shards(capsys, tmp_path_factory, tmp_path):
    run = kitti_run(tmp_path_factory)
    ckpt = tmp_path / "best.pt"
    shutil.copy(run / "best.pt", ckpt)
    data = run.parent / "shards"

    code, out, err = run_cli(
        capsys, "eval", "--checkpoint", ckpt, "--shards", data, "--out", tmp_path / "eval",
        "--workers", 0, "--device", "cpu",
    )  # fmt: skip
    assert code == 0, err
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert f"wode: sigma {metrics['sigma']:.4f}" in out and "positive = recalibrate" in out
    assert (tmp_path / "eval" / "scatter.png").is_file()
    assert load_checkpoint(ckpt)["sigma"] == {"wode": pytest.approx(metrics["sigma"])}
    assert (tmp_path / "eval" / "metrics.csv").read_text().startswith("label,bin_from,")

    for fmt, name in (("torchscript", "m.pt"), ("onnx", "m.onnx")):
        code, out, err = run_cli(
            capsys, "export", "--checkpoint", ckpt, "--to", fmt, "--out", tmp_path / name
        )
        assert code == 0, err
        assert (tmp_path / name).is_file() and "max |diff|" in out
    code, out, err = run_cli(
        capsys, "export", "--checkpoint", ckpt, "--to", "torchscript", "--out", tmp_path / "j.pt",
        "--json",
    )  # fmt: skip
    doc = json.loads(out)
    assert code == 0 and doc["format"] == "torchscript" and doc["max_abs_diff"] < 1e-4


def test_not_a_checkpoint_is_one_line(capsys, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    for verb in (
        ["eval", "--checkpoint", junk, "--shards", tmp_path, "--out", tmp_path / "e"],
        ["export", "--checkpoint", junk, "--to", "onnx", "--out", tmp_path / "x.onnx"],
    ):
        code, _, err = run_cli(capsys, *verb)
        assert_one_line_error(code, err, "junk.pt", "not a CalQNet checkpoint")


def test_other_schema_version_is_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(shards, "SCHEMA_VERSION", 7)
    root = write_shards(tmp_path / "v7", {"train": 2, "test": 2})
    monkeypatch.undo()
    code, _, err = run_cli(capsys, "fit", "--shards", root, "--out", tmp_path / "r")
    assert_one_line_error(code, err, "schema_version 7, expected 1")
    assert not (tmp_path / "r").exists()


def test_input_size_too_small_is_one_line(capsys, tmp_path):
    root = write_shards(tmp_path / "s", {"train": 2, "test": 2})
    code, _, err = run_cli(
        capsys, "fit", "--shards", root, "--out", tmp_path / "r", "--input-size", "200x100"
    )
    assert_one_line_error(code, err, "input_size 200x100 is too small")
    code, _, err = run_cli(capsys, "fit", "--shards", root, "--input-size", "wide")
    assert_one_line_error(code, err, "--input-size", "WxH")


def test_console_script_exit_code(tmp_path):
    script = Path(sys.executable).with_name("calq-train")
    proc = subprocess.run(
        [str(script), "eval", "--checkpoint", str(tmp_path / "nope.pt"), "--shards",
         str(tmp_path), "--out", str(tmp_path / "e")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"calq-train: error: {tmp_path / 'nope.pt'}: checkpoint not found"

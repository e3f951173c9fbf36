"""``calq-check check`` end to end on a KITTI-trained checkpoint, its one-line errors, and
calq-train without check / monitor of its own."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT
from train_support import kitti_run, trained_run

from calq_check.check import Predictor
from calq_check.cli import main

LEFT = KITTI_EXTRACT / "image_02" / "data" / "0000000005.png"
RIGHT = KITTI_EXTRACT / "image_03" / "data" / "0000000005.png"
EUROC_LEFT = EUROC_V101 / "mav0" / "cam0" / "data" / "1403715274312143104.png"
PROG = "calq-check"


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    """The check CLI with ``args`` in this process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(PROG) and "error:" in lines[0]
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def kitti_ckpt(shared_data, tmp_path_factory):
    return kitti_run(tmp_path_factory) / "best.pt"


def test_check_one_pair_on_the_command_line(capsys, kitti_ckpt):
    sigma = Predictor.load(kitti_ckpt).sigma
    code, out, err = run_cli(
        capsys, "check", "--checkpoint", kitti_ckpt, "--calib", KITTI_CALIB, "--left", LEFT,
        "--right", RIGHT, "--json", "--rule", "paper",
    )  # fmt: skip
    assert code == 0, err
    result = json.loads(out)
    wode = result["labels"]["wode"]
    assert wode["sigma"] == pytest.approx(sigma) and result["rule"] == "paper"
    assert result["verdict"] == ("valid" if wode["median"] < 2 * wode["sigma"] else "recalibrate")
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", kitti_ckpt, "--left", LEFT, "--right", RIGHT,
        "--rule", "paper",
    )  # fmt: skip
    assert code == 0 and out.strip().endswith(result["verdict"]) and "2 sigma" in out
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", kitti_ckpt, "--left", LEFT, "--right", RIGHT,
        "--max-wode", 0.5,
    )  # fmt: skip
    assert (
        code == 0
        and f"WODE {wode['median']:.3f} +- {wode['sigma']:.3f} (1 sigma), tolerance 0.500" in out
    )
    assert "prediction +- its error sigma" in out and "overall: " in out


def test_not_a_checkpoint_is_one_line(capsys, tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_text("hello")
    code, _, err = run_cli(capsys, "check", "--checkpoint", junk, "--left", LEFT, "--right", RIGHT)
    assert_one_line_error(code, err, "junk.pt", "not a CalQNet checkpoint")


@pytest.mark.usefixtures("shared_data")
def test_pair_of_the_wrong_size_is_one_line(capsys, tmp_path_factory, kitti_ckpt):
    ckpt = trained_run(tmp_path_factory) / "best.pt"  # a 128x128 pinhole rig
    code, _, err = run_cli(capsys, "check", "--checkpoint", ckpt, "--left", LEFT, "--right", RIGHT)
    assert_one_line_error(code, err, "0000000005.png: image is 1392x512", "expects 128x128")
    code, _, err = run_cli(
        capsys, "check", "--checkpoint", kitti_ckpt, "--left", LEFT, "--right", EUROC_LEFT
    )
    assert_one_line_error(code, err, "1403715274312143104.png: image is 752x480")
    code, _, err = run_cli(capsys, "check", "--checkpoint", kitti_ckpt, "--left", LEFT)
    assert_one_line_error(code, err, "--left and --right, or --pairs")


@pytest.mark.parametrize("verb", ["check", "monitor"])
def test_judging_is_calq_check_alone(capsys, verb):
    """calq-train has no check / monitor of its own (one grammar: one verb, one CLI); its
    error names the verb in one line, exit code 2."""
    from calq_train.cli import main as train_main

    with pytest.raises(SystemExit) as info:
        train_main([verb, "--left", str(LEFT)])
    _, err = capsys.readouterr()
    assert info.value.code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("calq-train: error:") and verb in err


def test_console_script_exit_code(tmp_path):
    script = Path(sys.executable).with_name("calq-check")
    proc = subprocess.run(
        [str(script), "check", "--checkpoint", str(tmp_path / "nope.pt"), "--left", "l.png",
         "--right", "r.png"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"calq-check: error: {tmp_path / 'nope.pt'}: checkpoint not found"

"""The calq-check verbs in the one grammar: --json on monitor and reference, the calibration
options (--calib --format --units ...) on check, monitor, estimate and reference, --kind and
--max-frames on check; and calq-datagen frames / synth --json. On a small synthetic rig (the
KITTI 02/03 one at 464x172) rendered once per module."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import KITTI_ROOT
from test_cli_check import assert_one_line_error, run_cli

from calq_common.images import write_image
from calq_datagen.formats import write_json
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

SIZE = (464, 172)
DRIFT = [0.0, 0.0, 0.0, 0.05, 0.0, 0.0]  # about x: far beyond a pixel of rows


def _pairs(root: Path, renderer: StereoRenderer, right: StereoRenderer, calib) -> Path:
    for i in range(3):
        images = {"left": renderer.render(4 * i), "right": right.render(4 * i, "right")}
        for side, img in images.items():
            (root / side).mkdir(parents=True, exist_ok=True)
            write_image(root / side / f"f{i:02d}.png", img)
    write_json(root / "calibration.json", calib)
    return root


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    root = tmp_path_factory.mktemp("grammar")
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, seed=0)
    drifted = renderer.drifted(np.asarray(DRIFT))
    return {
        "good": _pairs(root / "good", renderer, renderer, calib),
        "drifted": _pairs(root / "drifted", renderer, drifted, calib),
    }


def test_monitor_json_is_one_object_instead_of_the_lines(capsys, rig):
    code, out, err = run_cli(capsys, "monitor", rig["drifted"], "--json")
    assert code == 0, err
    doc = json.loads(out)  # the whole of stdout: no frame lines
    assert doc["verdict"] == "recalibrate" and doc["frames"] >= 1 and not doc["interrupted"]
    assert doc["decisions"][0]["verdict"] == "recalibrate" and doc["plot"] is None
    assert doc["method"].startswith("geometric")


def test_calibration_options_on_check_monitor_and_estimate(capsys, rig):
    calib = ["--calib", rig["good"] / "calibration.json", "--format", "json", "--units", "m"]
    code, out, err = run_cli(capsys, "check", "--pairs", rig["good"], *calib, "--json")
    assert code == 0, err
    assert json.loads(out)["verdict"] in ("valid", "uncertain")
    code, out, err = run_cli(capsys, "monitor", rig["good"], *calib, "--json", "--max-frames", 1)
    assert code == 0 and json.loads(out)["frames"] == 1, err
    code, out, err = run_cli(capsys, "estimate", "--pairs", rig["drifted"], *calib, "--json")
    assert code == 0 and json.loads(out)["verdict"] == "recalibrate", err
    code, _, err = run_cli(capsys, "check", "--pairs", rig["good"], *calib[:2], "--units", "mm")
    assert_one_line_error(code, err, "calq JSON is always in metres")
    code, _, err = run_cli(capsys, "check", "--pairs", rig["good"], *calib[:2], "--format", "x")
    assert_one_line_error(code, err, "--format", "'x' is not one of")


def test_check_kind_and_max_frames(capsys, rig):
    code, out, err = run_cli(
        capsys, "check", "--pairs", rig["drifted"], "--kind", "folder", "--all", "--json",
        "--max-frames", 2,
    )  # fmt: skip
    assert code == 0, err
    assert len(json.loads(out)["frames"]) == 2
    one = ["--left", "l.png", "--right", "r.png"]
    code, _, err = run_cli(capsys, "check", *one, "--kind", "kitti")
    assert_one_line_error(code, err, "--kind needs --pairs")
    code, _, err = run_cli(capsys, "check", "--pairs", rig["good"], "--max-frames", 0)
    assert_one_line_error(code, err, "--max-frames: expected a positive integer")


def test_reference_json(capsys, rig, tmp_path):
    calib = ["--calib", rig["good"] / "calibration.json"]
    ref = tmp_path / "ref.json"
    code, out, err = run_cli(
        capsys, "reference", *calib, "--pairs", rig["good"], "--out", ref, "--json"
    )
    assert code == 0, err
    doc = json.loads(out)
    assert doc["reference"] == str(ref) and doc["frames"] == 3 and doc["matches"] >= 100
    assert ref.is_file()


def _datagen(capsys, *args) -> tuple[int, str, str]:
    from calq_datagen.cli import main

    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


@pytest.mark.usefixtures("shared_data")
def test_frames_json(capsys):
    code, out, err = _datagen(capsys, "frames", KITTI_ROOT, "--kind", "kitti", "--json")
    assert code == 0, err
    doc = json.loads(out)
    assert doc["kind"] == "kitti" and doc["pairs"] == sum(s["pairs"] for s in doc["sequences"])
    assert doc["split"]["train"] + doc["split"]["test"] == doc["pairs"] and doc["calibrated"]


def test_synth_json_and_overwrite(capsys, tmp_path):
    args = ["synth", "--out", tmp_path / "s", "--frames", 2, "--render-size", "116x43", "--json"]
    code, out, err = _datagen(capsys, *args)
    doc = json.loads(out)
    assert code == 0 and not doc["reused"] and doc["size"] == [116, 43], err
    code, out, _ = _datagen(capsys, *args)
    assert code == 0 and json.loads(out)["reused"]
    code, out, _ = _datagen(capsys, *args, "--overwrite", "--no-progress")
    assert code == 0 and not json.loads(out)["reused"]

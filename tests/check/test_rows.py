"""The geometric estimator in ``check`` and ``monitor``: a synthetic rig whose right camera is
rotated by 0.05 rad about x is judged recalibrate (issue 24 section 3: a network called it
valid), an undrifted one is not; one line per frame, the stop at the decision, --max-frames,
--continuous, Ctrl-C, bad frames skipped and counted, a still scene's repeats adding no rows,
a reference, --rectified, the plot, and the estimator beside a network never letting it say
valid against a measured row error.

The rig is the synthetic (KITTI 02/03) one scaled to 464x172, rendered by ``StereoRenderer``:
its stored calibration is undrifted, the drifted right images come from
``renderer.drifted(d)`` (17 px of rows at this size: beyond the matcher's 8 px band)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest
from test_cli_check import assert_one_line_error, run_cli

from calq_check.aggregate import FrameSigmas, Rule
from calq_check.crosscheck import with_estimator
from calq_check.frames import StreamSource
from calq_check.monitor import check_pairs
from calq_check.plot import row_series
from calq_check.reference import RowReader
from calq_check.rowstream import RowMethod, RowSettings, RowWindow, check_rows
from calq_check.text import format_check
from calq_common.images import read_image, write_image
from calq_datagen.formats import write_json
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.synthetic.render import StereoRenderer, default_calibration, scale_calibration

SIZE = (464, 172)
FRAMES = 4
ROLL_X = np.array([0.0, 0.0, 0.0, 0.05, 0.0, 0.0])  # 0.05 rad about x: 50 px at 1392x512


def _write_pairs(root: Path, pairs, calib) -> Path:
    for i, (left, right) in enumerate(pairs):
        for side, img in (("left", left), ("right", right)):
            (root / side).mkdir(parents=True, exist_ok=True)
            write_image(root / side / f"f{i:02d}.png", img)
    write_json(root / "calibration.json", calib)
    return root


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """``good/`` and ``drifted/`` folders of FRAMES raw pairs with the stored (undrifted)
    calibration.json, and the calibration."""
    root = tmp_path_factory.mktemp("rows")
    calib = scale_calibration(default_calibration(), SIZE)
    renderer = StereoRenderer(calib, seed=0)
    drifted = renderer.drifted(ROLL_X)
    lefts = [renderer.render(4 * i) for i in range(FRAMES)]
    good = [(a, renderer.render(4 * i, "right")) for i, a in enumerate(lefts)]
    bad = [(a, drifted.render(4 * i, "right")) for i, a in enumerate(lefts)]
    return {
        "good": _write_pairs(root / "good", good, calib),
        "drifted": _write_pairs(root / "drifted", bad, calib),
        "calib": calib,
    }


def _frame_lines(out: str) -> list[str]:
    return [line for line in out.splitlines() if line.startswith("f0")]


def test_a_drifted_rig_is_recalibrate_and_an_undrifted_one_is_not(capsys, rig):
    """Issue 24 section 3's first bullet, on the default flow (no checkpoint)."""
    code, out, err = run_cli(capsys, "check", "--pairs", rig["drifted"])
    assert code == 0, err
    assert out.strip().endswith("overall: recalibrate"), out
    doc = json.loads(run_cli(capsys, "check", "--pairs", rig["drifted"], "--json")[1])
    assert doc["verdict"] == "recalibrate" and doc["estimator"]["verdict"] == "recalibrate"
    assert doc["estimator"]["misalignment_px"]["low"] > 10.0  # 17 px of rows at this size
    code, out, err = run_cli(capsys, "monitor", rig["drifted"], "--method", "geometric")
    assert code == 0, err
    assert "decided recalibrate after 1 frame (0 .. 0: f00 .. f00)" in out
    assert out.strip().endswith("overall: recalibrate")
    for argv in (["check", "--pairs", rig["good"]], ["monitor", rig["good"]]):
        code, out, err = run_cli(capsys, *argv)
        assert code == 0, err
        assert "recalibrate" not in out, out


def test_monitor_prints_one_line_per_frame_and_stops_at_the_decision(capsys, rig):
    code, out, err = run_cli(capsys, "monitor", rig["good"], "--max-misalignment-px", "5")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == "method: geometric estimator (lk row matches, no reference)"
    assert lines[1].startswith(f"calibration (the folder's calibration.json): {rig['good']}")
    (line,) = _frame_lines(out)  # decided valid at the first frame against 5 px
    assert line.startswith("f00  ") and " matches | 1 frame, " in line, line
    assert "vertical misalignment " in line and "(95 % " in line, line
    assert line.endswith(", tolerance 5.00 px: valid"), line
    assert "summary: 1 frame read" in out
    assert "decided valid after 1 frame (0 .. 0: f00 .. f00)" in out
    assert "depth error: needs a reference" in out and "drift (1 sigma): alpha " in out
    assert out.strip().endswith("overall: valid")


def test_monitor_max_frames_continuous_and_the_json_of_check(capsys, rig):
    # against 0.05 px the undrifted rig's frames stay uncertain (their intervals hold it)
    tight = ["--max-misalignment-px", "0.05"]
    code, out, _ = run_cli(capsys, "monitor", rig["good"], "--max-frames", "2", *tight)
    assert code == 0 and len(_frame_lines(out)) == 2
    assert "not decided: " in out and "(0 .. 1: f00 .. f01)" in out
    code, out, _ = run_cli(capsys, "monitor", rig["drifted"], "--continuous")
    assert code == 0 and len(_frame_lines(out)) == FRAMES
    for i in range(FRAMES):
        assert out.count(f"decided recalibrate after 1 frame ({i} .. {i}: ") == 2  # line + summary
    doc = json.loads(run_cli(capsys, "check", "--pairs", rig["good"], "--json", "--all")[1])
    assert doc["frames_read"] == FRAMES and doc["frames_used"] == FRAMES
    assert doc["estimator"]["frames"] == FRAMES
    assert {"drift", "misalignment_px", "depth_error", "verdict", "reasons"} <= set(
        doc["estimator"]
    )
    assert [r["index"] for r in doc["running"]] == list(range(FRAMES))
    assert doc["method"].startswith("geometric estimator")
    one = ["--left", rig["drifted"] / "left/f00.png", "--right", rig["drifted"] / "right/f00.png"]
    code, out, err = run_cli(capsys, "check", *one, "--calib", rig["drifted"] / "calibration.json")
    assert code == 0 and out.strip().endswith("overall: recalibrate"), err


def test_a_bad_frame_is_skipped_with_one_line_and_counted(capsys, rig, tmp_path):
    live = shutil.copytree(rig["good"], tmp_path / "live")
    (live / "left" / "f01.png").write_bytes(b"not a png")
    write_image(live / "right" / "f02.png", np.zeros((20, 30), np.uint8))  # another size
    code, out, err = run_cli(capsys, "monitor", live, "--continuous")
    assert code == 0, err
    lines = _frame_lines(out)
    assert len(lines) == FRAMES
    assert lines[1] == f"f01  skipped: {live / 'left' / 'f01.png'}: not a readable image " + (
        "(corrupt or unsupported format)"
    )
    assert lines[2].startswith("f02  skipped: ") and "image is 30x20" in lines[2]
    assert "(2 skipped)" in lines[3], lines[3]
    assert f"summary: {FRAMES} frames read (2 skipped: unreadable, of another size or blank)" in out
    doc = json.loads(run_cli(capsys, "check", "--pairs", live, "--json", "--all")[1])
    assert doc["skipped"] == 2 and doc["frames_used"] == FRAMES - 2
    assert doc["frames"][1]["skipped"].endswith(
        "not a readable image (corrupt or unsupported format)"
    )


def test_a_blank_frame_is_skipped_with_one_line_and_counted(capsys, rig, tmp_path):
    live = shutil.copytree(rig["good"], tmp_path / "blank")
    for side in ("left", "right"):
        write_image(live / side / "f01.png", np.full((SIZE[1], SIZE[0]), 90, np.uint8))
    code, out, err = run_cli(capsys, "monitor", live, "--continuous")
    assert code == 0, err
    lines = _frame_lines(out)
    assert lines[1].startswith("f01  skipped: f01") and "a blank or textureless view" in lines[1]
    assert f"summary: {FRAMES} frames read (1 skipped: unreadable, of another size or blank)" in out


def test_a_repeated_view_adds_no_rows(capsys, rig, tmp_path):
    """A parked rig: the same pair three times is one frame of rows (the estimator's
    covariance takes each frame's cells as independent: repeats would shrink it falsely)."""
    still = tmp_path / "still"
    for i in range(3):
        for side in ("left", "right"):
            (still / side).mkdir(parents=True, exist_ok=True)
            shutil.copy(rig["good"] / side / "f00.png", still / side / f"f{i:02d}.png")
    shutil.copy(rig["good"] / "calibration.json", still)
    code, out, err = run_cli(capsys, "monitor", still, "--max-misalignment-px", "0.05")
    assert code == 0, err
    lines = _frame_lines(out)
    assert "repeats the view: rows not added" in lines[1] and "repeats the view" in lines[2]
    assert "| 1 frame, " in lines[2] and "(2 repeats: rows not added)" in lines[2], lines[2]
    judged = [re.search(r"vertical misalignment [^:]*", line).group(0) for line in lines]
    assert judged[0] == judged[1] == judged[2]  # the estimate of the first frame, unchanged
    assert "(2 repeated a still view: their rows not added)" in out
    once = check_rows(
        RowMethod(RowSettings(tolerances={"misalignment_px": 0.01})), StreamSource(still)
    )
    assert once.estimate is not None and once.estimate.frames == 1


def test_ctrl_c_gives_the_summary_so_far(capsys, rig, monkeypatch):
    calls = []
    rows = RowMethod.rows

    def interrupted(self, *args):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return rows(self, *args)

    monkeypatch.setattr(RowMethod, "rows", interrupted)
    code, out, err = run_cli(capsys, "monitor", rig["good"], "--continuous")
    assert code == 130, err  # Ctrl-C: the summary so far, then exit 130
    assert len(_frame_lines(out)) == 1 and "summary: 1 frame read (interrupted)" in out


def test_a_reference_adds_the_depth_error_and_the_plot_shows_it(capsys, rig, tmp_path):
    calib = ["--calib", str(rig["good"] / "calibration.json")]
    ref = tmp_path / "ref.json"
    code, _, err = run_cli(capsys, "reference", *calib, "--pairs", rig["good"], "--out", ref)
    assert code == 0, err
    plot = tmp_path / "run.png"
    code, out, err = run_cli(
        capsys, "monitor", rig["drifted"], "--reference", ref, "--plot", plot, "--max-frames", "2"
    )
    assert code == 0, err
    assert f"reference {ref}" in out.splitlines()[0]
    assert "depth error " in _frame_lines(out)[0] and "tolerance 2.00 %" in _frame_lines(out)[0]
    assert out.strip().endswith(f"plot: {plot}")
    two = read_image(plot)
    code, _, err = run_cli(capsys, "monitor", rig["drifted"], "--plot", plot)
    assert code == 0, err
    one = read_image(plot)
    assert two.shape[0] > 1.8 * one.shape[0]  # a panel for depth_error as well
    assert not list(tmp_path.glob("*.tmp-*"))
    method = RowMethod(RowSettings(reference=ref))
    steps = check_rows(method, StreamSource(rig["drifted"]), None).steps
    series = row_series(steps, method.labels, method.tolerances)
    assert [s.label for s in series] == ["misalignment_px", "depth_error"]
    assert series[0].tolerance == 1.0 and series[0].low[0] > 10.0
    assert series[0].decided == (0,)


def test_rectified_pairs_are_taken_as_they_are(capsys, rig, tmp_path):
    reader = RowReader(rig["calib"])
    rect = tmp_path / "rect"
    for side in ("left", "right"):
        (rect / side).mkdir(parents=True)
    for i in range(2):
        pair = [read_image(rig["drifted"] / side / f"f{i:02d}.png") for side in ("left", "right")]
        for side, img in zip(("left", "right"), reader.rectify(*pair), strict=True):
            write_image(rect / side / f"f{i:02d}.png", img)
    # a rectified rig's calibration: the stored one's P1, P2 as pinholes (R = I, no distortion)

    r = stereo_rectify(rig["calib"], 0.0)
    K = np.asarray(r.P1[:, :3], np.float64)
    T = np.array([r.P2[0, 3] / r.P2[0, 0], 0.0, 0.0])

    flat = StereoCalibration(
        K, np.zeros(5), K, np.zeros(5), np.eye(3), T, SIZE, source="rectified rig"
    )
    write_json(rect / "calibration.json", flat)
    code, out, err = run_cli(capsys, "check", "--pairs", rect, "--rectified")
    assert code == 0, err
    assert "images already rectified" in out.splitlines()[0]
    assert out.strip().endswith("overall: recalibrate")


def test_one_line_errors(capsys, rig, tmp_path):
    code, _, err = run_cli(capsys, "monitor", rig["good"], "--method", "network")
    assert_one_line_error(code, err, "--method network needs --checkpoint")
    code, _, err = run_cli(capsys, "monitor", rig["good"], "--checkpoint", tmp_path / "x.pt",
                           "--method", "geometric")  # fmt: skip
    assert_one_line_error(code, err, "--checkpoint is a network's")
    code, _, err = run_cli(capsys, "monitor", rig["good"], "--checkpoint", tmp_path / "x.pt",
                           "--matcher", "sift")  # fmt: skip
    assert_one_line_error(code, err, "--matcher are the estimator's: --method geometric")
    code, _, err = run_cli(capsys, "check", "--pairs", rig["good"], "--rule", "paper")
    assert_one_line_error(code, err, "--rule paper judges WODE")
    bare = shutil.copytree(rig["good"], tmp_path / "bare")
    (bare / "calibration.json").unlink()
    code, _, err = run_cli(capsys, "monitor", bare)
    assert_one_line_error(code, err, "no stored calibration: give --calib")
    code, _, err = run_cli(capsys, "monitor", rig["good"], "--reference", tmp_path / "none.json")
    assert_one_line_error(code, err, "none.json")


class _Stub:
    """A network that always predicts WODE 0.1 with sigma 0.01: valid at the first frame."""

    labels = ("wode",)
    tolerances: ClassVar[dict[str, float]] = {"wode": 1.0}
    frame_sigmas = FrameSigmas({"wode": 0.01})
    description = "stub network"

    def resolve_calibration(self, calib):
        return calib

    def predict_frame(self, left, right, calib):
        return np.array([0.1]), left

    def warnings(self, used):
        return ()


def test_beside_a_network_the_estimator_never_lets_it_say_valid_against_measured_rows(rig):
    for folder, expected in (("drifted", "uncertain"), ("good", "valid")):
        window = RowWindow(RowMethod(RowSettings(tolerances={"misalignment_px": 5.0})))
        result = check_pairs(_Stub(), StreamSource(rig[folder]), rule=Rule(), companion=window)
        assert result.verdict == "valid" and len(result.frames) == 1
        combined = with_estimator(result, window)
        assert combined.verdict == expected, folder
        doc = combined.to_dict()
        assert doc["network_verdict"] == "valid" and doc["estimator"]["frames"] == 1
        assert doc["verdict"] == expected
        text = format_check(combined)
        assert text.endswith(
            f"overall: {expected}" + (" (look at more frames)" * (expected == "uncertain"))
        )
        why = [line for line in text.splitlines() if line.startswith("uncertain: ")]
        if expected == "uncertain":
            (line,) = why
            assert "the network says valid (WODE 0.100 +- 0.010 (1 sigma), tolerance 1.000)" in line
            assert "estimator on the same frames measures vertical misalignment" in line
            assert "above the tolerance 5.00 px" in line
        else:
            assert not why


def test_beside_a_network_the_estimator_takes_the_checkpoint_s_tolerance_unless_given():
    from calq_check.cli import row_method

    defaults = {"wode": 1.0, "misalignment_px": 0.5}
    none = {"max_misalignment_px": None, "max_depth_error": None, "max_wode": None}
    assert row_method(None, False, None, none, defaults).tolerances["misalignment_px"] == 0.5
    given = {**none, "max_misalignment_px": 2.0}
    assert row_method(None, False, None, given, defaults).tolerances["misalignment_px"] == 2.0
    assert row_method(None, False, None, none).tolerances == {
        "misalignment_px": 1.0,
        "depth_error": 0.02,
    }

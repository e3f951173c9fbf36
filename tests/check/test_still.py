"""A still scene: consecutive near-identical frames (a parked rig) count as one independent
frame for the sigma of the running median, and the output says so.

The real stream is EuRoC V1_01_easy's 40 consecutive pairs of a MAV standing still
(``euroc_stream``); the checkpoint is the tiny 128x128 run of train_support retargeted to the
EuRoC rig, with the stored per-k sigmas of test_monitor that decide at the third independent
frame (sigma 1000 for one or two, 1e-6 from three on)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import KITTI_ROOT, SHARED_DATA
from test_cli_check import run_cli
from train_support import trained_run

from calq_check.aggregate import FrameSigmas, Rule, RunningVerdict, StreamOptions, run_stream
from calq_check.check import Predictor
from calq_check.still import STILL_GREY_LEVELS, StillScene, grey_difference, thumbnail
from calq_train.checkpoint import load_checkpoint, update_checkpoint

EUROC_STREAM = SHARED_DATA / "euroc_stream"
DECIDES_AT_3 = {"wode": {1: 1000.0, 3: 1e-6}}
TOLERANCE = ["--max-wode", "100"]


def _frames(kind: str, root):
    from calq_datagen.sources import open_source

    return open_source(kind, root).frames()


@pytest.fixture(scope="module")
def euroc_ckpt(shared_data, tmp_path_factory):
    path = tmp_path_factory.mktemp("still") / "best.pt"
    shutil.copy(trained_run(tmp_path_factory) / "best.pt", path)
    data = load_checkpoint(path)["data"]
    calib = _frames("euroc", EUROC_STREAM)[0].calibration
    update_checkpoint(
        path, data={**data, "calibration": calib.to_json()}, sigma_frames=DECIDES_AT_3
    )
    return path


def test_a_parked_rig_is_one_view_a_driving_one_is_many(euroc_ckpt):
    p = Predictor.load(euroc_ckpt)
    frames = _frames("euroc", EUROC_STREAM)
    assert len(frames) == 40
    still, thumbs = StillScene(), []
    new = []
    for f in frames:
        _, seen = p.predict_frame(*f.load(), f.calibration)
        thumbs.append(thumbnail(seen))
        new.append(still.is_new_view(seen))
    assert new == [True] + [False] * 39
    apart = max(grey_difference(thumbs[0], t) for t in thumbs)
    assert 0 < apart < STILL_GREY_LEVELS  # the still scene's noise, below the threshold
    from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair

    driving, moving = StillScene(), []  # KITTI drive 0048 at 10 Hz
    for f in _frames("kitti", KITTI_ROOT):
        rect = rectify_pair(*f.load(), f.calibration, RectificationSpec((348, 128)))
        moving.append(driving.is_new_view(rect.left))
    assert moving == [True] * 5


def test_repeats_enter_the_median_but_not_the_n_of_the_sigma():
    running = RunningVerdict(["wode"], FrameSigmas({"wode": 0.5}), {"wode": 1.0}, Rule())
    for _ in range(5):
        est = running.add(np.array([0.2]), new_view=False)
    assert est.n == 5 and est.independent_frames == 1 and est.still
    assert est.judgements[0].sigma == 0.5 and est.verdict == "uncertain"
    est = running.add(np.array([0.25]), new_view=True)
    assert est.independent_frames == 2 and est.judgements[0].sigma < 0.5
    items = [("a", np.array([0.2]), True), ("b", np.array([0.2]), False), ("c", np.array([0.1]))]
    steps = list(run_stream(items, running, StreamOptions(False)))
    assert [s.new_view for s in steps] == [True, False, True]
    assert [s.estimate.independent_frames for s in steps] == [1, 1, 2]


def test_a_still_stream_does_not_decide_on_repeats_and_says_so(capsys, euroc_ckpt):
    code, out, err = run_cli(
        capsys, "monitor", EUROC_STREAM, "--kind", "euroc", "--checkpoint", euroc_ckpt,
        *TOLERANCE,
    )  # fmt: skip
    assert code == 0, err
    frames = [line for line in out.splitlines() if " | median of " in line]
    assert len(frames) == 40  # it decided at the third frame when repeats counted
    assert " | median of 40 (1 independent): " in frames[-1]
    assert "summary: 40 frames read" in out
    assert "not decided: uncertain over 40 frames, 1 independent (still scene)" in out
    assert "(a still scene counts once: more frames need the view to change)" in out
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", euroc_ckpt, "--pairs", EUROC_STREAM, "--kind",
        "euroc", *TOLERANCE,
    )  # fmt: skip
    assert "median over 40 pairs (" in out
    assert "not decided -- 40 frames, 1 independent (still scene):" in out
    code, out, _ = run_cli(
        capsys, "check", "--checkpoint", euroc_ckpt, "--pairs", EUROC_STREAM, "--kind",
        "euroc", "--json", "--max-frames", "5",
    )  # fmt: skip
    doc = json.loads(out)
    assert doc["frames_used"] == 5 and doc["independent_frames"] == 1 and doc["still_scene"]
    assert [r["new_view"] for r in doc["running"]] == [True, False, False, False, False]

"""``calq-check eval``: the sample's rig (crop and resize folded into P1, P2, exact), the metrics
in calq-train eval's keys, the verb end to end on a tiny drift-geometry synthetic dataset (both
files, the estimate ranks the true misalignment), and its one-line errors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

import calq_check.cli_eval  # noqa: F401  (adds the verb to calq_check.cli until VERB_MODULES does)
from calq_check.cli import main
from calq_check.geometric import RowData, RowRig
from calq_check.shards_eval import (
    SampleEstimate,
    ShardEvalOptions,
    evaluate_shards,
    sample_rig,
    shard_metrics,
)
from calq_check.verdict import tolerance_rule_metrics
from calq_datagen.geometry.crop import Crop, crop_and_resize
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.epipolar import RowMatches
from calq_datagen.geometry.harm import RectifiedRig
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.run.config import from_dict
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.synthetic.render import default_calibration
from calq_train.evaluate import regression_metrics
from calq_train.predictions import SplitColumns, write_predictions

PROG = "calq-check"
CROP = Crop(24, 88, 870, 320)  # the synthetic default's drift crop, full size 1392x512
OUTPUT = (696, 256)


def _project(rig: RectifiedRig, xy: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Right rectified pixels of left pixels ``xy`` at depths ``Z`` (section 10's chain)."""
    A = rig.P2[:, :3] @ rig.R2 @ rig.R_true @ rig.R1.T @ np.linalg.inv(rig.P1[:, :3])
    b = rig.P2[:, :3] @ (rig.R2 @ rig.T_true)
    p = Z[:, None] * (np.column_stack([xy, np.ones(len(xy))]) @ A.T) + b
    return p[:, :2] / p[:, 2:]


def _to_output(xy: np.ndarray, crop: Crop, size: tuple[int, int]) -> np.ndarray:
    """Full-size rectified pixels to the pixels of the crop resized to ``size`` (cv2.resize's
    pixel-area convention)."""
    s = np.array([size[0] / crop.w, size[1] / crop.h])
    return (xy - np.array([crop.x, crop.y]) + 0.5) * s - 0.5


@pytest.fixture(scope="module")
def full_rig():
    calib = default_calibration()
    return calib, stereo_rectify(calib, 0.0)


def test_sample_rig_smoke_and_shape(full_rig) -> None:
    calib, rect = full_rig
    g = sample_rig(calib, rect, CROP, OUTPUT)
    assert isinstance(g.rig, RowRig) and g.rig.rect.image_size == OUTPUT
    assert g.rig.rect.P1.shape == (3, 4) and g.rig.rect.P2.shape == (3, 4)
    assert g.sx == pytest.approx(0.8) and g.sy == pytest.approx(0.8)
    assert g.rig.baseline_m == pytest.approx(RowRig.of(calib, rect).baseline_m)


@pytest.mark.parametrize("output", [OUTPUT, (348, 128), (1000, 400)])
def test_a_points_row_offset_in_full_size_pixels_scales_exactly(full_rig, output) -> None:
    calib, rect = full_rig
    g = sample_rig(calib, rect, CROP, output)
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(300, 1100, 500), rng.uniform(110, 400, 500)])
    Z = rng.uniform(4.0, 60.0, 500)
    d = np.array([0.0, 0.01, 0.02, 0.002, 0.0005, 0.003])
    drifted = apply_disturbance(calib, d)
    right_full = _project(RectifiedRig.of(rect, drifted), xy, Z)
    # the sample's own P1, P2 project the same points where crop-and-resize puts them
    right_out = _project(RectifiedRig.of(g.rig.rect, drifted), _to_output(xy, CROP, output), Z)
    np.testing.assert_allclose(right_out, _to_output(right_full, CROP, output), atol=1e-9)
    dy_full = right_full[:, 1] - xy[:, 1]
    dy_out = right_out[:, 1] - _to_output(xy, CROP, output)[:, 1]
    np.testing.assert_allclose(dy_out, g.sy * dy_full, rtol=1e-12, atol=1e-10)
    # and the row model reads the same normalised offsets at either size
    full = RowData.of(RowMatches(xy, right_full), RowRig.of(calib, rect))
    out = RowData.of(RowMatches(_to_output(xy, CROP, output), right_out), g.rig)
    if output[0] / CROP.w == pytest.approx(output[1] / CROP.h):
        np.testing.assert_allclose(out.r, full.r, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(out.v, full.v, rtol=1e-9, atol=1e-12)


def test_sample_rig_folds_the_resize_of_an_image(full_rig) -> None:
    # a bright square at a full-size pixel comes out of crop-and-resize where the sample's P1
    # projects the point that the full-size P1 shows there
    calib, rect = full_rig
    img = np.zeros((512, 1392), np.uint8)
    img[300:310, 700:710] = 255
    small = crop_and_resize(img, CROP, OUTPUT).astype(np.float64)
    ys, xs = np.nonzero(small > 0)
    w = small[ys, xs]
    centre = np.array([np.sum(xs * w), np.sum(ys * w)]) / np.sum(w)
    X = 10.0 * np.linalg.solve(rect.P1[:, :3], np.array([704.5, 304.5, 1.0]))
    p = sample_rig(calib, rect, CROP, OUTPUT).rig.rect.P1[:, :3] @ X
    np.testing.assert_allclose(centre, p[:2] / p[2], atol=0.05)


def test_sample_rig_refuses_an_empty_crop(full_rig) -> None:
    calib, rect = full_rig
    with pytest.raises(ValueError, match="expected positive"):
        sample_rig(calib, rect, Crop(0, 0, 0, 10), OUTPUT)


def _estimates(values: list[float], verdicts: list[str]) -> list[SampleEstimate]:
    return [
        SampleEstimate(v, v - 0.1, v + 0.1, s, 0 if math.isnan(v) else 500, 1.0)
        for v, s in zip(values, verdicts, strict=True)
    ]


def test_shard_metrics_have_calq_train_evals_keys() -> None:
    truth = np.array([0.5, 0.8, 1.5, 3.0, 2.0])
    est = _estimates(
        [0.55, 0.75, 1.6, 2.9, math.nan],
        ["valid", "uncertain", "recalibrate", "recalibrate", "uncertain"],
    )
    m = shard_metrics(est, truth, tolerance=1.0, threshold=2.0)
    reg = regression_metrics(np.zeros(3), np.arange(3.0))
    assert set(reg) <= set(m) and set(reg) == set(m["labels"]["misalignment_px"])
    net = tolerance_rule_metrics(
        ["misalignment_px"], np.zeros((3, 1)), np.ones((3, 1)), {"misalignment_px": 0.1},
        {"misalignment_px": 1.0},
    )  # fmt: skip
    rule = m["tolerance_rule"]
    assert set(rule["labels"]["misalignment_px"]) == set(net["labels"]["misalignment_px"])
    assert set(rule["overall"]) == set(net["overall"])
    # numbers: over the 4 estimated samples; the one without an estimate is uncertain
    assert m["n"] == 4 and m["samples"] == 5 and m["not_estimated"] == 1
    assert m["spearman"] == pytest.approx(1.0)
    assert m["sigma"] == pytest.approx(np.std([0.05, -0.05, 0.1, -0.1]))
    r = rule["labels"]["misalignment_px"]
    assert r["decided"] == 3 and r["decided_share"] == pytest.approx(0.6)
    assert r["accuracy"] == pytest.approx(1.0)
    assert m["matches"]["too_few"] == 1 and m["matches"]["min"] == 0


# -- the verb on a tiny drift-geometry dataset ---------------------------------------------------


@pytest.fixture(scope="module")
def drift_shards(tmp_path_factory) -> Path:
    """4 synthetic frames at 696x256 (crop resized to 348x128), drift geometry, 12 truly
    drifted renders of the test frame spanning 0.8-7 px of rows (rotations about x up to 0.015
    rad)."""
    root = tmp_path_factory.mktemp("drift_eval")
    cfg = from_dict(
        {
            "name": "drift-eval",
            "source": {"kind": "synthetic", "root": str(root / "src"), "frames": 4,
                       "image_size": [696, 256]},
            "d_thr": [0.01, 0.01, 0.01, 0.01, 0.001, 0.004],
            "samples_per_frame": 1,
            "output_size": [348, 128],
            "split": {"ratio": 0.5, "seed": 0},
            "geometry": "drift",
            "labels": ["wode", "misalignment_px", "depth_error"],
            "drift_split": {"samples_per_frame": 12},
        }
    )  # fmt: skip
    generate(cfg, root / "out", RunOptions(workers=1))
    return root / "out"


def run_cli(capsys, *args: object) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(info.value.code or 0), out, err


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_eval_writes_both_files_and_ranks_the_drift(capsys, drift_shards, tmp_path) -> None:
    out = tmp_path / "eval"
    code, text, err = run_cli(
        capsys, "eval", "--shards", drift_shards, "--split", "drift", "--out", out, "--no-progress"
    )
    assert code == 0, err
    assert "misalignment_px" in text and "Spearman" in text
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"metrics.csv", "scatter.png", "predictions.csv"} <= {p.name for p in out.iterdir()}
    assert metrics["split"] == "drift" and metrics["samples"] == 12
    assert metrics["spearman"] > 0.8, metrics["spearman"]
    assert metrics["labels"]["misalignment_px"]["spearman"] == metrics["spearman"]
    rows = _rows(out / "predictions.csv")
    truth = np.array([float(r["true_misalignment_px"]) for r in rows])
    assert len(rows) == 12 and np.ptp(truth) > 3.0  # the drifts span a wide range
    pred = np.array([float(r["pred_misalignment_px"]) for r in rows])
    assert np.all(np.isfinite(pred)) and np.median(np.abs(pred - truth)) < 0.3
    assert {r["verdict"] for r in rows} <= {"valid", "uncertain", "recalibrate"}
    assert all(int(r["matches"]) >= 40 for r in rows)
    assert {r["wide_band"] for r in rows} <= {"0", "1"} and "wide band" in text


def test_eval_json_is_metrics_json(capsys, drift_shards, tmp_path) -> None:
    argv = ["eval", "--shards", drift_shards, "--split", "drift", "--out", tmp_path / "j"]
    code, text, err = run_cli(capsys, *argv, "--max-samples", 3, "--no-progress", "--json")
    assert code == 0, err
    doc = json.loads(text)
    assert doc["samples"] == 3 and doc == json.loads((tmp_path / "j" / "metrics.json").read_text())


def test_predictions_start_with_calq_train_evals_columns(drift_shards, tmp_path) -> None:
    evaluate_shards(drift_shards, tmp_path / "a", ShardEvalOptions(limit=3))
    theirs = tmp_path / "theirs.csv"
    columns = SplitColumns(np.array(["f0", "f1", "f2"]), None)
    write_predictions(theirs, columns, ["misalignment_px"], np.zeros((3, 1)), np.zeros((3, 1)))
    ours = (tmp_path / "a" / "predictions.csv").read_text().splitlines()
    head = theirs.read_text().splitlines()[0].split(",")
    assert ours[0].split(",")[: len(head)] == head and len(ours) == 4


def test_tolerance_is_in_full_size_pixels(drift_shards, tmp_path) -> None:
    # a tolerance far above every sample's misalignment calls each one valid, far below each
    # one recalibrate: the scale between the sample's pixels and full size is applied once
    for tol, verdict in ((100.0, "valid"), (0.01, "recalibrate")):
        options = ShardEvalOptions(tolerances={"misalignment_px": tol}, limit=4)
        evaluate_shards(drift_shards, tmp_path / str(tol), options)
        rows = _rows(tmp_path / str(tol) / "predictions.csv")
        assert {r["verdict"] for r in rows} == {verdict}


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--shards", "{missing}"], "manifest not found"),
        (["--shards", "{shards}", "--split", "sequence"], "has no samples (a pipeline's sequence"),
        (["--shards", "{shards}", "--split", "bogus"], "--split"),
        (["--shards", "{shards}", "--max-samples", "0"], "--max-samples"),
        (["--shards", "{shards}", "--band-px", "0"], "--band-px"),
    ],
)
def test_eval_errors_are_one_line_exit_2(capsys, drift_shards, tmp_path, args, needle) -> None:
    values = {"missing": tmp_path / "nope", "shards": drift_shards}
    argv = [a.format(**values) for a in args]
    code, _, err = run_cli(capsys, "eval", *argv, "--out", tmp_path / "o", "--no-progress")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith(PROG) and "error:" in lines[0] and needle in lines[0]
    assert "Traceback" not in err and not (tmp_path / "o").exists()

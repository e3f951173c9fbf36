"""``calq-datagen odometry`` end to end with ORB-SLAM3 on a small synthetic sequence.

Skipped, with the reason, where ``pyorbslam3`` (the optional extra ``slam``, Linux x86-64
wheels only) cannot be imported. The sequence is small (20 frames at 696x256, two disturbed
trials) to keep the test well under a minute.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from calq_datagen.cli import main
from calq_datagen.geometry.tolerance import labels_for
from calq_datagen.odometry.slam import slam_available
from calq_datagen.odometry.store import load_run

SLAM_OK, SLAM_WHY = slam_available()
pytestmark = pytest.mark.skipif(not SLAM_OK, reason=SLAM_WHY)

FRAMES = 20
SIZE = (696, 256)


@pytest.fixture(scope="module")
def synthetic_pipeline(tmp_path_factory) -> Path:
    """A 20-frame synthetic street (exact poses.txt) and a pipeline reading it as KITTI raw."""
    from calq_datagen.synthetic import render_sequence

    root = tmp_path_factory.mktemp("odometry_seq")
    render_sequence(root / "data", frames=FRAMES, seed=0, image_size=SIZE)
    pipeline = root / "odometry.yaml"
    pipeline.write_text(
        "name: odometry_ci\n"
        f"source: {{kind: kitti, root: {root / 'data'}, prefer: extract}}\n"
        "d_thr: 0.003\n"
        "samples_per_frame: 1\n"
    )
    return pipeline


def _cli(args: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as info:
        main(args)
    captured = capsys.readouterr()
    return int(info.value.code or 0), captured.out, captured.err


def test_odometry_two_trials_and_resume(synthetic_pipeline, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["odometry", str(synthetic_pipeline), "--trials", "2", "--d-thr", "0.003"]
    args += ["--workers", "2", "--out", str(out), "--no-progress"]
    code, stdout, stderr = _cli(args, capsys)
    assert code == 0, stderr
    assert "Spearman" in stdout
    with open(out / "trials.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["trial"]) for r in rows] == [0, 1, 2]
    for col in ("wode", "e_epi", "tracked", "tracked_fraction", "ate_rmse", "rpe", "path_length"):
        assert col in rows[0]
    u = rows[0]
    assert float(u["wode"]) == 0.0 and u["tracked"] == "1" and float(u["tracked_fraction"]) == 1.0
    assert float(u["ate_rmse"]) <= 0.01 * float(u["path_length"])
    assert float(u["path_length"]) > 10.0  # 2 s at 7-9 m/s
    assert all(float(r["wode"]) > 0 for r in rows[1:])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials"] == 3 and summary["frames"] == FRAMES
    assert set(summary["spearman"]) == {"wode", "e_epi", "misalignment_px", "depth_error"}
    assert float(u["misalignment_px"]) < 1e-9 and float(u["depth_error"]) < 1e-12
    assert all(float(r["misalignment_px"]) > 0 for r in rows[1:])
    assert summary["wode_vs_e_epi"]["successful_runs"]["n"] == 3 and "r(wode) - r(e_epi)" in stdout
    assert math.isclose(summary["ate_limit_m"], 0.01 * float(u["path_length"]), rel_tol=1e-4)
    for name in ("ate_vs_wode.png", "ate_vs_e_epi.png", "success_by_wode.png"):
        assert (out / name).stat().st_size > 1000
    vocabularies = list((synthetic_pipeline.parent / "data").rglob("calq-orbvoc-*.txt"))
    assert len(vocabularies) == 1  # cached next to the sequence
    stamps = {p: p.stat().st_mtime_ns for p in (out / "trials").glob("trial-*.json")}
    assert len([p for p in stamps if not p.name.endswith(".labels.json")]) == 3

    # Re-running resumes: no trial runs again, the table is the same.
    code, _, stderr = _cli(args, capsys)
    assert code == 0, stderr
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    with open(out / "trials.csv", newline="") as f:
        assert list(csv.DictReader(f)) == rows

    # Results written before the harm labels existed: a re-run recomputes them (and the
    # summary) from the stored disturbances, without running ORB-SLAM3 again.
    for p in stamps:
        if not p.name.endswith(".labels.json"):
            record = json.loads(p.read_text())
            del record["misalignment_px"], record["depth_error"]
            p.write_text(json.dumps(record))
    slam_files = {p: p.stat().st_mtime_ns for p in (out / "trials").glob("trial-*.*")}
    (out / "summary.json").unlink()
    code, _, stderr = _cli(args, capsys)
    assert code == 0, stderr
    assert {p: p.stat().st_mtime_ns for p in slam_files} == slam_files
    with open(out / "trials.csv", newline="") as f:
        assert list(csv.DictReader(f)) == rows
    run = load_run(out)
    for r in rows[1:]:
        d = np.array([float(r[k]) for k in ("x", "y", "z", "alpha", "beta", "gamma")])
        labels = labels_for(run.settings.calib, d, "paper", alpha=run.settings.alpha)
        assert float(r["misalignment_px"]) == pytest.approx(labels.misalignment_px, rel=1e-5)
        assert float(r["depth_error"]) == pytest.approx(labels.depth_error, rel=1e-5)
    again = json.loads((out / "summary.json").read_text())
    assert again["spearman"]["depth_error"] == summary["spearman"]["depth_error"]

    # Other settings in the same folder are refused, in one line.
    other = ["odometry", str(synthetic_pipeline), "--trials", "2", "--d-thr", "0.003"]
    code, _, stderr = _cli([*other, "--seed", "7", "--out", str(out), "--no-progress"], capsys)
    assert code == 2 and "other settings" in stderr and stderr.count("\n") == 1

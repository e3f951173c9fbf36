"""Odometry evaluation without ORB-SLAM3: vocabulary, settings, ground truth, evo, summary."""

from __future__ import annotations

import json
import math
import pickle
import re
import shutil
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_DATE, KITTI_SYNC

from calq_common.errors import CalqError, SourceError
from calq_common.images import read_image
from calq_datagen.geometry.tolerance import labels_for
from calq_datagen.odometry import groundtruth as gtm
from calq_datagen.odometry import vocabulary as voc
from calq_datagen.odometry.metrics import trajectory_errors
from calq_datagen.odometry.settings import OdometryError, OdometryRun, OdometrySettings
from calq_datagen.odometry.slam import (
    STATE_LOST,
    STATE_OK,
    STATE_RECENTLY_LOST,
    SlamRun,
    StereoRig,
    settings_text,
)
from calq_datagen.odometry.store import read_result, trial_path
from calq_datagen.odometry.trial import (
    TRIAL_GEOMETRY,
    sequence_path_length,
    trial_disturbance,
)

# -- vocabulary ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_docs(shared_data) -> list[np.ndarray]:
    paths = sorted((KITTI_SYNC / "image_02" / "data").glob("*.png"))[:3]
    return [voc.orb_descriptors(read_image(p), 500) for p in paths]


@pytest.fixture(scope="module")
def small_vocab(kitti_docs) -> voc.Vocabulary:
    return voc.build_vocabulary(kitti_docs, k=6, L=3, seed=0)


def test_orb_descriptors_shape(kitti_docs):
    for d in kitti_docs:
        assert d.dtype == np.uint8 and d.shape[1] == 32
        assert 400 <= len(d) <= 500


def test_vocabulary_tree_invariants(small_vocab, kitti_docs):
    v = small_vocab
    assert v.parent[0] == -1 and np.all(v.parent[1:] < np.arange(1, v.n_nodes))
    _, start = v._children_table()
    n_children = np.diff(start)
    assert np.array_equal(n_children == 0, v.is_leaf)  # leaves are exactly the childless nodes
    assert n_children.max() <= v.k
    assert np.all(v.weights[~v.is_leaf] == 0) and np.all(v.weights[v.is_leaf] >= 0)
    depth = np.zeros(v.n_nodes, int)
    for i in range(1, v.n_nodes):
        depth[i] = depth[v.parent[i]] + 1
    assert depth.max() == v.L
    words = v.transform(np.concatenate(kitti_docs))
    assert np.all(v.is_leaf[words])
    # Three documents: a word seen in all of them weighs log(3/3) = 0, in one log(3).
    assert np.isclose(v.weights[v.is_leaf].max(), math.log(3))


def test_hamming_median_is_bitwise_majority():
    rows = np.array([[0b1010_0000] + [0] * 31, [0b1000_0001] + [0] * 31, [0b1110_0001] + [0] * 31])
    med = voc._majority(np.unpackbits(rows.astype(np.uint8), axis=1))
    assert med.view(np.uint8)[0] == 0b1010_0001 and not med.view(np.uint8)[1:].any()
    a = voc._packed(rows.astype(np.uint8))
    assert voc._hamming(a, a[[0]]).ravel().tolist() == [0, 2, 2]


def test_kmedians_separates_two_clusters():
    rng = np.random.default_rng(1)
    base = rng.integers(0, 256, (2, 32), dtype=np.uint8)
    noisy = []
    for b in base:
        bits = np.unpackbits(np.tile(b, (50, 1)), axis=1)
        flip = rng.random(bits.shape) < 0.05
        noisy.append(np.packbits(bits ^ flip, axis=1))
    desc = np.concatenate(noisy)
    centres, labels = voc._kmedians(
        voc._packed(desc), np.unpackbits(desc, axis=1), 2, np.random.default_rng(0)
    )
    assert len(set(labels[:50])) == 1 and len(set(labels[50:])) == 1 and labels[0] != labels[50]
    got = {tuple(c.view(np.uint8)) for c in centres}
    assert got == {tuple(b) for b in base}  # the majority recovers the noiseless centres


def test_vocabulary_text_round_trip(small_vocab, tmp_path):
    path = voc.write_vocabulary(tmp_path / "v.txt", small_vocab)
    text = path.read_text()
    assert text.splitlines()[0] == "6 3 0 0" and not text.endswith("\n")
    first = text.splitlines()[1].split()
    assert len(first) == 35 and first[0] == "0"
    back = voc.read_vocabulary(voc.check_vocabulary(path))
    assert np.array_equal(back.parent, small_vocab.parent)
    assert np.array_equal(back.descriptors, small_vocab.descriptors)
    assert np.array_equal(back.is_leaf, small_vocab.is_leaf)
    assert np.allclose(back.weights, small_vocab.weights, rtol=1e-5, atol=1e-6)


def test_build_vocabulary_rejects_bad_parameters():
    with pytest.raises(voc.VocabularyError, match="k=1"):
        voc.build_vocabulary([np.zeros((50, 32), np.uint8)], k=1, L=2)
    with pytest.raises(voc.VocabularyError, match="at least k=10"):
        voc.build_vocabulary([np.zeros((3, 32), np.uint8)], k=10, L=2)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        (b"\x89PNG\r\n\x1a\n\x00\x00binary", "binary"),
        (b"%YAML:1.0\nCamera.fx: 700.0\n", "header 'k L scoring weighting'"),
        (b"30 6 0 0\n0 0 " + b"1 " * 32 + b"0", "out of DBoW2's range"),
        (b"10 6 0 0\n0 0 1 2 3 0", "35 fields"),
        (b"10 6 0 0\n5 0 " + b"1 " * 32 + b"0", "parent id below 1"),
        (b"10 6 0 0\n0 0 " + b"300 " * 32 + b"0", "bytes 0..255"),
        (b"10 6 0 0\n", "no node lines|found none"),
    ],
)
def test_check_vocabulary_rejects_non_vocabularies(tmp_path, content, match):
    p = tmp_path / "not_a_vocabulary.txt"
    p.write_bytes(content)
    with pytest.raises(voc.VocabularyError, match=match) as info:
        voc.check_vocabulary(p)
    assert isinstance(info.value, CalqError)
    assert str(p) in str(info.value) and "\n" not in str(info.value)


def test_check_vocabulary_missing_file(tmp_path):
    with pytest.raises(voc.VocabularyError, match="not found"):
        voc.check_vocabulary(tmp_path / "ORBvoc.txt")


def test_ensure_vocabulary_caches_and_skips_read_only(tmp_path, shared_data):
    frames = [
        SimpleNamespace(frame_id=p.stem, path=p)
        for p in sorted((KITTI_SYNC / "image_02" / "data").glob("*.png"))
    ]
    calls = []

    def rectify(f):
        calls.append(f.frame_id)
        img = read_image(f.path)
        return img, img

    tree = voc.TreeParams(k=6, L=3)
    read_only = tmp_path / "ro"
    read_only.mkdir()
    read_only.chmod(0o555)
    out = tmp_path / "out"
    out.mkdir()
    p1 = voc.ensure_vocabulary(frames, rectify, "key", (read_only, out), tree)
    assert p1.parent == out and p1.name.startswith("calq-orbvoc-k6L3-")
    n = len(calls)
    p2 = voc.ensure_vocabulary(frames, rectify, "key", (read_only, out), tree)
    assert p2 == p1 and len(calls) == n  # cached: nothing recomputed
    p3 = voc.ensure_vocabulary(frames, rectify, "other", (read_only, out), tree)
    assert p3 != p1


# -- ORB-SLAM3 settings and run bookkeeping -------------------------------------------------


def test_settings_use_legacy_keys_with_reals():
    P1 = np.array([[721.5377, 0, 609.5593, 0], [0, 721.5377, 172.854, 0], [0, 0, 1, 0]])
    P2 = P1.copy()
    P2[0, 3] = -721.5377 * 0.5372
    rig = StereoRig.from_projections(P1, P2, (1242, 375), fps=10.0)
    assert math.isclose(rig.baseline_m, 0.5372)
    text = settings_text(rig)
    assert "File.version" not in text and 'Camera.type: "PinHole"' in text
    fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    for key in ("Camera.fx", "Camera.fy", "Camera.cx", "Camera.cy", "Camera.k1", "Camera.p2"):
        assert fs.getNode(key).isReal(), key
    assert math.isclose(fs.getNode("Camera.bf").real(), 721.5377 * 0.5372, rel_tol=1e-9)
    assert fs.getNode("ThDepth").isReal() and fs.getNode("ORBextractor.nFeatures").isInt()
    assert fs.getNode("Camera.RGB").isInt()


def _run(states: list[int]) -> SlamRun:
    n = len(states)
    return SlamRun(np.arange(n) * 0.1, np.array(states), np.zeros((n, 4, 4)), np.zeros(n), 1.0)


def test_slam_run_tracked_to_end():
    ok, rl, lost = STATE_OK, STATE_RECENTLY_LOST, STATE_LOST
    assert _run([ok] * 5).tracked_to_end and _run([ok] * 5).tracked_fraction == 1.0
    r = _run([ok, ok, rl, ok, ok])  # recovered in the same map
    assert r.tracked_to_end and r.tracked_fraction == 0.8
    r = _run([ok, ok, lost, ok, ok])  # a new map after LOST: the run failed at frame 2
    assert not r.tracked_to_end and r.first_lost == 2
    assert not _run([ok, ok, ok, rl]).tracked_to_end  # not OK at the end
    assert _run([1, ok, ok]).first_lost == 0  # not initialised at the first frame


# -- ground truth -------------------------------------------------------------------------


def _frame(left: Path, right: Path | None = None, t: float = 0.0):
    return SimpleNamespace(
        frame_id=left.stem, left_path=left, right_path=right or left, timestamp=t
    )


def test_euroc_ground_truth(shared_data):
    imgs = sorted((EUROC_V101 / "mav0" / "cam0" / "data").glob("*.png"))
    gt = gtm.load_ground_truth([_frame(p) for p in imgs])
    assert gt.kind == "euroc" and gt.T_world_cam.shape == (999, 4, 4)
    assert np.allclose(np.diff(gt.frame_times), 0.5, atol=1e-6)
    # The row at the first image time (1403715274312143104 ns) holds p and q exactly.
    i = int(np.argmin(np.abs(gt.times - gt.frame_times[0])))
    assert abs(gt.times[i] - gt.frame_times[0]) < 1e-9
    T_body_cam = gtm._euroc_T_BS(EUROC_V101 / "mav0" / "cam0" / "sensor.yaml")
    T_world_body = gt.T_world_cam[i] @ np.linalg.inv(T_body_cam)
    assert np.allclose(T_world_body[:3, 3], [0.878703, 2.142317, 0.947242], atol=1e-6)
    R = T_world_body[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_poses_txt_ground_truth_by_frame_number(tmp_path):
    drive = tmp_path / "2011_09_26_drive_0001_extract"
    (drive / "image_02" / "data").mkdir(parents=True)
    lines = []
    for i in range(6):
        T = np.eye(4)[:3]
        T[2, 3] = 0.5 * i
        lines.append(" ".join(f"{v:.6e}" for v in T.ravel()))
    (drive / "poses.txt").write_text("\n".join(lines) + "\n")
    frames = [_frame(drive / "image_02" / "data" / f"{i:010d}.png", t=0.1 * i) for i in (2, 3, 5)]
    gt = gtm.load_ground_truth(frames)
    assert gt.kind == "poses.txt" and np.allclose(gt.T_world_cam[:, 2, 3], [1.0, 1.5, 2.5])
    assert np.allclose(gt.frame_times, [0.2, 0.3, 0.5])
    assert math.isclose(sequence_path_length(gt), 1.5)
    (drive / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(SourceError, match="expected 12 numbers"):
        gtm.load_ground_truth(frames)


def test_oxts_mercator_step_north():
    # 1e-5 degrees of latitude at the first latitude is R * 1e-5 * pi / 180 = 1.1132 m north.
    oxts = np.array([[49.0, 8.4, 110.0, 0, 0, 0], [49.00001, 8.4, 110.5, 0, 0, np.pi / 2]])
    T = gtm.oxts_to_poses(oxts)
    assert np.allclose(T[0], np.eye(4))
    assert np.allclose(T[1, :3, 3], [0.0, 1.11319, 0.5], atol=1e-4)
    assert np.allclose(T[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


@pytest.mark.parametrize(
    "drive_name", ["2011_09_26_drive_0048_sync", "2011_09_26_drive_0048_extract"]
)
def test_kitti_oxts_ground_truth(tmp_path, shared_data, drive_name):
    date = tmp_path / "2011_09_26"
    drive = date / drive_name
    (drive / "image_02" / "data").mkdir(parents=True)
    (drive / "oxts" / "data").mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        shutil.copy(KITTI_DATE / name, date / name)
    stamps = ["2011-09-26 14:14:10.900000000", "2011-09-26 14:14:11.000000000"]
    (drive / "oxts" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    (drive / "image_02" / "timestamps.txt").write_text(
        "2011-09-26 14:14:10.905000000\n2011-09-26 14:14:11.004000000\n"
    )
    row = "49.0 8.4 110.0 0.0 0.0 0.3 " + " ".join(["0"] * 24)
    (drive / "oxts" / "data" / "0000000000.txt").write_text(row)
    (drive / "oxts" / "data" / "0000000001.txt").write_text(row.replace("49.0 ", "49.00001 ", 1))
    frames = [_frame(drive / "image_02" / "data" / f"{i:010d}.png") for i in range(2)]
    gt = gtm.load_ground_truth(frames)
    assert gt.kind == "kitti-oxts" and np.allclose(
        gt.frame_times - gt.times, [0.005, 0.004], atol=1e-6
    )
    T_cam_imu = gtm._T_cam_imu(date, "02", drive_name.endswith("_sync"))
    T_world_imu = gt.T_world_cam @ T_cam_imu
    assert np.allclose(T_world_imu[1, :3, 3] - T_world_imu[0, :3, 3], [0, 1.11319, 0], atol=1e-4)
    # The camera looks forward: its optical axis (z) is the IMU's x axis (forward), yaw 0.3.
    z_world = gt.T_world_cam[0, :3, 2]
    assert np.allclose(z_world, [math.cos(0.3), math.sin(0.3), 0.0], atol=0.03)
    assert math.isclose(sequence_path_length(gt), 1.11319, rel_tol=1e-3)


def test_no_ground_truth_names_the_sequence(shared_data):
    frames = [_frame(p) for p in sorted((KITTI_SYNC / "image_02" / "data").glob("*.png"))]
    with pytest.raises(SourceError, match="no ground-truth poses") as info:
        gtm.load_ground_truth(frames)
    assert "2011_09_26_drive_0048_sync" in str(info.value)
    assert "poses.txt or oxts" in str(info.value)


# -- evo metrics --------------------------------------------------------------------------


def _circle_gt(n: int = 40) -> gtm.GroundTruth:
    t = np.arange(n) * 0.1
    T = np.tile(np.eye(4), (n, 1, 1))
    a = t * 0.2
    T[:, 0, 3], T[:, 2, 3] = 20 * np.sin(a), 20 * (1 - np.cos(a))
    T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = np.cos(a), np.sin(a), -np.sin(a), np.cos(a)
    return gtm.GroundTruth(t, T, t, "poses.txt", Path("poses.txt"), 1e-6)


def test_trajectory_errors_rigid_offset_is_zero():
    gt = _circle_gt()
    G = np.eye(4)
    G[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.4, 0.2]))[0]
    G[:3, 3] = [3.0, -1.0, 2.0]
    est = G @ gt.T_world_cam  # the SLAM world is another frame
    err = trajectory_errors(gt.frame_times, est, gt, rpe_delta=10)
    assert err.ate_rmse < 1e-9 and err.rpe < 1e-9 and err.matched == 40
    assert math.isclose(err.path_length, sequence_path_length(gt), rel_tol=1e-9)


def test_trajectory_errors_scale_error_and_gaps():
    gt = _circle_gt()
    est = gt.T_world_cam.copy()
    est[:, :3, 3] *= 1.05  # a 5 % baseline error scales a stereo trajectory
    est[30:] = np.nan  # lost after frame 30
    err = trajectory_errors(gt.frame_times, est, gt, rpe_delta=10)
    assert err.matched == 30 and 0.05 < err.ate_rmse < 1.0 and err.rpe > 0
    none = trajectory_errors(gt.frame_times, np.full_like(est, np.nan), gt)
    assert math.isnan(none.ate_rmse) and none.matched == 0


def test_trajectory_errors_of_a_frozen_estimate_is_nan():
    gt = _circle_gt()
    est = np.tile(np.eye(4), (40, 1, 1))  # ORB-SLAM3 predicting a pose it cannot update
    err = trajectory_errors(gt.frame_times, est, gt)
    assert math.isnan(err.ate_rmse) and math.isnan(err.rpe)


# -- the CLI's answers to bad input (no ORB-SLAM3 needed: checked before it runs) ----------


def _cli(args: list[str], capsys) -> tuple[int, str]:
    from calq_datagen.cli import main

    with pytest.raises(SystemExit) as info:
        main(args)
    return int(info.value.code or 0), capsys.readouterr().err


def _pipeline(tmp_path: Path, root: Path, prefer: str) -> Path:
    p = tmp_path / "pipeline.yaml"
    p.write_text(
        f"name: odo\nsource: {{kind: kitti, root: {root}, prefer: {prefer}}}\n"
        "d_thr: 0.003\nsamples_per_frame: 1\n"
    )
    return p


def test_cli_sequence_without_ground_truth(tmp_path, capsys, shared_data):
    pipeline = _pipeline(tmp_path, shared_data / "kitti", "sync")
    code, err = _cli(
        ["odometry", str(pipeline), "--trials", "1", "--d-thr", "0.003", "--out", str(tmp_path)],
        capsys,
    )
    assert code == 2 and err.count("\n") == 1
    assert "no ground-truth poses" in err and "2011_09_26_drive_0048_sync" in err


@pytest.fixture
def kitti_with_poses(tmp_path, shared_data) -> Path:
    """The 5 KITTI sync frames with a (made-up) poses.txt, in a writable copy."""
    date = tmp_path / "kitti" / "2011_09_26"
    shutil.copytree(KITTI_SYNC, date / KITTI_SYNC.name)
    shutil.copy(KITTI_DATE / "calib_cam_to_cam.txt", date)
    line = " ".join(f"{v:.1f}" for v in np.eye(4)[:3].ravel())
    (date / KITTI_SYNC.name / "poses.txt").write_text((line + "\n") * 5)
    return tmp_path / "kitti"


def test_cli_bad_vocabulary_file(tmp_path, capsys, kitti_with_poses):
    pipeline = _pipeline(tmp_path, kitti_with_poses, "sync")
    bad = tmp_path / "ORBvoc.txt"
    bad.write_text("this is not a vocabulary\n")
    args = ["odometry", str(pipeline), "--trials", "1", "--d-thr", "0.003"]
    code, err = _cli([*args, "--vocabulary", str(bad), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and err.count("\n") == 1
    assert str(bad) in err and "not an ORB vocabulary" in err
    code, err = _cli([*args, "--vocabulary", str(tmp_path / "none.txt"), "--out", "o"], capsys)
    assert code == 2 and "vocabulary file not found" in err


def test_cli_bad_d_thr(tmp_path, capsys, kitti_with_poses):
    pipeline = _pipeline(tmp_path, kitti_with_poses, "sync")
    code, err = _cli(
        ["odometry", str(pipeline), "--trials", "1", "--d-thr", "-1", "--out", str(tmp_path)],
        capsys,
    )
    assert code == 2 and err.count("\n") == 1 and "--d-thr" in err


# -- a trial's process dying -------------------------------------------------------------


@pytest.fixture
def fake_worker(tmp_path, monkeypatch):
    """Replace the trial worker by a module that behaves as told (segfault, stop, error)."""
    from calq_datagen.odometry import runner

    def install(body: str) -> None:
        (tmp_path / "fake_calq_worker.py").write_text(body)
        monkeypatch.setenv("PYTHONPATH", str(tmp_path))
        monkeypatch.setattr(runner, "_WORKER", "fake_calq_worker")

    return install


def _crashing_run(out: Path) -> OdometryRun:
    from calq_datagen.synthetic import default_calibration

    settings = OdometrySettings(
        calibration=default_calibration().to_json(include_source=False),
        d_thr=(0.002,) * 6,
        range_factor=1.5,
        seed=0,
        alpha=0.0,
        method="fast",
        frames=(),
        vocabulary="voc.txt",
    )
    (out / "trials").mkdir(parents=True)
    labels = {"wode": 0.8, "delta": 1e-5, "e_epi": 2.5, "e_epi_matches": 300.0}
    trial_path(out, 1, ".labels.json").write_text(json.dumps({**labels, "predicted_wode": None}))
    return OdometryRun(settings, _circle_gt())


def test_crashed_trial_is_a_failed_run(tmp_path, fake_worker):
    from calq_datagen.odometry.runner import run_in_process

    fake_worker("import os, signal\nos.kill(os.getpid(), signal.SIGSEGV)\n")
    run = _crashing_run(tmp_path)
    r = run_in_process(run, tmp_path, 1, timeout_s=60)
    assert r.status == "crashed" and not r.tracked and math.isnan(r.ate_rmse)
    assert r.wode == 0.8 and r.e_epi == 2.5 and math.isnan(r.predicted_wode)
    d = trial_disturbance(run.settings, 1)  # the harm labels: from the calibration and d alone
    labels = labels_for(run.settings.calib, d, TRIAL_GEOMETRY, alpha=run.settings.alpha)
    assert TRIAL_GEOMETRY == "paper"  # the trials rectify with the believed calibration
    assert (r.misalignment_px, r.depth_error) == (labels.misalignment_px, labels.depth_error)
    assert r.misalignment_px > 0
    assert r.path_length == pytest.approx(sequence_path_length(run.gt))
    back = read_result(tmp_path, 1, run.settings.key())  # recorded: a resume keeps it
    assert back is not None and back.to_dict() == r.to_dict()


def test_stopped_or_failing_trial_is_an_error(tmp_path, fake_worker):
    from calq_datagen.odometry.runner import run_in_process

    run = _crashing_run(tmp_path)
    fake_worker("import os, signal\nos.kill(os.getpid(), signal.SIGTERM)\n")
    with pytest.raises(OdometryError, match="stopped"):
        run_in_process(run, tmp_path, 1, timeout_s=60)
    assert read_result(tmp_path, 1, run.settings.key()) is None  # not recorded: tried again later
    fake_worker(
        "import sys\nfrom pathlib import Path\n"
        "p = Path(sys.argv[1]) / 'trials' / 'trial-0001.error.json'\n"
        'p.write_text(\'{"message": "left.png: image not found"}\')\nsys.exit(3)\n'
    )
    with pytest.raises(OdometryError, match=r"trial 1: left\.png: image not found"):
        run_in_process(run, tmp_path, 1, timeout_s=60)


# -- predicted WODE with a checkpoint -------------------------------------------------------


def test_trial_labels_with_a_checkpoint(shared_data, tmp_path_factory):
    """``--checkpoint``: CalQNet sees each evaluation frame prepared as ``calq-train check``
    does; its median is the trial's ``predicted_wode``, equal to the predictor's own median.
    The CLI's predictor pickles as its checkpoint (each trial's process loads it again)."""
    from conftest import KITTI_CALIB, KITTI_EXTRACT
    from train_support import kitti_run

    from calq_check.check import Predictor
    from calq_datagen.cli.odometry import CheckpointPredictor
    from calq_datagen.formats import load_calibration
    from calq_datagen.geometry.disturbance import apply_disturbance
    from calq_datagen.geometry.wode import wode_threshold
    from calq_datagen.odometry.evaluate import checkpoint_sigma
    from calq_datagen.odometry.settings import FrameRef
    from calq_datagen.odometry.trial import prediction_scale, trial_labels

    ckpt = kitti_run(tmp_path_factory) / "best.pt"
    calib = load_calibration(KITTI_CALIB)
    lefts = sorted((KITTI_EXTRACT / "image_02" / "data").glob("*.png"))[:3]
    frames = tuple(
        FrameRef(p.stem, str(p), str(KITTI_EXTRACT / "image_03" / "data" / p.name), 0.1 * i)
        for i, p in enumerate(lefts)
    )
    settings = OdometrySettings(
        calibration=calib.to_json(),
        d_thr=(0.05,) * 6,
        range_factor=1.5,
        seed=0,
        alpha=0.0,
        method="fast",
        frames=frames,
        vocabulary="unused",
        e_epi_frames=3,
        checkpoint=str(ckpt),
    )
    d = np.array([0.01, -0.02, 0.0, 0.02, 0.0, -0.01])
    wrapped = CheckpointPredictor.load(ckpt)
    labels = trial_labels(settings, d, wrapped)
    predictor = Predictor.load(ckpt)
    believed = predictor.resolve_calibration(apply_disturbance(calib, d))
    expected = []
    for f in frames:
        x_l, x_r = predictor.prepare(read_image(f.left), read_image(f.right), believed)
        expected.append(float(predictor.predict([x_l], [x_r])[0]))
    assert labels["predicted_wode"] == pytest.approx(float(np.median(expected)), abs=1e-6)
    assert labels["wode"] > 0 and labels["e_epi_matches"] > 0
    # what a trial's process gets: the same predictor, loaded again from the checkpoint
    again = pickle.loads(pickle.dumps(wrapped))
    assert isinstance(again, CheckpointPredictor) and again.checkpoint == ckpt.resolve()
    assert len(pickle.dumps(wrapped)) < 1000  # the path, not the weights
    assert trial_labels(settings, d, again) == labels
    # a run with a smaller d_thr than the network's: the prediction in this run's units
    assert wrapped.delta_thr is not None
    smaller = replace(settings, d_thr=(0.01,) * 6)
    scale = prediction_scale(wrapped, wode_threshold(calib, np.full(6, 0.01))[0])
    assert (
        scale == pytest.approx(wrapped.delta_thr / wode_threshold(calib, np.full(6, 0.01))[0])
        and scale > 5.0
    )  # delta grows about with d^2
    small = trial_labels(smaller, d, wrapped)
    assert small["predicted_wode"] == pytest.approx(scale * labels["predicted_wode"], rel=1e-6)
    assert small["wode"] == pytest.approx(scale * labels["wode"], rel=1e-6)  # the same units
    sigma, source = checkpoint_sigma(OdometryRun(smaller, _circle_gt(), wrapped), wrapped)
    assert sigma == pytest.approx(scale * wrapped.sigma) and "from its d_thr" in source
    assert math.isnan(trial_labels(settings, d)["predicted_wode"])


def test_missing_checkpoint_is_one_line(tmp_path, capsys, kitti_with_poses):
    pipeline = _pipeline(tmp_path, kitti_with_poses, "sync")
    args = ["odometry", str(pipeline), "--trials", "1", "--d-thr", "0.003"]
    missing = str(tmp_path / "none.pt")
    code, err = _cli([*args, "--checkpoint", missing, "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "none.pt: checkpoint file not found" in err and err.count("\n") == 1


def test_odometry_package_imports_nothing_from_calq_train():
    """The CLI hands the predictor in: importing every odometry module loads no calq_train
    (nor torch), and no module names it."""
    import subprocess
    import sys

    package = Path(__file__).resolve().parents[2] / "calq_datagen" / "odometry"
    names = sorted(p.stem for p in package.glob("*.py") if p.stem != "__init__")
    code = (
        "import importlib, sys\n"
        f"for n in {names!r}: importlib.import_module('calq_datagen.odometry.' + n)\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('calq_train', 'torch')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    imports = re.compile(r"^\s*(from|import)\s+calq_train\b", re.M)
    assert not [p.name for p in package.glob("*.py") if imports.search(p.read_text())]

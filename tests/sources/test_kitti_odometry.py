"""KITTI odometry (issue [3/7] section 1): both calib.txt layouts, both folder layouts, the
identity rectification of a rectified rig, and the pipelines of the two shared excerpts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT, SHARED_DATA

from calq_common.errors import CalibrationError, SourceError
from calq_common.images import read_image
from calq_datagen.formats import detect_format, load_calibration
from calq_datagen.sources import open_source

pytestmark = pytest.mark.usefixtures("shared_data")
ODOMETRY = SHARED_DATA / "kitti_odometry"
# sequence: (f, P1[0, 3], image size) as the data README states them
EXPECTED = {
    "KITTI_sequence_1": (707.0912, -379.8145, (1226, 370)),
    "KITTI_sequence_2": (718.856, -386.1448, (1241, 376)),
}


def _labelled(seq: str, folder: Path) -> Path:
    """The excerpt's numbers in the official layout: P0: .. P3:, Tr:."""
    rows = np.loadtxt(ODOMETRY / seq / "calib.txt")
    lines = [f"P{i}: " + " ".join(f"{v:.12e}" for v in rows[min(i, 1)]) for i in range(4)]
    lines.append("Tr: " + " ".join(["1 0 0 0 0 1 0 0 0 0 1 0"]))
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "calib.txt").write_text("\n".join(lines) + "\n")
    return folder / "calib.txt"


@pytest.mark.parametrize("seq", sorted(EXPECTED))
def test_both_calib_txt_layouts_load_exactly(seq: str, tmp_path: Path) -> None:
    f, p1, size = EXPECTED[seq]
    unlabelled = ODOMETRY / seq / "calib.txt"
    labelled = _labelled(seq, tmp_path / "odd-name")
    labelled = labelled.rename(labelled.with_name("rig.txt"))  # recognised by content
    for path, image_size in ((unlabelled, None), (labelled, size)):
        assert detect_format(path) == "kitti_odometry"
        c = load_calibration(path, image_size=image_size)
        assert c.K_left[0, 0] == f and c.K_left[1, 1] == f
        assert c.T_right_left[0] == pytest.approx(p1 / f, abs=1e-15)
        assert c.baseline_m == pytest.approx(-p1 / f, abs=1e-15)
        assert c.image_size == size  # the excerpt's: read from image_l/
        assert np.array_equal(c.R_right_left, np.eye(3)) and not np.any(c.D_left)


def test_a_calib_txt_without_images_needs_a_size(tmp_path: Path) -> None:
    path = _labelled("KITTI_sequence_1", tmp_path)
    with pytest.raises(CalibrationError, match="no image size"):
        load_calibration(path)
    path.write_text("P0: 1 2 3\nP1: 4 5 6\n")
    with pytest.raises(CalibrationError, match="12 finite numbers"):
        load_calibration(path, format="kitti_odometry", image_size=(10, 10))


@pytest.mark.parametrize("seq", sorted(EXPECTED))
def test_the_excerpts_give_51_pairs_paired_by_name(seq: str) -> None:
    frames = open_source("kitti_odometry", ODOMETRY, sequences=[seq]).frames()
    assert len(frames) == 51
    assert all(f.left_path.name == f.right_path.name for f in frames)
    assert frames[10].timestamp == pytest.approx(1.0)
    assert frames[0].calibration.image_size == EXPECTED[seq][2]


def test_the_official_layout_with_times(tmp_path: Path) -> None:
    seq = tmp_path / "sequences" / "04"
    for src, dst in (("image_l", "image_0"), ("image_r", "image_1")):
        (seq / dst).mkdir(parents=True)
        for i in range(3):
            name = f"{i:06d}.png"
            (seq / dst / name).symlink_to(ODOMETRY / "KITTI_sequence_1" / src / name)
    _labelled("KITTI_sequence_1", seq)
    (seq / "times.txt").write_text("0.0\n0.103\n0.207\n")
    frames = open_source("kitti_odometry", tmp_path).frames()
    assert [f.frame_id for f in frames] == ["04/000000", "04/000001", "04/000002"]
    assert [f.timestamp for f in frames] == [0.0, 0.103, 0.207]
    with pytest.raises(SourceError, match="no KITTI odometry sequence"):
        open_source("kitti_odometry", tmp_path / "sequences" / "04" / "image_0").frames()


def test_a_rectified_rig_rectifies_to_its_own_images(tmp_path: Path) -> None:
    """Rectifying an excerpt pair with a zero disturbance at its own size is the identity."""
    from calq_datagen.cli import main

    seq = ODOMETRY / "KITTI_sequence_1"
    args = [
        "rectify",
        "--calib",
        str(seq / "calib.txt"),
        "--left",
        str(seq / "image_l/000007.png"),
        "--right",
        str(seq / "image_r/000007.png"),
        "--out",
        str(tmp_path),
    ]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code in (0, None)
    for out, src in (("left.png", "image_l"), ("right.png", "image_r")):
        assert np.array_equal(read_image(tmp_path / out), read_image(seq / src / "000007.png"))


@pytest.mark.parametrize("seq", ["1", "2"])
def test_the_pipelines_of_the_excerpts_generate(seq: str, tmp_path: Path, monkeypatch) -> None:
    from calq_datagen.cli import main
    from calq_datagen.shards import ShardReader

    monkeypatch.chdir(REPO_ROOT)
    out = tmp_path / "shards"
    args = [
        "generate",
        f"kitti_odometry_{seq}",
        "--data-root",
        str(ODOMETRY),
        "--out",
        str(out),
        "--max-frames",
        "5",
        "--samples-per-frame",
        "2",
        "--no-progress",
    ]
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code in (0, None)
    shards = sorted((out / "train").glob("*.h5"))
    reader = ShardReader(shards[0])
    assert reader.geometry == "drift" and len(reader) > 0


def test_a_folder_source_takes_the_names_of_its_image_folders(tmp_path: Path) -> None:
    from calq_common.errors import ConfigError
    from calq_datagen.run.config import load_config

    seq = ODOMETRY / "KITTI_sequence_2"
    frames = open_source("folder", seq, cameras=("image_l", "image_r")).frames()
    assert len(frames) == 51 and frames[0].calibration.image_size == (1241, 376)
    text = f"""name: own_rig
source: {{kind: folder, root: {seq}, left: image_l, right: image_r}}
d_thr: 0.05
samples_per_frame: 1
"""
    (tmp_path / "p.yaml").write_text(text)
    cfg = load_config(tmp_path / "p.yaml")
    assert len(open_source(cfg.source.kind, cfg.source.root, **cfg.source.options()).frames()) == 51
    (tmp_path / "q.yaml").write_text(text.replace("kind: folder", "kind: kitti_odometry"))
    with pytest.raises(ConfigError, match=r"unknown key source\.'left'"):
        load_config(tmp_path / "q.yaml")


def test_the_poses_feed_the_odometry_ground_truth() -> None:
    from calq_datagen.odometry.groundtruth import load_ground_truth

    frames = open_source("kitti_odometry", ODOMETRY, sequences=["KITTI_sequence_2"]).frames()
    gt = load_ground_truth(frames[:20])
    assert gt.kind == "kitti-odometry" and gt.T_world_cam.shape == (20, 4, 4)
    assert np.allclose(gt.T_world_cam[0], np.eye(4), atol=1e-6)  # poses of the first frame
    travelled = np.linalg.norm(gt.T_world_cam[19][:3, 3] - gt.T_world_cam[0][:3, 3])
    assert 10 < travelled < 40  # about 1 m per frame (the data README)
    # sequence 1's file ends without a newline (50 line breaks, 51 poses): all frames have one
    one = open_source("kitti_odometry", ODOMETRY, sequences=["KITTI_sequence_1"]).frames()
    assert load_ground_truth(one).T_world_cam.shape == (51, 4, 4)

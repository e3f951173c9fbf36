"""Frame sources on the real excerpts and on tiny fake layouts: pairing, reports, errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import EUROC_ROOT, EUROC_V101, KITTI_CALIB, KITTI_EXTRACT, KITTI_ROOT, KITTI_SYNC

from calq_common.errors import CalibrationError, ConfigError, ImageError, SourceError
from calq_common.images import write_image
from calq_datagen.formats import load_calibration
from calq_datagen.sources import (
    EurocSource,
    FolderSource,
    KittiSource,
    open_source,
    source_options,
)
from calq_datagen.sources.base import pair_keys
from calq_datagen.sources.kitti import parse_timestamp, read_timestamps

pytestmark = pytest.mark.usefixtures("shared_data")

EXTRACT = "2011_09_26_drive_0048_extract"
SYNC = "2011_09_26_drive_0048_sync"
V1_STAMPS = [1403715274312143104 + k * 500_000_000 for k in range(6)]


# -- KITTI on the real excerpt ------------------------------------------------------------------


def test_kitti_finds_the_raw_extract_pairs_with_the_raw_calibration():
    source = KittiSource(KITTI_ROOT)
    frames = source.frames()
    assert [f.frame_id for f in frames] == [f"{EXTRACT}/{i:010d}" for i in range(5, 10)]
    assert {f.sequence for f in frames} == {EXTRACT}
    assert frames[0].calibration == load_calibration(KITTI_CALIB)
    assert frames[0].calibration.image_size == (1392, 512)
    assert frames[0].left_path == KITTI_EXTRACT / "image_02" / "data" / "0000000005.png"
    assert frames[0].right_path == KITTI_EXTRACT / "image_03" / "data" / "0000000005.png"
    assert source.report.pairs == 5 and source.report.unmatched == 0
    left, right = frames[0].load()
    assert left.shape == right.shape == (512, 1392, 3) and left.dtype == np.uint8


def test_kitti_sync_drive_uses_the_rectified_calibration():
    for source in (
        KittiSource(KITTI_ROOT, prefer="sync"),
        KittiSource(KITTI_ROOT, drives="*_sync"),
    ):
        frames = source.frames()
        assert [f.frame_id for f in frames] == [f"{SYNC}/{i:010d}" for i in range(5)]
        calib = frames[0].calibration
        assert calib == load_calibration(KITTI_CALIB, rectified=True)
        assert calib.image_size == (1242, 375)
        assert np.all(calib.D_left == 0) and np.allclose(calib.R_right_left, np.eye(3))
        assert frames[0].load()[0].shape == (375, 1242, 3)


def test_kitti_timestamps_pair_sync_frame_i_with_extract_frame_i_plus_5():
    raw = KittiSource(KITTI_ROOT).frames()
    rect = KittiSource(KITTI_ROOT, prefer="sync").frames()
    assert [f.timestamp for f in raw] == [f.timestamp for f in rect]
    stamps = read_timestamps(KITTI_EXTRACT / "image_02" / "timestamps.txt")
    assert len(stamps) == 28 and raw[0].timestamp == stamps[5]
    # golden: line 6 of the file reads 2011-09-26 14:14:10.911916288 (UTC)
    assert raw[0].timestamp == pytest.approx(1317046450.911916288, abs=1e-6)
    assert np.all(np.diff([f.timestamp for f in raw]) > 0.09)


def test_kitti_drive_selection_by_name_number_and_explicit_variants():
    assert {f.sequence for f in KittiSource(KITTI_ROOT, drives=["0048"]).frames()} == {EXTRACT}
    both = KittiSource(KITTI_ROOT, drives=[EXTRACT, SYNC]).frames()
    assert len(both) == 10 and [f.sequence for f in both].count(SYNC) == 5
    date_root = KittiSource(KITTI_ROOT / "2011_09_26", drives="2011_09_26_drive_0048")
    assert len(date_root.frames()) == 5
    assert {f.sequence for f in KittiSource(KITTI_SYNC).frames()} == {SYNC}


def test_kitti_timestamp_parsing():
    assert parse_timestamp("1970-01-01 00:00:01.500000000") == 1.5
    assert parse_timestamp("1970-01-02 00:00:00") == 86400.0
    with pytest.raises(ValueError):
        parse_timestamp("yesterday")


# -- fake layouts -------------------------------------------------------------------------------


def _png(path: Path, value: int = 100, size: tuple[int, int] = (8, 4)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, np.full((size[1], size[0], 3), value, np.uint8))


def _fake_kitti(root: Path, left=range(3), right=range(3), calib: bool = True) -> Path:
    date = root / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_extract"
    for cam, idx in (("02", left), ("03", right)):
        (drive / f"image_{cam}" / "data").mkdir(parents=True)
        for i in idx:
            _png(drive / f"image_{cam}" / "data" / f"{i:010d}.png")
        lines = [f"2011-09-26 13:00:{i:02d}.000000000" for i in range(10)]
        (drive / f"image_{cam}" / "timestamps.txt").write_text("\n".join(lines) + "\n")
    if calib:
        shutil.copy(KITTI_CALIB, date / "calib_cam_to_cam.txt")
    return drive


def test_kitti_reports_a_frame_missing_on_one_side_and_does_not_pair_it(tmp_path):
    _fake_kitti(tmp_path, left=range(6), right=[0, 1, 2, 4])
    source = KittiSource(tmp_path)
    frames = source.frames()
    assert [f.frame_id.split("/")[1] for f in frames] == [f"{i:010d}" for i in (0, 1, 2, 4)]
    rep = source.report.sequences[0]
    assert (rep.left_only, rep.right_only) == (2, 0)
    assert rep.first_left_only == ("0000000003.png", "0000000005.png")
    assert "2 only in image_02 (0000000003.png, 0000000005.png)" in rep.summary()
    assert frames[1].timestamp - frames[0].timestamp == pytest.approx(1.0)


def test_kitti_layout_errors_name_the_missing_piece(tmp_path):
    _fake_kitti(tmp_path / "a", calib=False)
    with pytest.raises(SourceError, match=r"calib_cam_to_cam\.txt: missing"):
        KittiSource(tmp_path / "a").frames()
    with pytest.raises(SourceError, match=r"drives: no KITTI drive matching '0002'.*0001_extract"):
        KittiSource(_kitti_copy(tmp_path / "b"), drives="0002").frames()
    drive = _fake_kitti(tmp_path / "c", right=[])
    with pytest.raises(SourceError, match=r"image_03/data: no images for image_03"):
        KittiSource(tmp_path / "c").frames()
    shutil.rmtree(drive / "image_03")
    with pytest.raises(SourceError, match=r"image_03/data: missing"):
        KittiSource(tmp_path / "c").frames()
    _fake_kitti(tmp_path / "d", left=[0, 1], right=[5, 6])
    with pytest.raises(SourceError, match=r"no image_02 image has a image_03 partner"):
        KittiSource(tmp_path / "d").frames()
    (tmp_path / "e").mkdir()
    with pytest.raises(SourceError, match=r"no KITTI date folder"):
        KittiSource(tmp_path / "e").frames()
    with pytest.raises(SourceError, match=r"no such folder"):
        KittiSource(tmp_path / "missing")
    with pytest.raises(ConfigError, match=r"prefer"):
        KittiSource(tmp_path / "c", prefer="raw")


def _kitti_copy(root: Path) -> Path:
    _fake_kitti(root)
    return root


def test_kitti_without_timestamps_uses_frame_numbers_at_10_hz(tmp_path):
    drive = _fake_kitti(tmp_path, left=[3, 4], right=[3, 4])
    (drive / "image_02" / "timestamps.txt").unlink()
    source = KittiSource(tmp_path)
    assert [f.timestamp for f in source.frames()] == pytest.approx([0.3, 0.4])
    assert "timestamps.txt" in source.report.sequences[0].summary()


def test_kitti_malformed_timestamps_name_the_file_and_line(tmp_path):
    drive = _fake_kitti(tmp_path)
    (drive / "image_02" / "timestamps.txt").write_text("2011-09-26 13:00:00.0\nnoon\n")
    with pytest.raises(SourceError, match=r"timestamps\.txt: line 2"):
        KittiSource(tmp_path).frames()


# -- EuRoC --------------------------------------------------------------------------------------


def test_euroc_finds_the_six_v1_01_easy_pairs():
    source = EurocSource(EUROC_ROOT, sequences=["V1_01_easy"])
    frames = source.frames()
    assert [f.frame_id for f in frames] == [f"V1_01_easy/{t}" for t in V1_STAMPS]
    assert [f.timestamp for f in frames] == [t / 1e9 for t in V1_STAMPS]
    assert frames[0].calibration == load_calibration(EUROC_V101)
    assert frames[0].load()[0].shape == (480, 752)
    for root in (EUROC_V101, EUROC_V101 / "mav0"):
        assert [f.frame_id for f in EurocSource(root).frames()] == [f.frame_id for f in frames]
    assert len(EurocSource(EUROC_ROOT, sequences="V1_*").frames()) == 6
    with pytest.raises(SourceError, match=r"sequences: no EuRoC sequence matching 'MH_01_easy'"):
        EurocSource(EUROC_ROOT, sequences=["MH_01_easy"]).frames()


def _fake_euroc(root: Path, left: list[int], right: list[int]) -> Path:
    mav0 = root / "SEQ" / "mav0"
    for cam, stamps in (("cam0", left), ("cam1", right)):
        rows = ["#timestamp [ns],filename"]
        for t in stamps:
            _png(mav0 / cam / "data" / f"{t}.png")
            rows.append(f"{t},{t}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(rows) + "\n")
        shutil.copy(EUROC_V101 / "mav0" / cam / "sensor.yaml", mav0 / cam / "sensor.yaml")
    return mav0


def test_euroc_pairs_within_the_tolerance_and_errors_beyond_it(tmp_path):
    left = [1_000_000_000 + k * 50_000_000 for k in range(4)]
    right = [t + 700 for t in left]
    _fake_euroc(tmp_path, left, right)
    with pytest.raises(
        SourceError, match=r"SEQ: no cam0 image has a cam1 partner with the same key"
    ):
        EurocSource(tmp_path).frames()
    with pytest.raises(SourceError, match=r"within 500 ns"):
        EurocSource(tmp_path, tolerance_ns=500).frames()
    frames = EurocSource(tmp_path, tolerance_ns=1000).frames()
    assert len(frames) == 4
    assert frames[2].right_path.name == f"{right[2]}.png"
    assert frames[2].timestamp == left[2] / 1e9
    with pytest.raises(ConfigError, match=r"tolerance_ns"):
        EurocSource(tmp_path, tolerance_ns=-1)


def test_euroc_reports_unmatched_rows(tmp_path):
    left = [10, 20, 30, 40]
    _fake_euroc(tmp_path, left, [10, 20, 40, 50])
    source = EurocSource(tmp_path)
    assert len(source.frames()) == 3
    rep = source.report.sequences[0]
    assert (rep.left_only, rep.right_only) == (1, 1)
    assert rep.first_left_only == ("30.png",) and rep.first_right_only == ("50.png",)


def test_euroc_missing_pieces(tmp_path):
    mav0 = _fake_euroc(tmp_path, [1, 2], [1, 2])
    (mav0 / "cam1" / "sensor.yaml").unlink()
    with pytest.raises(SourceError, match=r"cam1/sensor\.yaml: missing"):
        EurocSource(tmp_path).frames()
    (mav0 / "cam0" / "data.csv").write_text("#timestamp [ns],filename\nabc,x.png\n")
    with pytest.raises(SourceError, match=r"data\.csv: line 2"):
        EurocSource(tmp_path, calibration=EUROC_V101).frames()
    shutil.rmtree(mav0 / "cam1")
    with pytest.raises(SourceError, match=r"mav0/cam1: missing"):
        EurocSource(tmp_path).frames()


def test_pair_keys_takes_the_closest_partner_once():
    pairs, lo, ro = pair_keys({100: 0, 200: 0}, {104: 0, 199: 0, 203: 0}, tolerance=5)
    assert pairs == [(100, 104), (200, 199)] and lo == [] and ro == [203]
    pairs, lo, ro = pair_keys({"a": 0, "b": 0}, {"b": 0, "c": 0})
    assert pairs == [("b", "b")] and lo == ["a"] and ro == ["c"]


# -- folder ---------------------------------------------------------------------------------------


def _folder_copy(root: Path) -> Path:
    for cam, side in (("cam0", "left"), ("cam1", "right")):
        (root / side).mkdir(parents=True)
        for t in V1_STAMPS:
            shutil.copy(EUROC_V101 / "mav0" / cam / "data" / f"{t}.png", root / side)
        dst = root / "calib" / "mav0" / cam
        dst.mkdir(parents=True)
        shutil.copy(EUROC_V101 / "mav0" / cam / "sensor.yaml", dst)
    return root


def test_folder_source_pairs_a_copy_of_the_euroc_frames(tmp_path):
    root = _folder_copy(tmp_path / "rig")
    source = FolderSource(root, calibration="calib/mav0")
    frames = source.frames()
    assert [f.frame_id for f in frames] == [f"rig/{t}" for t in V1_STAMPS]
    assert frames[0].calibration == load_calibration(EUROC_V101)
    assert [f.timestamp for f in frames] == pytest.approx([k / 10 for k in range(6)])
    left, right = frames[3].load()
    assert left.shape == right.shape == (480, 752)
    # the calibration found in the folder itself, and calq JSON as calibration.json
    shutil.copytree(root / "calib" / "mav0", root / "mav0")
    assert len(FolderSource(root).frames()) == 6
    from calq_datagen.formats import write_json

    write_json(root / "calibration.json", frames[0].calibration)
    assert FolderSource(root).frames()[0].calibration == frames[0].calibration


def test_folder_source_reports_a_missing_right_image_and_names_missing_pieces(tmp_path):
    root = _folder_copy(tmp_path / "rig")
    (root / "right" / f"{V1_STAMPS[2]}.png").unlink()
    source = FolderSource(root, calibration=root / "calib" / "mav0")
    assert len(source.frames()) == 5
    assert source.report.sequences[0].first_left_only == (f"{V1_STAMPS[2]}.png",)
    with pytest.raises(SourceError, match=r"rig: no calibration found"):
        FolderSource(root).frames()
    with pytest.raises(SourceError, match=r"nowhere\.yaml: missing"):
        FolderSource(root, calibration="nowhere.yaml").frames()
    shutil.copy(root / "left" / f"{V1_STAMPS[0]}.png", root / "left" / f"{V1_STAMPS[0]}.jpg")
    with pytest.raises(SourceError, match=r"share the name '1403715274312143104'"):
        FolderSource(root, calibration=root / "calib" / "mav0").frames()
    shutil.rmtree(root / "right")
    with pytest.raises(SourceError, match=r"rig/right: missing"):
        FolderSource(root, calibration=root / "calib" / "mav0").frames()


def test_frame_load_checks_the_image_size_against_the_calibration(tmp_path):
    raw = load_calibration(KITTI_CALIB)
    frames = KittiSource(KITTI_ROOT, prefer="sync", calibration=raw).frames()
    with pytest.raises(ImageError, match=r"0000000000\.png: image is 1242x375, expected 1392x512"):
        frames[0].load()


# -- open_source --------------------------------------------------------------------------------


def test_open_source_builds_each_kind_and_rejects_unknown_kinds_and_options():
    assert len(open_source("kitti", KITTI_ROOT, drives=["*_sync"]).frames()) == 5
    assert len(open_source("euroc", EUROC_V101, tolerance_ns=0).frames()) == 6
    assert "frames" in source_options("synthetic") and "prefer" in source_options("kitti")
    with pytest.raises(ConfigError, match=r"source kind 'tum'"):
        open_source("tum", KITTI_ROOT)
    with pytest.raises(ConfigError, match=r"kitti source: unknown option 'sequences'"):
        open_source("kitti", KITTI_ROOT, sequences=["x"])


def test_calibration_errors_from_a_bad_file_name_the_file(tmp_path):
    _fake_kitti(tmp_path, calib=False)
    (tmp_path / "2011_09_26" / "calib_cam_to_cam.txt").write_text("K_02: 1 2 3\n")
    with pytest.raises(CalibrationError, match=r"calib_cam_to_cam\.txt"):
        KittiSource(tmp_path).frames()


def test_cli_frames_lists_pairs_and_split(capsys):
    from calq_datagen.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["frames", str(KITTI_ROOT), "--kind", "kitti", "--prefer", "sync"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert f"{SYNC}: 5 pairs" in out and "train" in out
    with pytest.raises(SystemExit) as exit_:
        main(["frames", str(KITTI_ROOT), "--kind", "kitti", "--drive", "0099"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no KITTI drive matching '0099'" in err[0]


def test_cli_frames_reads_a_rendered_synthetic_sequence_as_it_is(capsys, tmp_path, monkeypatch):
    """`frames --kind synthetic` over a sequence rendered with 3 frames lists those 3 and
    renders nothing (the synthetic kind's recipe, 100 frames, would have rewritten the folder);
    an empty folder is still rendered first."""
    from calq_datagen.cli import main
    from calq_datagen.sources import open_source_to_read
    from calq_datagen.synthetic import sequence

    sequence.render_sequence(tmp_path / "syn", frames=3, seed=0, image_size=(64, 32))

    def no_render(*args, **kwargs):
        raise AssertionError("the rendered sequence was rendered again")

    monkeypatch.setattr(sequence, "render_sequence", no_render)
    with pytest.raises(SystemExit) as exit_:
        main(["frames", str(tmp_path / "syn"), "--kind", "synthetic"])
    assert exit_.value.code == 0
    assert ": 3 pairs" in capsys.readouterr().out
    with pytest.raises(AssertionError, match="rendered again"):
        open_source_to_read("synthetic", tmp_path / "empty")

"""The pipeline keys of wave 2 (geometry, labels, disparities_px, depth, depth_folder,
drift_split): parsed, validated in one line (exit 2 through the CLI), and left out of the config
JSON at their defaults so that existing hashes stay."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from calq_common.errors import ConfigError
from calq_datagen.cli import main
from calq_datagen.run.config import DriftSplitConfig, from_dict, load_config
from calq_datagen.shards import ShardReader, shard_paths

KITTI = {
    "name": "unit",
    "source": {"kind": "kitti", "root": "/data"},
    "d_thr": 0.05,
    "samples_per_frame": 4,
}
SYNTHETIC = {**KITTI, "source": {"kind": "synthetic", "root": "frames", "frames": 3}}


def test_defaults_and_the_unchanged_hash() -> None:
    cfg = from_dict(KITTI)
    assert (cfg.geometry, cfg.labels, cfg.disparities_px) == ("paper", ("wode",), (8, 16, 32, 64))
    assert (cfg.depth, cfg.depth_folder, cfg.drift_split) == (None, None, None)
    assert cfg.depth_mode == "sgbm" and from_dict(SYNTHETIC).depth_mode == "exact"
    d = cfg.to_dict()
    for key in ("geometry", "disparities_px", "depth", "depth_folder", "drift_split"):
        assert key not in d
    explicit = {**KITTI, "geometry": "paper", "disparities_px": [8, 16, 32, 64]}
    assert from_dict(explicit).config_hash() == cfg.config_hash()


def test_the_new_keys_parse_and_round_trip() -> None:
    data = {
        **SYNTHETIC,
        "geometry": "drift",
        "labels": ["wode", "depth_error", "misalignment_px", "e_epi"],
        "disparities_px": [4, 12.5],
        "depth": "folder",
        "depth_folder": "/depths",
        "drift_split": {"samples_per_frame": 5},
    }
    cfg = from_dict(data)
    assert cfg.geometry == "drift" and cfg.harm_labels == ("depth_error", "misalignment_px")
    assert cfg.disparities_px == (4.0, 12.5) and cfg.with_e_epi
    assert (cfg.depth, cfg.depth_folder) == ("folder", "/depths")
    assert cfg.drift_split == DriftSplitConfig(samples_per_frame=5)
    assert from_dict(cfg.to_dict()) == cfg
    assert cfg.config_hash() != from_dict(SYNTHETIC).config_hash()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"geometry": "field"}, "geometry: expected one of paper, drift, got 'field'"),
        ({"labels": ["misalignment_px"]}, r"labels: expected \[wode\] or wode first"),
        ({"labels": ["wode", "wode"]}, r"labels: expected .*\(each once\)"),
        ({"labels": ["wode", "ate"]}, "labels: expected .*misalignment_px, depth_error, e_epi"),
        ({"disparities_px": [8, -1]}, "disparities_px: expected a non-empty list of positive"),
        ({"disparities_px": []}, "disparities_px: expected a non-empty list"),
        ({"depth": "lidar"}, "depth: expected one of exact, sgbm, folder"),
        ({"depth": "exact"}, "depth: expected sgbm or folder .exact needs the synthetic source"),
        ({"depth": "folder"}, "depth_folder: expected a folder exactly when depth is folder"),
        ({"depth_folder": "/d"}, "depth_folder: expected a folder exactly when depth is folder"),
        (
            {"drift_split": {"samples_per_frame": 2}},
            "drift_split: expected no drift split on a kitti",
        ),
    ],
)
def test_bad_values_are_one_line(extra: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        from_dict({**KITTI, **extra})
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ({"drift_split": {"samples_per_frame": 0}}, "drift_split.samples_per_frame: expected an"),
        ({"drift_split": {"size": 3}}, "unknown key drift_split.'size'"),
        ({"drift_split": 4}, "drift_split: expected a mapping"),
    ],
)
def test_bad_drift_split_is_one_line(extra: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        from_dict({**SYNTHETIC, **extra})
    assert "\n" not in str(info.value)


def _cli(capsys, tmp_path: Path, data: dict) -> tuple[int, str]:
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(SystemExit) as exc:
        main(["generate", str(path), "--out", str(tmp_path / "out"), "--no-progress"])
    return int(exc.value.code or 0), capsys.readouterr().err


def test_the_cli_says_one_line_and_exits_2(capsys, tmp_path: Path) -> None:
    code, err = _cli(capsys, tmp_path, {**KITTI, "geometry": "field"})
    assert code == 2 and "geometry: expected one of paper, drift" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    code, err = _cli(capsys, tmp_path, {**KITTI, "labels": ["wode", "depth"]})
    assert code == 2 and len(err.strip().splitlines()) == 1 and "labels: expected" in err


def test_a_drift_config_makes_a_drift_dataset(capsys, tmp_path: Path, monkeypatch) -> None:
    """geometry: drift passes validation and the generator makes drift-geometry shards: the
    stored rectification in every sample, the fixed crop, the labels and their exact forms."""
    monkeypatch.chdir(tmp_path)  # the synthetic source renders into ./frames
    data = {**SYNTHETIC, "source": {**SYNTHETIC["source"], "image_size": [232, 86]}}
    data = {**data, "geometry": "drift", "labels": ["wode", "misalignment_px", "depth_error"]}
    data = {**data, "output_size": [116, 43], "samples_per_frame": 2, "samples_per_shard": 8}
    cfg = load_config(_write_yaml(tmp_path, data))
    assert cfg.geometry == "drift"
    code, err = _cli(capsys, tmp_path, data)
    assert code == 0, err
    paths = shard_paths(tmp_path / "out")
    assert paths
    for path in paths:
        with ShardReader(path) as r:
            assert r.attrs["geometry"] == "drift"
            crop = tuple(r.attrs["drift_crop"])
            labels = r.labels()
            assert {"misalignment_px", "depth_error", "misalignment_px_exact"} <= set(labels)
            assert np.all(np.isfinite(labels["misalignment_px"]))
            assert all(tuple(c) == crop for c in labels["crop"])
            R1 = r.rectification()["R1"]
            np.testing.assert_array_equal(R1, np.broadcast_to(R1[0], R1.shape))


def _write_yaml(tmp_path: Path, data: dict) -> Path:
    path = tmp_path / "q.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_kitti_calibration_file_in_mm_is_read_in_metres(shared_data, tmp_path: Path) -> None:
    """``source.calibration`` of a KITTI source with ``source.units: mm``: the frames carry the
    calibration with T converted to metres (the one the images were taken with)."""
    import cv2
    from conftest import KITTI_CALIB, KITTI_ROOT

    from calq_datagen.formats import load_calibration
    from calq_datagen.run.frames import open_frames

    true = load_calibration(KITTI_CALIB)
    path = tmp_path / "stereo_mm.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in {
        "M1": true.K_left,
        "D1": true.D_left.reshape(1, -1),
        "M2": true.K_right,
        "D2": true.D_right.reshape(1, -1),
        "R": true.R_right_left,
        "T": true.T_right_left.reshape(3, 1) * 1000.0,  # millimetres
    }.items():
        fs.write(key, np.asarray(value, dtype=np.float64))
    fs.write("image_width", true.image_size[0])
    fs.write("image_height", true.image_size[1])
    fs.release()
    source = {"kind": "kitti", "root": str(KITTI_ROOT), "calibration": str(path), "units": "mm"}
    cfg = from_dict({**KITTI, "source": source})
    frames = open_frames(cfg).frames
    np.testing.assert_allclose(frames[0].calibration.T_right_left, true.T_right_left, atol=1e-12)
    assert "units mm" in frames[0].calibration.source

"""The shard schema: writer/reader round trip, atomicity, reproducibility, manifest helpers."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
from pathlib import Path

import h5py
import numpy as np
import pytest

from calq_common.errors import ShardError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.shards import (
    SCHEMA_VERSION,
    SampleRecord,
    ShardLayout,
    ShardReader,
    ShardWriter,
    read_manifest,
    sha256_file,
    shard_name,
    shard_paths,
    verify_shard,
    write_manifest,
)

H, W = 24, 64


def _calibration() -> StereoCalibration:
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(
        K_left=K,
        D_left=np.zeros(5),
        K_right=K,
        D_right=np.zeros(5),
        R_right_left=np.eye(3),
        T_right_left=np.array([-0.5, 0.0, 0.0]),
        image_size=(W, H),
    )


def _attrs(split: str = "train") -> dict:
    return {
        "calibration": _calibration().to_json(),
        "d_thr": [0.05] * 6,
        "delta_thr": 0.0123,
        "range_factor": 1.5,
        "seed": 7,
        "split": split,
        "output_size": [W, H],
        "pipeline": {"name": "unit", "seed": 7},
    }


def _sample(k: int, channels: int = 3) -> dict:
    rng = np.random.default_rng(k)
    shape = (H, W, channels) if channels == 3 else (H, W)
    return {
        "left": rng.integers(0, 256, shape, dtype=np.uint8),
        "right": rng.integers(0, 256, shape, dtype=np.uint8),
        "wode": float(rng.uniform(0, 2)),
        "delta": float(rng.uniform(0, 0.1)),
        "disturbance": rng.uniform(-0.075, 0.075, 6),
        "weights": rng.uniform(0, 1, 6),
        "crop": (1, 2, 60, 22),
        "frame": f"seq/é{k // 2:04d}",
        "sample_index": 100 + k,
    }


def _record(k: int, channels: int = 3, **extra: float) -> SampleRecord:
    return SampleRecord(**_sample(k, channels), extra=extra)


def _write(
    path: Path,
    n: int,
    capacity: int | None = None,
    *,
    channels: int = 3,
    compression: str | None = None,
    extra_labels: tuple[str, ...] = (),
    **kwargs,
) -> ShardWriter:
    layout = ShardLayout((H, W, channels), compression, extra_labels)
    with ShardWriter(
        path, layout, capacity=n if capacity is None else capacity, attrs=_attrs(), **kwargs
    ) as writer:
        for k in range(n):
            extra = {"e_epi": 0.1 * k if k % 2 else float("nan"), "matches": 10 + k}
            writer.append(_record(k, channels, **(extra if extra_labels else {})))
    return writer


def test_round_trip_smoke_shapes_and_values(tmp_path):
    path = tmp_path / "train" / shard_name(0)
    writer = _write(path, 5)
    assert path.is_file() and writer.count == 5
    assert writer.sha256 == sha256_file(path)
    assert not list(path.parent.glob("*.tmp-*"))
    with ShardReader(path) as r:
        assert len(r) == 5
        assert r.image_shape == (H, W, 3)
        left, right = r.pair(3)
        assert left.shape == (H, W, 3) and left.dtype == np.uint8
        np.testing.assert_array_equal(left, _sample(3)["left"])
        np.testing.assert_array_equal(right, _sample(3)["right"])
        np.testing.assert_array_equal(r.pair(-1)[0], _sample(4)["left"])
        lefts, rights = r.pairs(1, 4)
        assert lefts.shape == (3, H, W, 3)
        np.testing.assert_array_equal(rights[1], _sample(2)["right"])
        labels = r.labels()
        assert set(labels) == {
            "wode",
            "delta",
            "disturbance",
            "weights",
            "crop",
            "frame",
            "sample_index",
        }
        assert labels["wode"].dtype == np.float32 and labels["wode"].shape == (5,)
        assert labels["disturbance"].shape == (5, 6) and labels["weights"].shape == (5, 6)
        assert labels["crop"].dtype == np.int32 and labels["crop"].shape == (5, 4)
        np.testing.assert_array_equal(labels["sample_index"], np.arange(100, 105))
        np.testing.assert_array_equal(labels["disturbance"][2], _sample(2)["disturbance"])
        assert labels["frame"][3] == "seq/é0001"
        attrs = r.attrs
        assert attrs["schema_version"] == SCHEMA_VERSION
        assert attrs["d_thr"] == [0.05] * 6 and attrs["output_size"] == [W, H]
        assert attrs["seed"] == 7 and attrs["split"] == "train" and r.split == "train"
        assert r.calibration == _calibration()
        assert r.pipeline == {"name": "unit", "seed": 7}
        assert isinstance(attrs["calq_version"], str)


def test_layout_one_chunk_per_sample_no_compression_by_default(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 3)
    with h5py.File(path) as f:
        assert f["left"].chunks == (1, H, W, 3)
        assert f["left"].compression is None
        assert f["frame"].dtype.kind == "O"
    assert verify_shard(path) == []


@pytest.mark.parametrize("compression", ["lzf", "blosc-lz4"])
def test_compressed_round_trip(tmp_path, compression):
    if compression == "blosc-lz4":
        pytest.importorskip("hdf5plugin")
    path = tmp_path / shard_name(0)
    _write(path, 7, compression=compression, batch_size=3)  # 2 full batches and a partial one
    with ShardReader(path) as r:
        for k in range(7):
            np.testing.assert_array_equal(r.pair(k)[1], _sample(k)["right"])
    assert verify_shard(path) == []


@pytest.mark.parametrize("compression", ["none", "lzf"])
def test_read_pair_into_fills_the_given_arrays(tmp_path, compression):
    """Uncompressed images are read from their chunks' file offsets (no HDF5), compressed
    ones through HDF5; both into the caller's arrays, equal to what h5py reads."""
    path = tmp_path / shard_name(0)
    _write(path, 6, compression=compression)
    with ShardReader(path) as r, h5py.File(path) as f:
        batch = np.zeros((2, 6, H, W, 3), dtype=np.uint8)
        for k in (5, 0, 3):
            r.read_pair_into(k, batch[0, k], batch[1, k])
            np.testing.assert_array_equal(batch[0, k], f["left"][k])
            np.testing.assert_array_equal(batch[1, k], f["right"][k])
        assert not batch[:, 1].any()  # only the asked-for slots were written
        assert r._direct is (compression == "none")
        with pytest.raises(IndexError):
            r.read_pair_into(6, batch[0, 0], batch[1, 0])


def test_grayscale_images_are_stored_with_one_channel(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 2, channels=1)
    with ShardReader(path) as r:
        left, _ = r.pair(1)
        assert left.shape == (H, W, 1)
        np.testing.assert_array_equal(left[:, :, 0], _sample(1, channels=1)["left"])


def test_partial_shard_is_shrunk_to_its_count(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 3, capacity=8)
    with ShardReader(path) as r:
        assert len(r) == 3 and r.labels()["wode"].shape == (3,)
    assert verify_shard(path) == []


def test_empty_shard_is_valid(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 0, capacity=4)
    with ShardReader(path) as r:
        assert len(r) == 0
        assert r.labels()["frame"].shape == (0,)
    assert verify_shard(path) == []


def test_extra_labels(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 3, extra_labels=("e_epi", "matches"))
    with ShardReader(path) as r:
        labels = r.labels()
    assert np.isnan(labels["e_epi"][0]) and labels["e_epi"][1] == pytest.approx(0.1)
    assert labels["matches"].dtype == np.int32
    np.testing.assert_array_equal(labels["matches"], [10, 11, 12])
    assert verify_shard(path) == []


def test_byte_identical_files_for_identical_content(tmp_path):
    a, b = tmp_path / "a" / shard_name(0), tmp_path / "b" / shard_name(0)
    wa = _write(a, 4)
    os.utime(tmp_path)  # any clock dependence would show in a second write
    wb = _write(b, 4)
    assert a.read_bytes() == b.read_bytes()
    assert wa.sha256 == wb.sha256


def test_error_inside_with_leaves_nothing(tmp_path):
    path = tmp_path / shard_name(0)
    with (
        pytest.raises(RuntimeError),
        ShardWriter(path, ShardLayout((H, W, 3)), capacity=2, attrs=_attrs()) as w,
    ):
        w.append(_record(0))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_append_validates_shapes_capacity_and_extras(tmp_path):
    path = tmp_path / shard_name(0)
    with ShardWriter(path, ShardLayout((H, W, 3)), capacity=1, attrs=_attrs()) as w:
        good = _record(0)
        with pytest.raises(ShardError, match="left image must be uint8"):
            w.append(dataclasses.replace(good, left=good.left[:-1]))
        with pytest.raises(ShardError, match="disturbance must have 6"):
            w.append(dataclasses.replace(good, disturbance=np.zeros(5)))
        with pytest.raises(ShardError, match="extra labels"):
            w.append(_record(0, e_epi=1.0))
        w.append(good)
        with pytest.raises(ShardError, match="full"):
            w.append(_record(1))
    assert verify_shard(path) == []


def test_writer_rejects_bad_arguments(tmp_path):
    with pytest.raises(ShardError, match="missing shard attribute"):
        ShardWriter(tmp_path / "x.h5", ShardLayout((H, W, 3)), capacity=1, attrs={})
    with pytest.raises(ShardError, match="image_shape"):
        ShardWriter(tmp_path / "x.h5", ShardLayout((H, W, 2)), capacity=1, attrs=_attrs())
    with pytest.raises(ShardError, match="unknown compression"):
        ShardWriter(tmp_path / "x.h5", ShardLayout((H, W, 3), "gz"), capacity=1, attrs=_attrs())
    with pytest.raises(ShardError, match="unknown extra label"):
        layout = ShardLayout((H, W, 3), extra_labels=("foo",))
        ShardWriter(tmp_path / "x.h5", layout, capacity=1, attrs=_attrs())


def test_unwritable_folder_is_a_shard_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    w = ShardWriter(blocker / shard_name(0), ShardLayout((H, W, 3)), capacity=1, attrs=_attrs())
    with pytest.raises(ShardError, match="cannot write a shard here"), w:
        pass


def test_reader_errors(tmp_path):
    with pytest.raises(ShardError, match="not found"):
        len(ShardReader(tmp_path / "missing.h5"))
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(ShardError, match="not a readable HDF5 shard"):
        len(ShardReader(junk))
    other = tmp_path / "other.h5"
    _write(other, 1)
    with h5py.File(other, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(ShardError, match="schema_version 99, expected 1"):
        ShardReader(other).attrs  # noqa: B018
    assert "schema_version" in verify_shard(other)[0]


def test_reader_index_bounds(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 2)
    with ShardReader(path) as r, pytest.raises(IndexError):
        r.pair(2)


def test_reader_pickles_without_its_handle(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 2)
    r = ShardReader(path)
    assert len(r) == 2  # opens the file
    clone = pickle.loads(pickle.dumps(r))
    assert clone._file is None and len(clone) == 2
    np.testing.assert_array_equal(clone.pair(1)[0], _sample(1)["left"])
    r.close()
    clone.close()


def test_verify_shard_finds_schema_problems(tmp_path):
    path = tmp_path / shard_name(0)
    _write(path, 2)
    with h5py.File(path, "a") as f:
        del f["crop"]
        f.create_dataset("crop", data=np.zeros((2, 3), np.int32))
        del f.attrs["delta_thr"]
    problems = verify_shard(path)
    assert any("crop must be int32 (2, 4)" in p for p in problems)
    assert any("missing attribute delta_thr" in p for p in problems)


def test_manifest_round_trip_and_errors(tmp_path):
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "calq_version": "0.1.0",
        "config": {"name": "unit"},
        "config_hash": "abc",
        "shards": [
            {
                "path": "train/shard-00000.h5",
                "split": "train",
                "count": 2,
                "start": 0,
                "stop": 2,
                "sha256": "00",
            }
        ],
        "totals": {"train": 2, "test": 0, "seen": 0, "all": 2},
    }
    path = write_manifest(tmp_path, manifest)
    assert path.name == "manifest.json" and read_manifest(tmp_path) == manifest
    assert not list(tmp_path.glob("*.tmp-*"))
    with pytest.raises(ShardError, match="manifest not found"):
        read_manifest(tmp_path / "nowhere")
    path.write_text("{ broken")
    with pytest.raises(ShardError, match="not a readable manifest"):
        read_manifest(tmp_path)
    path.write_text(json.dumps({**manifest, "schema_version": 3}))
    with pytest.raises(ShardError, match="schema_version 3, expected 1 or 2"):
        read_manifest(tmp_path)
    path.write_text(json.dumps({k: v for k, v in manifest.items() if k != "totals"}))
    with pytest.raises(ShardError, match="missing key 'totals'"):
        read_manifest(tmp_path)


def test_shard_paths_folder_manifest_and_single_file(tmp_path):
    for split, n in (("train", 2), ("test", 1)):
        for i in range(n):
            _write(tmp_path / split / shard_name(i), 1)
    (tmp_path / "train" / "shard-00002.h5.tmp-123").write_bytes(b"partial")
    found = shard_paths(tmp_path)
    assert [p.relative_to(tmp_path).as_posix() for p in found] == [
        "train/shard-00000.h5",
        "train/shard-00001.h5",
        "test/shard-00000.h5",
    ]
    assert shard_paths(tmp_path, "test") == [tmp_path / "test" / "shard-00000.h5"]
    assert shard_paths(tmp_path, "seen") == []
    assert shard_paths(tmp_path / "train") == found[:2]
    assert shard_paths(found[1]) == [found[1]]
    entries = [
        {"path": "test/shard-00000.h5", "split": "test", "count": 1, "sha256": "x"},
        {"path": "train/shard-00000.h5", "split": "train", "count": 1, "sha256": "x"},
    ]
    write_manifest(
        tmp_path,
        {
            "schema_version": SCHEMA_VERSION,
            "config": {},
            "config_hash": "h",
            "shards": entries,
            "totals": {},
        },
    )
    assert shard_paths(tmp_path) == [tmp_path / e["path"] for e in entries]
    assert shard_paths(tmp_path, "train") == [tmp_path / "train" / "shard-00000.h5"]
    with pytest.raises(ShardError, match="unknown split"):
        shard_paths(tmp_path, "validation")
    with pytest.raises(ShardError, match="no such shard file"):
        shard_paths(tmp_path / "nothing")

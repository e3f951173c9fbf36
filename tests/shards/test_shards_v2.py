"""Shard schema version 2: rectification and harm labels per sample, the new root attributes,
the drift split, and version 1 shards still read (with the defaults of the contract)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from shard_support import unit_attrs

from calq_common.errors import ShardError
from calq_datagen.shards import (
    READABLE_VERSIONS,
    SCHEMA_VERSION,
    SPLITS,
    SampleRecord,
    ShardLayout,
    ShardReader,
    ShardWriter,
    shard_paths,
    verify_shard,
)
from calq_datagen.shards import writer as writer_module

H, W = 12, 32
HARM = ("misalignment_px", "depth_error", "misalignment_px_exact", "depth_error_exact")


def _attrs(**more) -> dict:
    return unit_attrs(more.pop("split", "train"), (W, H), **more)


def _rect(k: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(k)
    return {
        "R1": rng.normal(size=(3, 3)),
        "R2": rng.normal(size=(3, 3)),
        "P1": rng.normal(size=(3, 4)),
        "P2": rng.normal(size=(3, 4)),
    }


def _record(k: int, extra: dict, rect: dict | None) -> SampleRecord:
    img = np.full((H, W, 3), k, np.uint8)
    return SampleRecord(
        left=img,
        right=img,
        wode=0.5 * k,
        delta=0.01 * k,
        disturbance=np.full(6, 0.001 * k),
        weights=np.ones(6),
        crop=(0, 0, W, H),
        frame=f"f{k}",
        sample_index=k,
        extra=extra,
        **(rect or {}),
    )


def _harm(k: int) -> dict[str, float]:
    return {name: 0.1 * k + i for i, name in enumerate(HARM)} | {"depth_error_exact": np.nan}


def test_version_2_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "train" / "shard-00000.h5"
    thresholds = {"wode": 1.0, "misalignment_px": 40.5, "depth_error": 0.7}
    labels = ["wode", "misalignment_px", "depth_error", *HARM[2:]]
    attrs = _attrs(
        geometry="paper", labels=labels, label_thresholds=thresholds, disparities_px=[8.0, 16.0]
    )
    with ShardWriter(
        path, ShardLayout((H, W, 3), None, HARM, rectification=True), capacity=3, attrs=attrs
    ) as w:
        for k in range(3):
            w.append(_record(k, _harm(k), _rect(k)))
    assert verify_shard(path) == []
    with ShardReader(path) as r:
        a = r.attrs
        assert a["schema_version"] == SCHEMA_VERSION == 2
        assert (a["geometry"], a["labels"], a["label_thresholds"]) == ("paper", labels, thresholds)
        assert a["disparities_px"] == [8.0, 16.0] and r.geometry == "paper"
        got = r.labels()
        for name in HARM:
            want = [_harm(k)[name] for k in range(3)]
            np.testing.assert_array_equal(got[name], np.asarray(want))
            assert got[name].dtype == np.float64
        assert "R1" not in got  # 3-D: rectification() holds them
        rect = r.rectification()
        for key in ("R1", "R2", "P1", "P2"):
            np.testing.assert_array_equal(rect[key], np.stack([_rect(k)[key] for k in range(3)]))
    with h5py.File(path) as f:
        assert isinstance(f.attrs["labels"], str) and json.loads(f.attrs["labels"]) == labels


def _write_one(path: Path, layout: ShardLayout, record: SampleRecord) -> None:
    with ShardWriter(path, layout, capacity=1, attrs=_attrs()) as w:
        w.append(record)


def test_rectification_is_all_or_nothing(tmp_path: Path) -> None:
    layout = ShardLayout((H, W, 3), rectification=True)
    with pytest.raises(ShardError, match=r"P2 must be a \(3, 4\) matrix, got nothing"):
        _write_one(tmp_path / "a.h5", layout, _record(0, {}, {**_rect(0), "P2": None}))
    with pytest.raises(ShardError, match="stores no rectification"):
        _write_one(tmp_path / "b.h5", ShardLayout((H, W, 3)), _record(0, {}, _rect(0)))
    assert not list(tmp_path.glob("*.h5*"))
    path = tmp_path / "c.h5"
    with ShardWriter(path, layout, capacity=1, attrs=_attrs()) as w:
        w.append(_record(0, {}, _rect(0)))
    with h5py.File(path, "a") as f:
        del f["P2"]
    assert any("stored together" in p for p in verify_shard(path))


def test_version_1_shards_still_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A shard as version 1 wrote it (no rectification, no new attrs) reads with the defaults:
    geometry paper, labels the label datasets present, thresholds {wode: 1.0}."""
    path = tmp_path / "v1.h5"
    monkeypatch.setattr(writer_module, "SCHEMA_VERSION", 1)
    layout = ShardLayout((H, W, 3), None, ("e_epi", "matches"))
    with ShardWriter(path, layout, capacity=2, attrs=_attrs()) as w:
        for k in range(2):
            w.append(_record(k, {"e_epi": 0.5, "matches": 9}, None))
    monkeypatch.undo()
    assert 1 in READABLE_VERSIONS and verify_shard(path) == []
    with ShardReader(path) as r:
        assert r.attrs["schema_version"] == 1
        assert r.geometry == "paper" and r.attrs["labels"] == ["wode", "e_epi"]
        assert r.attrs["label_thresholds"] == {"wode": 1.0}
        assert r.rectification() == {}
        assert not set(HARM) & set(r.labels())
        np.testing.assert_array_equal(r.labels()["wode"], [0.0, 0.5])


def test_an_unknown_version_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "v3.h5"
    monkeypatch.setattr(writer_module, "SCHEMA_VERSION", 3)
    with ShardWriter(path, ShardLayout((H, W, 3)), capacity=1, attrs=_attrs()) as w:
        w.append(_record(0, {}, None))
    monkeypatch.undo()
    with pytest.raises(ShardError, match="schema_version 3, expected 1 or 2"):
        ShardReader(path).labels()


def test_the_drift_split_is_a_split(tmp_path: Path) -> None:
    assert SPLITS == ("train", "test", "seen", "drift", "sequence")
    path = tmp_path / "drift" / "shard-00000.h5"
    with ShardWriter(path, ShardLayout((H, W, 3)), capacity=1, attrs=_attrs(split="drift")) as w:
        w.append(_record(0, {}, None))
    assert shard_paths(tmp_path, "drift") == [path]
    assert shard_paths(tmp_path, "train") == []

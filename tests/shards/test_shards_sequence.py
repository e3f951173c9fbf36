"""The sequence split's per-sample datasets (sequence_id, sequence_pos) and the sampling
attribute: written when the layout asks, read through ShardReader.sequence(), checked."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from shard_support import unit_attrs

from calq_common.errors import ShardError
from calq_datagen.shards import (
    SPLITS,
    SampleRecord,
    ShardLayout,
    ShardReader,
    ShardWriter,
    shard_paths,
    verify_shard,
)

H, W = 8, 16


def _attrs(**more) -> dict:
    return unit_attrs(more.pop("split", "sequence"), (W, H), **more)


def _record(k: int, group: int | None, pos: int | None) -> SampleRecord:
    img = np.full((H, W, 3), k, np.uint8)
    return SampleRecord(
        left=img,
        right=img,
        wode=0.1 * k,
        delta=0.001 * k,
        disturbance=np.zeros(6),
        weights=np.ones(6),
        crop=(0, 0, W, H),
        frame=f"f{k}",
        sample_index=k,
        sequence_id=group,
        sequence_pos=pos,
    )


def _write(path: Path, layout: ShardLayout, records: list[SampleRecord], **attrs) -> None:
    with ShardWriter(path, layout, capacity=len(records), attrs=_attrs(**attrs)) as w:
        for r in records:
            w.append(r)


def test_sequence_datasets_round_trip(tmp_path: Path) -> None:
    assert SPLITS[-1] == "sequence"
    path = tmp_path / "sequence" / "shard-00000.h5"
    records = [_record(k, k // 3, k % 3) for k in range(6)]
    _write(path, ShardLayout((H, W, 3), sequence=True), records)
    with ShardReader(path) as r:
        seq = r.sequence()
        assert r.split == "sequence" and r.attrs["sampling"] == "uniform"
        assert "sequence_id" not in r.labels()
    assert seq["sequence_id"].dtype == np.int32 and seq["sequence_pos"].dtype == np.int32
    np.testing.assert_array_equal(seq["sequence_id"], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(seq["sequence_pos"], [0, 1, 2, 0, 1, 2])
    assert verify_shard(path) == []
    assert shard_paths(tmp_path, "sequence") == [path]


def test_other_shards_have_no_sequence_and_keep_their_bytes(tmp_path: Path) -> None:
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _write(a, ShardLayout((H, W, 3)), [_record(0, None, None)], split="test")
    _write(b, ShardLayout((H, W, 3), sequence=False), [_record(0, None, None)], split="test")
    assert a.read_bytes() == b.read_bytes()
    with ShardReader(a) as r:
        assert r.sequence() == {}


def test_the_sampling_attribute_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "train.h5"
    layout = ShardLayout((H, W, 3))
    _write(path, layout, [_record(0, None, None)], sampling="balanced", label_high=2.2)
    with ShardReader(path) as r:
        assert r.attrs["sampling"] == "balanced" and r.attrs["label_high"] == 2.2


@pytest.mark.parametrize(
    ("sequence", "group", "pos", "message"),
    [
        (False, 0, 0, "stores no sequence"),
        (True, None, 0, "sequence_id must be an integer >= 0"),
        (True, 0, -1, "sequence_pos must be an integer >= 0"),
    ],
)
def test_a_record_that_disagrees_with_the_layout_is_refused(
    tmp_path: Path, sequence: bool, group, pos, message: str
) -> None:
    layout = ShardLayout((H, W, 3), sequence=sequence)
    with pytest.raises(ShardError, match=message):
        _write(tmp_path / "x.h5", layout, [_record(0, group, pos)])
    assert not (tmp_path / "x.h5").exists()


def test_verify_shard_reports_a_lone_or_mistyped_sequence_dataset(tmp_path: Path) -> None:
    path = tmp_path / "s.h5"
    _write(path, ShardLayout((H, W, 3), sequence=True), [_record(k, 0, k) for k in range(2)])
    with h5py.File(path, "a") as f:
        del f["sequence_pos"]
    assert any("stored together" in p for p in verify_shard(path))
    with ShardReader(path) as r, pytest.raises(ShardError, match="has sequence_id but no"):
        r.sequence()  # a reader does not take a lone dataset for "no sequence"
    with h5py.File(path, "a") as f:
        f.create_dataset("sequence_pos", data=np.zeros(2, np.int64))
    assert any("sequence_pos must be int32" in p for p in verify_shard(path))

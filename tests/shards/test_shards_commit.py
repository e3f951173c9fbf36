"""The writer's deferred commit (issue 27): a shard whose 'with' block ended is closed under its
temporary name, and appears under its final name, checksummed, only when committed."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from shard_support import unit_attrs

from calq_common.errors import ShardError
from calq_datagen.shards import SampleRecord, ShardLayout, ShardWriter, sha256_file, shard_name

H, W = 8, 12


def _record(k: int) -> SampleRecord:
    rng = np.random.default_rng(k)
    return SampleRecord(
        left=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        right=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        wode=0.5,
        delta=0.01,
        disturbance=np.zeros(6),
        weights=np.ones(6),
        crop=(0, 0, W, H),
        frame=f"f{k}",
        sample_index=k,
    )


def _written(path: Path, n: int = 3, **kwargs: bool) -> ShardWriter:
    layout = ShardLayout((H, W, 3))
    with ShardWriter(path, layout, capacity=n, attrs=unit_attrs("train", (W, H)), **kwargs) as w:
        for k in range(n):
            w.append(_record(k))
    return w


def test_deferred_commit_names_the_shard_only_once_committed(tmp_path: Path) -> None:
    path = tmp_path / shard_name(0)
    w = _written(path, defer_commit=True)
    assert not path.exists() and w.tmp_path.is_file() and w.sha256 is None
    digest = w.commit()
    assert path.is_file() and not w.tmp_path.exists()
    assert digest == w.sha256 == sha256_file(path)


def test_deferred_commit_gives_the_same_file_as_a_plain_write(tmp_path: Path) -> None:
    plain = _written(tmp_path / "a" / shard_name(0))
    deferred = _written(tmp_path / "b" / shard_name(0), defer_commit=True)
    deferred.commit()
    assert (tmp_path / "a" / shard_name(0)).read_bytes() == (
        tmp_path / "b" / shard_name(0)
    ).read_bytes()
    assert plain.sha256 == deferred.sha256


def test_abort_of_a_deferred_shard_leaves_nothing(tmp_path: Path) -> None:
    w = _written(tmp_path / shard_name(0), defer_commit=True)
    w.abort()
    w.abort()  # idempotent
    assert list(tmp_path.iterdir()) == []


def test_commit_inside_the_with_block_is_refused(tmp_path: Path) -> None:
    path = tmp_path / shard_name(0)
    layout = ShardLayout((H, W, 3))
    with ShardWriter(path, layout, capacity=1, attrs=unit_attrs("train", (W, H))) as w:
        w.append(_record(0))
        with pytest.raises(ShardError, match="commit before"):
            w.commit()
    assert path.is_file()


def test_a_failed_commit_removes_the_temporary_file(tmp_path: Path) -> None:
    path = tmp_path / "sub" / shard_name(0)
    w = _written(path, defer_commit=True)
    path.mkdir()  # a folder in the way: the rename fails
    (path / "x").write_text("x")
    with pytest.raises(ShardError, match="cannot rename into place"):
        w.commit()
    assert not w.tmp_path.exists() and w.sha256 is None

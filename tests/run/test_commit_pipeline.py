"""The in-process runner commits each shard (checksum, rename, sidecar) in a second thread while
the next shard's samples are made (issue 27), and reuses the images of a frame whose samples
span two shards. What must hold: the same bytes as before, each shard whole under its final
name or absent, and an interrupted run's committed shards recorded for its resume."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import KITTI_ROOT

from calq_common.errors import ShardError
from calq_datagen.run import backends, worker
from calq_datagen.run.config import load_config
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.run.output import PARTIAL_DIR

pytestmark = pytest.mark.usefixtures("shared_data")


def _config() -> Any:
    overrides = {
        "output_size": [64, 24],
        "samples_per_frame": 3,
        "seen_samples_per_frame": 0,
        "samples_per_shard": 2,
    }
    return load_config("kitti_0926", data_root=KITTI_ROOT, overrides=overrides)


def _shards(out: Path) -> list[str]:
    return sorted(p.relative_to(out).as_posix() for p in out.rglob("*.h5"))


class _Frame:
    def __init__(self) -> None:
        self.loads = 0

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        self.loads += 1
        return np.zeros((2, 2, 3), np.uint8), np.ones((2, 2, 3), np.uint8)


def test_the_last_frame_is_decoded_once_and_shared_read_only() -> None:
    a, b = _Frame(), _Frame()
    worker.forget_frames()
    first = worker.load_frame(a)
    assert worker.load_frame(a) is first and a.loads == 1
    assert not first[0].flags.writeable and not first[1].flags.writeable
    worker.load_frame(b)
    worker.load_frame(a)
    assert (a.loads, b.loads) == (2, 1)
    worker.forget_frames()
    worker.load_frame(a)
    assert a.loads == 3
    worker.forget_frames()


def test_a_failed_commit_leaves_earlier_shards_and_no_half_written_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finish = worker.WrittenShard.finish
    calls = {"n": 0}

    def failing(self: worker.WrittenShard) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            self.abort()
            raise ShardError(f"{self.writer.path}: cannot write (injected)")
        return finish(self)

    monkeypatch.setattr(worker.WrittenShard, "finish", failing)
    out = tmp_path / "ds"
    with pytest.raises(ShardError, match="injected"):
        generate(_config(), out, RunOptions(workers=1))
    shards = _shards(out)
    assert shards == ["train/shard-00000.h5"]  # the third shard's temporary file is gone too
    assert (out / PARTIAL_DIR / "train-shard-00000.h5.json").is_file()
    monkeypatch.setattr(worker.WrittenShard, "finish", finish)
    resumed = generate(_config(), out, RunOptions(workers=1))
    assert resumed.kept_shards == 1
    reference = generate(_config(), tmp_path / "ref", RunOptions(workers=1))
    for a, b in zip(resumed.shards, reference.shards, strict=True):
        assert a.sha256 == b.sha256


def test_an_interrupt_waits_for_the_commit_under_way(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    finish, write = worker.WrittenShard.finish, backends.write_shard
    calls = {"n": 0}

    def slow_finish(self: worker.WrittenShard) -> Any:
        time.sleep(0.3)  # still committing when the next shard is interrupted
        return finish(self)

    def interrupted(job: Any, spec: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return write(job, spec)

    monkeypatch.setattr(worker.WrittenShard, "finish", slow_finish)
    monkeypatch.setattr(backends, "write_shard", interrupted)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        generate(_config(), out, RunOptions(workers=1))
    assert _shards(out) == ["train/shard-00000.h5"]
    assert (out / PARTIAL_DIR / "train-shard-00000.h5.json").is_file()

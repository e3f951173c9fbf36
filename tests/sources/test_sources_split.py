"""The frame split: deterministic per seed, by frame, disjoint, stable when frames are added."""

from __future__ import annotations

from pathlib import Path

import pytest

from calq_common.errors import ConfigError, SourceError
from calq_datagen.sources import Frame, split_by_sequence, split_frames
from calq_datagen.synthetic import default_calibration

CALIB = default_calibration()


def _frames(n: int, sequence: str = "seq", start: int = 0) -> list[Frame]:
    return [
        Frame(f"{sequence}/{i:06d}", sequence, i / 10, Path(f"l{i}.png"), Path(f"r{i}.png"), CALIB)
        for i in range(start, start + n)
    ]


def _ids(frames: list[Frame]) -> list[str]:
    return [f.frame_id for f in frames]


def test_split_is_deterministic_disjoint_and_complete():
    frames = _frames(500)
    a, b = split_frames(frames, 0.8, seed=3), split_frames(frames, 0.8, seed=3)
    assert _ids(a["train"]) == _ids(b["train"]) and _ids(a["test"]) == _ids(b["test"])
    train, test = set(_ids(a["train"])), set(_ids(a["test"]))
    assert not train & test and train | test == set(_ids(frames))
    assert 0.74 < len(train) / len(frames) < 0.86
    # input order is kept within each split
    assert _ids(a["train"]) == sorted(train)
    other = split_frames(frames, 0.8, seed=4)
    assert set(_ids(other["test"])) != test


def test_adding_frames_does_not_move_the_others():
    few, many = _frames(100), _frames(300)
    a, b = split_frames(few, 0.7, seed=1), split_frames(many, 0.7, seed=1)
    assert set(_ids(a["test"])) == set(_ids(b["test"])) & set(_ids(few))
    # the draw is a property of the frame id, not of its position
    shuffled = list(reversed(few))
    assert set(_ids(split_frames(shuffled, 0.7, seed=1)["test"])) == set(_ids(a["test"]))


def test_small_sequences_get_both_splits_and_extremes_are_honoured():
    for n in (2, 3, 5):
        for seed in range(20):
            s = split_frames(_frames(n), 0.8, seed=seed)
            assert s["train"] and s["test"]
    assert not split_frames(_frames(10), 1.0)["test"]
    assert not split_frames(_frames(10), 0.0)["train"]
    assert split_frames([], 0.8) == {"train": [], "test": []}
    with pytest.raises(ConfigError, match=r"split ratio"):
        split_frames(_frames(3), 1.5)
    with pytest.raises(SourceError, match=r"appears twice"):
        split_frames(_frames(3) + _frames(1), 0.8)


def test_split_by_sequence():
    frames = _frames(4, "drive_a") + _frames(3, "drive_b") + _frames(2, "other")
    s = split_by_sequence(frames, ["drive_*"])
    assert {f.sequence for f in s["test"]} == {"drive_a", "drive_b"} and len(s["train"]) == 2
    assert len(split_by_sequence(frames, "other")["test"]) == 2
    with pytest.raises(ConfigError, match=r"'nope' matches no sequence"):
        split_by_sequence(frames, ["nope"])
    with pytest.raises(ConfigError, match=r"expected at least one left for training"):
        split_by_sequence(frames, ["*"])

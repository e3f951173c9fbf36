"""The sequence split through the generator: G groups of K consecutive unseen frames sharing
one drift, their datasets, determinism and resume, stats / inspect, and its config errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from calq_common.errors import ConfigError
from calq_datagen.cli import main
from calq_datagen.run.config import SequenceSplitConfig, from_dict
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.run.plan import disturbance_for
from calq_datagen.shards import ShardReader, read_manifest, shard_paths, verify_dataset
from calq_datagen.synthetic.render import first_unseen_frame

G, K = 2, 3
SOURCE = {"kind": "synthetic", "root": "frames", "frames": 5, "image_size": [232, 86]}
BASE = {
    "name": "sequence-tiny",
    "source": SOURCE,
    "d_thr": 0.05,
    "samples_per_frame": 1,
    "output_size": [116, 43],
    "split": {"ratio": 0.6, "seed": 0},
    "samples_per_shard": 4,
    "labels": ["wode", "misalignment_px", "depth_error"],
    "sequence_split": {"groups": G, "frames": K},
}


def _config(root, **extra):
    return from_dict({**BASE, "source": {**SOURCE, "root": str(root)}, **extra})


def _split(out: Path, split: str) -> dict[str, np.ndarray]:
    parts = []
    for path in shard_paths(out, split):
        with ShardReader(path) as r:
            parts.append({**r.labels(), **r.sequence()})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sequence")
    out = tmp / "out"
    result = generate(_config(tmp / "src"), out, RunOptions(workers=1))
    return tmp, out, result


def test_the_key_parses_with_its_default_and_stays_out_of_older_hashes():
    cfg = _config("frames")
    assert cfg.sequence_split == SequenceSplitConfig(groups=G, frames=K)
    assert _config("frames", sequence_split={"groups": 4}).sequence_split.frames == 10
    plain = {k: v for k, v in BASE.items() if k != "sequence_split"}
    assert "sequence_split" not in from_dict(plain).to_dict()
    assert from_dict(cfg.to_dict()) == cfg


def test_groups_of_consecutive_unseen_frames_share_one_drift(dataset):
    _, out, _ = dataset
    manifest = read_manifest(out)
    assert manifest["totals"]["sequence"] == G * K and manifest["frames"]["sequence"] == G * K
    seq = _split(out, "sequence")
    np.testing.assert_array_equal(seq["sequence_id"], np.repeat(np.arange(G), K))
    np.testing.assert_array_equal(seq["sequence_pos"], np.tile(np.arange(K), G))
    index = np.array([int(f.rsplit("/", 1)[1]) for f in seq["frame"]])
    seen = {str(f) for s in ("train", "test") for f in _split(out, s)["frame"]}
    last = max(int(f.rsplit("/", 1)[1]) for f in seen)
    assert not seen & set(seq["frame"])
    assert index[0] == first_unseen_frame(0, last) and index[0] > last
    np.testing.assert_array_equal(np.diff(index), 1)  # consecutive across the whole split
    first = manifest["totals"]["train"] + manifest["totals"]["test"]
    np.testing.assert_array_equal(seq["sample_index"], first + np.arange(G * K))
    for g in range(G):
        rows = seq["sequence_id"] == g
        d = disturbance_for(0, first + g * K, (0.05,) * 6, 1.5)
        np.testing.assert_array_equal(seq["disturbance"][rows], np.tile(d, (K, 1)))
        for name in ("wode", "delta", "misalignment_px", "depth_error"):
            assert np.unique(seq[name][rows]).size == 1, name
    assert not np.array_equal(seq["disturbance"][0], seq["disturbance"][K])
    # the frames differ (the drive moves on), the shards carry the split's attributes
    with ShardReader(shard_paths(out, "sequence")[0]) as r:
        left0, _ = r.pair(0)
        left1, _ = r.pair(1)
        assert r.split == "sequence" and r.attrs["sampling"] == "uniform"
    assert not np.array_equal(left0, left1)
    assert verify_dataset(out).ok


def test_other_splits_are_unchanged_by_a_sequence_split(dataset):
    tmp, out, _ = dataset
    plain = {k: v for k, v in BASE.items() if k != "sequence_split"}
    generate(from_dict({**plain, "source": {**SOURCE, "root": str(tmp / "src")}}), tmp / "plain")
    for split in ("train", "test"):
        a, b = _split(out, split), _split(tmp / "plain", split)
        for key in ("wode", "disturbance", "frame", "sample_index", "misalignment_px"):
            np.testing.assert_array_equal(a[key], b[key])


def test_a_rerun_keeps_every_shard_and_another_run_is_identical(dataset, tmp_path):
    tmp, out, first = dataset
    again = generate(_config(tmp / "src"), out, RunOptions(workers=1))
    assert again.kept_shards == len(first.shards) and again.generated_shards == 0
    assert f"seen 0, sequence {G * K})" in again.summary()
    other = generate(_config(tmp / "src"), tmp_path / "again", RunOptions(workers=2))
    for a, b in zip(first.shards, other.shards, strict=True):
        assert a.sha256 == b.sha256


def test_stats_and_inspect_accept_the_split(dataset, capsys, tmp_path):
    _, out, _ = dataset
    with pytest.raises(SystemExit) as info:
        main(["stats", "--shards", str(out), "--json"])
    assert info.value.code in (0, None)
    stats = json.loads(capsys.readouterr().out)
    assert stats["splits"]["sequence"]["n"] == G * K
    png = tmp_path / "s.png"
    with pytest.raises(SystemExit) as info:
        main(
            [
                "inspect",
                "--shards",
                str(out),
                "--split",
                "sequence",
                "--index",
                "4",
                "--out",
                str(png),
            ]
        )
    assert info.value.code in (0, None) and png.is_file()
    assert "sequence 1 position 1" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({"groups": 0}, "sequence_split.groups: expected an integer >= 1"),
        ({"groups": 2, "frames": 0}, "sequence_split.frames: expected an integer >= 1"),
        ({"frames": 3}, "missing required key sequence_split.groups"),
        ({"groups": 2, "length": 3}, "unknown key sequence_split.'length'"),
    ],
)
def test_bad_sequence_split_values_are_one_line(value, message):
    with pytest.raises(ConfigError) as info:
        _config("frames", sequence_split=value)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_a_sequence_split_on_another_source_is_one_line_exit_2(tmp_path, capsys):
    path = tmp_path / "p.yaml"
    cfg = {**BASE, "source": {"kind": "kitti", "root": str(tmp_path)}}
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(SystemExit) as info:
        main(["generate", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "sequence_split" in err and "synthetic" in err and "kitti" in err

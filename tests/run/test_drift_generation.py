"""Drift geometry and the drift split through the generator, and their config errors."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from calq_common.errors import ConfigError
from calq_datagen.cli import main
from calq_datagen.run.config import from_dict
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.shards import ShardReader, read_manifest, shard_paths


def _config(root, **extra):
    return from_dict(
        {
            "name": "drift-tiny",
            "source": {
                "kind": "synthetic",
                "root": str(root),
                "frames": 5,
                "image_size": [348, 128],
            },
            "d_thr": 0.05,
            "samples_per_frame": 2,
            "output_size": [348, 128],
            "split": {"ratio": 0.6, "seed": 0},
            **extra,
        }
    )


def _pairs(out, split):
    lefts, rights = [], []
    for path in shard_paths(out, split):
        with ShardReader(path) as r:
            for i in range(len(r)):
                left, right = r.pair(i)
                lefts.append(left)
                rights.append(right)
    return lefts, rights


def test_drift_geometry_and_drift_split_end_to_end(tmp_path):
    cfg = _config(tmp_path / "src", geometry="drift", drift_split={"samples_per_frame": 3})
    out = tmp_path / "out"
    generate(cfg, out, RunOptions(workers=1))
    totals = read_manifest(out)["totals"]
    assert totals["train"] == 8 and totals["test"] == 2 and totals["drift"] == 3
    lefts, rights = _pairs(out, "train")
    # both samples of a frame share the left image exactly; their right images differ
    assert np.array_equal(lefts[0], lefts[1]) and not np.array_equal(rights[0], rights[1])
    drift_lefts, _ = _pairs(out, "drift")
    test_lefts, _ = _pairs(out, "test")
    assert np.array_equal(drift_lefts[0], test_lefts[0])  # same stored rectification and crop


def test_paper_run_is_unchanged_by_a_drift_split(tmp_path):
    plain, split = tmp_path / "a", tmp_path / "b"
    generate(_config(tmp_path / "src"), plain, RunOptions(workers=1))
    generate(_config(tmp_path / "src", drift_split={"samples_per_frame": 1}), split, RunOptions())
    for name in ("train", "test"):
        a, _ = _pairs(plain, name)
        b, _ = _pairs(split, name)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert read_manifest(split)["totals"]["drift"] == 1
    assert "drift" not in read_manifest(plain)["totals"]


def test_drift_split_needs_a_synthetic_source():
    data = {
        "name": "k",
        "source": {"kind": "kitti", "root": "x"},
        "d_thr": 0.05,
        "samples_per_frame": 1,
        "drift_split": {"samples_per_frame": 2},
    }
    with pytest.raises(ConfigError, match="drift_split: expected no drift split on a kitti source"):
        from_dict(data)


@pytest.mark.parametrize("value", ["drifted", 3])
def test_bad_geometry_is_one_clear_line_exit_2(tmp_path, capsys, value):
    path = tmp_path / "p.yaml"
    cfg = {
        "name": "x",
        "source": {"kind": "synthetic", "root": str(tmp_path / "s"), "frames": 3},
        "d_thr": 0.05,
        "samples_per_frame": 1,
        "geometry": value,
    }
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(SystemExit) as info:
        main(["generate", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and len(err.splitlines()) == 1
    assert "geometry" in err and "paper" in err and "drift" in err and "Traceback" not in err

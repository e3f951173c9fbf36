"""`sampling: balanced` through the generator: the key, which splits it balances, the shard
attributes and manifest, flatter train labels than a uniform run's, the same test samples, and
its errors."""

from __future__ import annotations

import hashlib

import h5py
import numpy as np
import pytest
import yaml

from calq_common.errors import ConfigError
from calq_datagen.analysis.stats import dataset_stats, format_stats
from calq_datagen.cli import main
from calq_datagen.geometry.balance import draw_balanced, label_balance, wode_label_function
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.run.config import from_dict
from calq_datagen.run.generate import RunOptions, generate
from calq_datagen.run.plan import disturbance_for, sample_rng
from calq_datagen.run.sampling import BalanceRecipe, cached_balance, disturbance_of
from calq_datagen.run.spec import RunSpec, SequenceSplitLayout
from calq_datagen.shards import ShardReader, read_manifest, shard_paths
from calq_datagen.shards.info import DatasetInfo
from calq_datagen.shards.verify import verify_dataset
from calq_datagen.synthetic.render import default_calibration

SOURCE = {"kind": "synthetic", "root": "frames", "frames": 5, "image_size": [232, 86]}
BASE = {
    "name": "balance-tiny",
    "source": SOURCE,
    "d_thr": 0.05,
    "samples_per_frame": 30,
    "seen_samples_per_frame": 2,
    "output_size": [116, 43],
    "split": {"ratio": 0.6, "seed": 0},
    "samples_per_shard": 64,
}
D_THR = (0.05,) * 6


def _config(root, **extra):
    return from_dict({**BASE, "source": {**SOURCE, "root": str(root)}, **extra})


def _spec(sampling: str, sequence: SequenceSplitLayout | None = None) -> RunSpec:
    spec, calib = RectificationSpec(), default_calibration().to_json()
    info = DatasetInfo(calib, D_THR, 1.0, 1.5, 7, spec, "{}", (512, 1392, 3), sampling=sampling)
    return RunSpec(out="/nowhere", info=info, sequence=sequence)


def _flatness(values: np.ndarray, high: float, bins: int = 5) -> float:
    counts, _ = np.histogram(values, bins=bins, range=(0.0, high))
    return counts.max() / max(1, counts.min())


def _arrays(path) -> dict[str, bytes]:
    with h5py.File(path) as f:
        return {k: f[k][()].tobytes() for k in f if k != "frame"} | {
            "frame": "\n".join(f["frame"].asstr()[()]).encode()
        }


def test_the_key_defaults_to_uniform_and_keeps_the_hash():
    cfg = _config("frames")
    assert cfg.sampling == "uniform" and "sampling" not in cfg.to_dict()
    assert _config("frames", sampling="uniform").config_hash() == cfg.config_hash()
    balanced = _config("frames", sampling="balanced")
    assert balanced.to_dict()["sampling"] == "balanced"
    assert balanced.config_hash() != cfg.config_hash()
    assert from_dict(balanced.to_dict()) == balanced


def test_balanced_draws_only_train_and_seen_and_is_deterministic_per_index():
    calib = default_calibration()
    uniform, balanced = _spec("uniform"), _spec("balanced")
    for k in (0, 5, 123):
        u = disturbance_for(7, k, D_THR, 1.5)
        for split in ("test", "drift"):
            np.testing.assert_array_equal(disturbance_of(balanced, calib, split, k), u)
        for split in ("train", "seen"):
            np.testing.assert_array_equal(disturbance_of(uniform, calib, split, k), u)
            b = disturbance_of(balanced, calib, split, k)
            assert not np.array_equal(b, u)
            np.testing.assert_array_equal(b, disturbance_of(balanced, calib, split, k))
    # a sequence sample draws (uniformly) with its group's first index
    layout = SequenceSplitLayout(offset=100, frames=4)
    spec = _spec("balanced", layout)
    for k in range(100, 108):
        first = 100 + 4 * ((k - 100) // 4)
        expected = disturbance_for(7, first, D_THR, 1.5)
        np.testing.assert_array_equal(disturbance_of(spec, calib, "sequence", k), expected)


def test_a_harm_primary_in_paper_geometry_is_one_line():
    # labels[0] is always wode in a pipeline today (wode first): this guards the API
    recipe = BalanceRecipe("depth_error", "paper", D_THR, 1.5, RectificationSpec(), (8.0,))
    with pytest.raises(ConfigError) as info:
        cached_balance(default_calibration(), recipe)
    message = str(info.value)
    assert "\n" not in message and message.startswith("sampling:")
    assert "depth_error" in message and "drift" in message


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sampling")
    src = tmp / "src"
    uniform, balanced = tmp / "uniform", tmp / "balanced"
    generate(_config(src), uniform, RunOptions(workers=1))
    generate(_config(src, sampling="balanced"), balanced, RunOptions(workers=1))
    return src, uniform, balanced


def _wode(out, split) -> np.ndarray:
    return np.concatenate(
        [ShardReader(p).labels()["wode"].astype(np.float64) for p in shard_paths(out, split)]
    )


def test_balanced_train_labels_are_flatter_and_test_samples_the_same(runs):
    _, uniform, balanced = runs
    with ShardReader(shard_paths(balanced, "train")[0]) as r:
        attrs = r.attrs
    assert attrs["sampling"] == "balanced" and attrs["label_high"] > 2.0
    with ShardReader(shard_paths(uniform, "train")[0]) as r:
        assert r.attrs["sampling"] == "uniform" and "label_high" not in r.attrs
    assert read_manifest(balanced)["sampling"] == "balanced" and verify_dataset(balanced).ok
    assert "sampling" not in read_manifest(uniform)
    high = float(attrs["label_high"])
    flat_b = _flatness(_wode(balanced, "train"), high)
    flat_u = _flatness(_wode(uniform, "train"), high)
    assert flat_b < 2.5 and flat_u > 4 * flat_b, (flat_b, flat_u)
    for a, b in zip(shard_paths(uniform, "test"), shard_paths(balanced, "test"), strict=True):
        assert _arrays(a) == _arrays(b)


def test_stats_show_the_flatness(runs):
    _, uniform, balanced = runs
    b, u = dataset_stats(balanced), dataset_stats(uniform)
    assert b.sampling == "balanced" and u.sampling == "uniform"
    flat_b, flat_u = b.splits["train"].flatness, u.splits["train"].flatness
    assert flat_b is not None and flat_u is not None and flat_b.high == flat_u.high
    assert flat_b.ratio < 4 and flat_u.ratio > 2 * flat_b.ratio
    assert "flatness max/min" in format_stats(b)


def test_a_balanced_run_does_not_depend_on_the_workers(runs, tmp_path):
    src, _, balanced = runs
    generate(_config(src, sampling="balanced"), tmp_path / "w2", RunOptions(workers=2))
    for a in shard_paths(balanced):
        b = tmp_path / "w2" / a.relative_to(balanced)
        assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()


def test_drift_geometry_stores_the_balanced_draws(tmp_path):
    cfg = _config(tmp_path / "src", sampling="balanced", geometry="drift", samples_per_frame=2)
    generate(cfg, tmp_path / "out", RunOptions(workers=1))
    path = shard_paths(tmp_path / "out", "train")[0]
    with ShardReader(path) as r:
        labels, calib, high = r.labels(), r.calibration, r.attrs["label_high"]
    d_thr = np.full(6, 0.05)
    balance = label_balance(wode_label_function(calib, d_thr, 1.5), d_thr, 1.5)
    assert balance.high == high
    for k, d, wode in zip(
        labels["sample_index"], labels["disturbance"], labels["wode"], strict=True
    ):
        draw = draw_balanced(sample_rng(0, int(k)), balance)
        np.testing.assert_array_equal(d, draw.disturbance)
        assert wode == pytest.approx(draw.target, abs=1e-4)  # the stored label is the exact one


@pytest.mark.parametrize("value", ["flat", 1])
def test_a_bad_sampling_is_one_line_exit_2(tmp_path, capsys, value):
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({**BASE, "sampling": value}))
    with pytest.raises(SystemExit) as info:
        main(["generate", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert info.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "sampling" in err and "uniform" in err and "balanced" in err

"""Statistics, histograms, verify and inspect on small hand-made datasets with known labels."""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest

from calq_common.errors import ShardError
from calq_datagen.analysis.sample_view import inspect_sample, locate_sample
from calq_datagen.analysis.stats import (
    dataset_stats,
    format_stats,
    nice_bin_width,
    plot_stats,
    text_histogram,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.shards import (
    SCHEMA_VERSION,
    SampleRecord,
    ShardLayout,
    ShardReader,
    ShardWriter,
    shard_name,
    write_manifest,
)
from calq_datagen.shards.verify import verify_dataset

H, W = 24, 64
PIPELINE = json.dumps({"name": "unit"}, separators=(",", ":"))
CONFIG_HASH = hashlib.sha256(PIPELINE.encode()).hexdigest()
# wode values per split, chosen so that the statistics are known exactly
WODE = {"train": [0.0, 0.5, 1.0, 1.5, 2.0, 0.25], "test": [0.2, 1.2]}


def _calibration() -> StereoCalibration:
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 12.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(K, np.zeros(5), K, np.zeros(5), np.eye(3), [-0.5, 0, 0], (W, H))


def _make_dataset(root, per_shard: int = 4):
    entries = []
    k = 0
    for split, values in WODE.items():
        for s, a in enumerate(range(0, len(values), per_shard)):
            chunk = values[a : a + per_shard]
            rel = f"{split}/{shard_name(s)}"
            attrs = {
                "calibration": _calibration().to_json(),
                "d_thr": [0.05] * 6,
                "delta_thr": 0.01,
                "range_factor": 1.5,
                "seed": 0,
                "split": split,
                "output_size": [W, H],
                "pipeline": PIPELINE,
            }
            with ShardWriter(
                root / rel, ShardLayout((H, W, 3)), capacity=len(chunk), attrs=attrs
            ) as w:
                for j, v in enumerate(chunk):
                    img = np.full((H, W, 3), 10 * (k + j), np.uint8)
                    d = np.full(6, 0.075 * (2 * v / 2.0 - 1.0))
                    w.append(
                        SampleRecord(
                            left=img,
                            right=img,
                            wode=v,
                            delta=v * 0.01,
                            disturbance=d,
                            weights=np.ones(6),
                            crop=(0, 0, W, H),
                            frame=f"f{k + j}",
                            sample_index=k + j,
                        )
                    )
            entries.append(
                {
                    "path": rel,
                    "split": split,
                    "count": len(chunk),
                    "start": k,
                    "stop": k + len(chunk),
                    "sha256": w.sha256,
                }
            )
            k += len(chunk)
    totals = {s: len(v) for s, v in WODE.items()} | {"seen": 0, "all": k}
    write_manifest(
        root,
        {
            "schema_version": SCHEMA_VERSION,
            "calq_version": "0.1.0",
            "config": {"name": "unit"},
            "config_hash": CONFIG_HASH,
            "shards": entries,
            "totals": totals,
        },
    )
    return entries


@pytest.fixture
def dataset(tmp_path):
    root = tmp_path / "ds"
    _make_dataset(root)
    return root


def test_stats_per_split_golden(dataset):
    stats = dataset_stats(dataset)
    assert list(stats.splits) == ["train", "test"]
    train = stats.splits["train"].summary()
    assert train["n"] == 6 and train["image_shape"] == [H, W, 3]
    w = train["wode"]
    assert w["min"] == 0.0 and w["max"] == 2.0
    assert w["mean"] == pytest.approx(5.25 / 6)
    assert w["p50"] == pytest.approx(0.75)
    assert w["share_above_1"] == pytest.approx(2 / 6)
    assert train["disturbance_abs_max"]["x"] == pytest.approx(0.075)
    d = stats.to_dict()
    assert d["total"] == 8 and d["splits"]["test"]["wode"]["max"] == pytest.approx(1.2)
    json.dumps(d)


def test_stats_on_one_shard(dataset):
    stats = dataset_stats(dataset / "train" / shard_name(1))
    assert list(stats.splits) == ["train"] and stats.splits["train"].n == 2


def test_text_report_and_histogram(dataset):
    text = format_stats(dataset_stats(dataset))
    assert "[train] 6 samples, images 64x24x3" in text
    assert "above 1.0: 33.3 %" in text
    hist = text_histogram(np.array([0.05, 0.05, 0.15, 1.95]))
    lines = hist.splitlines()
    assert len(lines) == 20
    assert lines[0] == "   0.0- 0.1       2 " + "#" * 40
    assert lines[1] == "   0.1- 0.2       1 " + "#" * 20
    assert lines[-1].startswith("   1.9- 2.0       1 #")
    assert text_histogram(np.array([])) == "  (no values)"


def test_plot_writes_a_png(dataset, tmp_path):
    out = plot_stats(dataset_stats(dataset), tmp_path / "plots" / "stats.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.parent.glob("*.tmp*"))


def test_verify_ok_then_flipped_byte_is_caught(dataset):
    result = verify_dataset(dataset)
    assert result.ok and result.checked == 3 and result.checksums
    shard = dataset / "train" / shard_name(0)
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    result = verify_dataset(dataset)
    assert not result.ok and list(result.bad) == ["train/shard-00000.h5"]
    assert "checksum" in result.bad["train/shard-00000.h5"][0]


def test_verify_missing_unlisted_and_count(dataset):
    (dataset / "test" / shard_name(0)).rename(dataset / "test" / shard_name(5))
    result = verify_dataset(dataset)
    assert result.bad["test/shard-00000.h5"] == ["missing"]
    assert result.bad["test/shard-00005.h5"] == ["not listed in the manifest"]


def test_verify_without_manifest_checks_schema(dataset):
    (dataset / "manifest.json").unlink()
    result = verify_dataset(dataset)
    assert result.ok and not result.checksums and result.checked == 3
    with pytest.raises(ShardError, match="no such dataset"):
        verify_dataset(dataset / "nothing")


def test_locate_and_inspect(dataset, tmp_path):
    assert locate_sample(dataset, 0) == (dataset / "train" / shard_name(0), 0)
    assert locate_sample(dataset, 5) == (dataset / "train" / shard_name(1), 1)
    assert locate_sample(dataset, 1, split="test") == (dataset / "test" / shard_name(0), 1)
    with pytest.raises(ShardError, match="has only 8 samples"):
        locate_sample(dataset, 8)
    info = inspect_sample(dataset, 4, tmp_path / "pair.png")
    assert info["frame"] == "f4" and info["wode"] == pytest.approx(2.0)
    assert (tmp_path / "pair.png").read_bytes()[:4] == b"\x89PNG"


# -- the other labels (e_epi, and the harm labels of schema 2) ------------------------------

MISALIGNMENT = [0.0, 1.0, 2.0, 3.0, 4.0, 30.0]
HARM_DATASETS = ("misalignment_px", "depth_error", "depth_error_exact")


@pytest.fixture
def harm_reader(monkeypatch):
    """Today's reader returns no schema-2 label datasets: let it return them as the new one
    does (a no-op once it does)."""
    labels = ShardReader.labels

    def with_harm(self):
        out = labels(self)
        f = self._h5()
        for name in HARM_DATASETS:
            if name in f and name not in out:
                out[name] = f[name][()]
        return out

    monkeypatch.setattr(ShardReader, "labels", with_harm)


def _labelled_dataset(root):
    """6 train samples with e_epi (one NaN), misalignment_px, depth_error and
    depth_error_exact (two NaN), and label_thresholds; no manifest."""
    shard = root / "train" / shard_name(0)
    attrs = {
        "calibration": _calibration().to_json(),
        "d_thr": [0.05] * 6,
        "delta_thr": 0.01,
        "range_factor": 1.5,
        "seed": 0,
        "split": "train",
        "output_size": [W, H],
        "pipeline": PIPELINE,
    }
    layout = ShardLayout((H, W, 3), extra_labels=("e_epi", "matches"))
    with ShardWriter(shard, layout, capacity=6, attrs=attrs) as w:
        for j, v in enumerate(WODE["train"]):
            img = np.full((H, W, 3), 10 * j, np.uint8)
            e = np.nan if j == 5 else 0.5 * j
            w.append(
                SampleRecord(
                    img,
                    img,
                    v,
                    v * 0.01,
                    np.zeros(6),
                    np.ones(6),
                    (0, 0, W, H),
                    f"f{j}",
                    j,
                    extra={"e_epi": e, "matches": 10},
                )
            )
    with h5py.File(shard, "r+") as f:
        f.create_dataset("misalignment_px", data=np.array(MISALIGNMENT))
        f.create_dataset("depth_error", data=np.array(MISALIGNMENT) / 100)
        f.create_dataset("depth_error_exact", data=np.array([0.0, 0.01, np.nan, 0.03, np.nan, 0.3]))
        f.attrs["labels"] = json.dumps(["wode", "misalignment_px", "depth_error", "e_epi"])
        f.attrs["label_thresholds"] = json.dumps({"wode": 1.0, "misalignment_px": 2.5})
    return root


def test_stats_know_every_label(tmp_path, harm_reader):
    stats = dataset_stats(_labelled_dataset(tmp_path))
    train = stats.splits["train"]
    assert list(train.labels) == ["misalignment_px", "depth_error", "e_epi", "depth_error_exact"]
    d = train.summary()
    m = d["misalignment_px"]
    assert m["min"] == 0.0 and m["max"] == 30.0 and m["p50"] == pytest.approx(2.5)
    assert m["threshold"] == 2.5 and m["share_above_threshold"] == pytest.approx(0.5)
    assert d["e_epi"]["median"] == pytest.approx(1.0) and d["e_epi"]["p50"] == pytest.approx(1.0)
    assert d["e_epi"]["nan_share"] == pytest.approx(1 / 6)
    exact = d["depth_error_exact"]
    assert exact["nan_share"] == pytest.approx(2 / 6) and exact["max"] == pytest.approx(0.3)
    assert "share_above_threshold" not in d["depth_error"]
    json.dumps(stats.to_dict())
    text = format_stats(stats)
    assert "  e_epi median 1.00 px, NaN (too few matches) 16.7 %" in text
    assert "  misalignment_px (px) min 0 p5 0.25 " in text
    assert "above 2.5 (d_thr): 50.0 %" in text
    assert "  depth_error_exact (relative) min 0 " in text and "NaN 33.3 %" in text
    assert "   0.0- 2.0       2 " + "#" * 40 in text  # misalignment: bins of 2 px
    assert "  0.00-0.02       2 " + "#" * 40 in text  # depth_error: bins of 0.02
    png = plot_stats(stats, tmp_path / "labels.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_wode_only_shards_keep_their_report(dataset):
    train = dataset_stats(dataset).splits["train"]
    assert train.labels == {} and train.e_epi is None
    keys = {"n", "image_shape", "wode", "disturbance_abs_max", "flatness"}
    assert set(train.summary()) == keys


def test_stats_report_the_flatness_of_every_split(dataset):
    stats = dataset_stats(dataset)
    d = json.loads(json.dumps(stats.to_dict()))
    assert d["sampling"] == "uniform"
    for split, n in (("train", 6), ("test", 2)):
        flat = d["splits"][split]["flatness"]
        assert flat["label"] == "wode" and len(flat["counts"]) == 10
        assert sum(flat["counts"]) + flat["above"] == n
    text = format_stats(stats)
    assert "uniform sampling" in text.splitlines()[0]
    assert "  wode on [0, " in text and "(L_hi) in 10 bins" in text


def test_inspect_names_every_label(tmp_path, harm_reader):
    info = inspect_sample(_labelled_dataset(tmp_path), 4, tmp_path / "pair.png")
    assert info["labels"]["misalignment_px"] == 4.0
    assert np.isnan(info["labels"]["depth_error_exact"])
    assert list(info["labels"]) == ["misalignment_px", "depth_error", "e_epi", "depth_error_exact"]


def test_nice_bin_width():
    assert nice_bin_width(np.array([0.0, 30.0])) == 2.0
    assert nice_bin_width(np.array([0.3])) == pytest.approx(0.02)
    assert nice_bin_width(np.array([np.nan])) == 0.1


def test_label_summary_counts_nan_and_infinite_apart():
    """A harm label is infinite where stereo has no positive disparity left; that is not a
    missing value (NaN) and the summary says which is which."""
    from calq_datagen.analysis.stats import _label_summary

    m = _label_summary(np.array([0.1, np.inf, np.nan, 0.3]), None)
    assert m["nan_share"] == 0.25 and m["inf_share"] == 0.25
    assert m["min"] == 0.1 and m["max"] == 0.3

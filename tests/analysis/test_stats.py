"""Statistics, histograms, verify and inspect on small hand-made datasets with known labels."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from calq_common.errors import ShardError
from calq_datagen.analysis.stats import (
    dataset_stats,
    format_stats,
    inspect_sample,
    locate_sample,
    plot_stats,
    text_histogram,
    verify_dataset,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.shards import (
    SCHEMA_VERSION,
    SampleRecord,
    ShardLayout,
    ShardWriter,
    shard_name,
    write_manifest,
)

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

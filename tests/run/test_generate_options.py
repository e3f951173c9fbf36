"""Generator options: e_epi labels, compression, grayscale EuRoC, calibration override."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EUROC_ROOT, KITTI_CALIB, KITTI_ROOT

from calq_datagen.analysis.stats import dataset_stats
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.run.config import load_config
from calq_datagen.run.generate import generate
from calq_datagen.shards import ShardReader, shard_paths
from calq_datagen.shards.verify import verify_dataset

pytestmark = pytest.mark.usefixtures("shared_data")


def _all(root, key):
    out = []
    for p in shard_paths(root):
        with ShardReader(p) as r:
            out.append(r.labels()[key])
    return np.concatenate(out)


def test_e_epi_labels_are_stored_and_reproducible(tmp_path):
    cfg = load_config("kitti_0926", data_root=KITTI_ROOT).replace(
        labels=["wode", "e_epi"],
        output_size=[348, 128],
        samples_per_frame=1,
        seen_samples_per_frame=0,
        max_frames=2,
    )
    generate(cfg, tmp_path / "ds")
    assert verify_dataset(tmp_path / "ds").ok
    for p in shard_paths(tmp_path / "ds"):
        with ShardReader(p) as r:
            labels = r.labels()
            assert labels["e_epi"].dtype == np.float64 and labels["matches"].dtype == np.int32
            for i in range(len(r)):
                e = epipolar_error(*r.pair(i))
                assert labels["matches"][i] == e.matches > 0
                np.testing.assert_equal(labels["e_epi"][i], e.e_epi)
    stats = dataset_stats(tmp_path / "ds")
    assert stats.splits["train"].e_epi is not None


@pytest.mark.parametrize("compression", ["lzf", "blosc-lz4"])
def test_compressed_dataset_holds_the_same_samples(tmp_path, compression):
    if compression == "blosc-lz4":
        pytest.importorskip("hdf5plugin")
    base = load_config("kitti_0926", data_root=KITTI_ROOT).replace(
        output_size=[64, 24], samples_per_frame=1, seen_samples_per_frame=0, samples_per_shard=3
    )
    generate(base, tmp_path / "none")
    generate(base.replace(compression=compression), tmp_path / "c")
    assert verify_dataset(tmp_path / "c").ok
    for a, b in zip(shard_paths(tmp_path / "none"), shard_paths(tmp_path / "c"), strict=True):
        with ShardReader(a) as ra, ShardReader(b) as rb:
            assert len(ra) == len(rb)
            for i in range(len(ra)):
                np.testing.assert_array_equal(ra.pair(i)[1], rb.pair(i)[1])
            np.testing.assert_array_equal(ra.labels()["wode"], rb.labels()["wode"])


def test_euroc_grayscale_pairs_are_stored_with_one_channel(tmp_path):
    cfg = load_config("euroc_v101", data_root=EUROC_ROOT).replace(
        output_size=[94, 60], samples_per_frame=1, seen_samples_per_frame=1
    )
    result = generate(cfg, tmp_path / "ds")
    assert result.image_shape == (60, 94, 1)
    assert result.totals["train"] + result.totals["test"] == 6
    assert verify_dataset(tmp_path / "ds").ok
    with ShardReader(shard_paths(tmp_path / "ds", "train")[0]) as r:
        assert r.pair(0)[0].shape == (60, 94, 1)
        assert r.calibration.image_size == (752, 480)
        assert r.attrs["d_thr"] == [0.025] * 6


def test_calibration_override_is_used_for_labels(tmp_path):
    # the same file under another path: the override is loaded and labels are unchanged
    copy = tmp_path / "calib_cam_to_cam.txt"
    copy.write_bytes(KITTI_CALIB.read_bytes())
    base = load_config("kitti_0926", data_root=KITTI_ROOT).replace(
        output_size=[64, 24], samples_per_frame=1, seen_samples_per_frame=0, max_frames=2
    )
    over = base.replace(source={**base.to_dict()["source"], "calibration": str(copy)})
    generate(base, tmp_path / "a")
    generate(over, tmp_path / "b")
    np.testing.assert_array_equal(_all(tmp_path / "a", "wode"), _all(tmp_path / "b", "wode"))
    with ShardReader(shard_paths(tmp_path / "b")[0]) as r:
        assert r.calibration.source.startswith(str(copy))
    with ShardReader(shard_paths(tmp_path / "a")[0]) as r:
        assert r.calibration.source.startswith(str(KITTI_CALIB))

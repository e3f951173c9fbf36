"""Harm labels in a small generation (synthetic source, paper geometry): the shards hold the
rectification each sample was made with, the two labels and their exact forms from the rendered
depth, the thresholds in the attributes; asking for them leaves images and WODE as they were."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.harm import harm_labels
from calq_datagen.geometry.sample import paper_rig
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.run.config import from_dict
from calq_datagen.run.generate import generate
from calq_datagen.shards import ShardReader, shard_paths, verify_shard
from calq_datagen.synthetic.depthmap import depth_path_for, read_inverse_depth

BASE = {
    "name": "labels_tiny",
    "source": {"kind": "synthetic", "root": "frames", "frames": 3, "image_size": [232, 86]},
    "d_thr": 0.05,
    "samples_per_frame": 2,
    "output_size": [116, 43],
    "split": {"ratio": 0.7, "seed": 0},
    "samples_per_shard": 4,
}
HARM = ["wode", "misalignment_px", "depth_error"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("labels")
    frames = str(root / "frames")
    source = {**BASE["source"], "root": frames}
    plain = generate(from_dict({**BASE, "source": source}), root / "plain").out
    harm = generate(from_dict({**BASE, "source": source, "labels": HARM}), root / "harm").out
    return Path(frames), plain, harm


def test_labels_leave_images_and_wode_unchanged(runs) -> None:
    _, plain, harm = runs
    for a, b in zip(shard_paths(plain), shard_paths(harm), strict=True):
        assert verify_shard(b) == []
        ra, rb = ShardReader(a), ShardReader(b)
        la, lb = ra.labels(), rb.labels()
        for key in la:
            np.testing.assert_array_equal(la[key], lb[key])
        for i in range(len(ra)):
            np.testing.assert_array_equal(ra.pair(i)[0], rb.pair(i)[0])
            np.testing.assert_array_equal(ra.pair(i)[1], rb.pair(i)[1])
        assert "misalignment_px" not in la and "misalignment_px" in lb


def test_the_shards_hold_labels_rectification_and_thresholds(runs) -> None:
    frames, _, harm = runs
    readers = [ShardReader(p) for p in shard_paths(harm)]
    attrs = readers[0].attrs
    assert attrs["geometry"] == "paper"
    assert attrs["labels"] == [*HARM, "misalignment_px_exact", "depth_error_exact"]
    assert attrs["disparities_px"] == [8.0, 16.0, 32.0, 64.0]
    t = attrs["label_thresholds"]
    assert t["wode"] == 1.0 and t["misalignment_px"] > 1.0 and 0.1 < t["depth_error"] < 10
    calib = readers[0].calibration
    exact = []
    for r in readers:
        labels, rect = r.labels(), r.rectification()
        for i, d in enumerate(labels["disturbance"]):
            want = stereo_rectify(apply_disturbance(calib, d))
            for key in ("R1", "R2", "P1", "P2"):
                np.testing.assert_array_equal(rect[key][i], getattr(want, key))
            h = harm_labels(paper_rig(calib, want), Crop(*labels["crop"][i]))
            assert labels["misalignment_px"][i] == h.misalignment_px
            assert labels["depth_error"][i] == h.depth_error
        exact.append(labels["misalignment_px_exact"])
        assert np.all(np.isfinite(labels["misalignment_px_exact"]))
        assert np.all(labels["depth_error_exact"] >= 0)
    assert (
        np.corrcoef(
            np.concatenate(exact), np.concatenate([r.labels()["misalignment_px"] for r in readers])
        )[0, 1]
        > 0.9
    )
    drive = next(frames.rglob("image_02")).parent
    left = sorted((drive / "image_02" / "data").glob("*.png"))[0]
    inv = read_inverse_depth(depth_path_for(left))
    assert inv.shape == (86, 232) and inv.dtype == np.float32
    assert np.max(inv[inv > 0]) > 1 / 220 and (inv == 0).any()  # street and sky

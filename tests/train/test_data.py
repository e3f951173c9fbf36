"""The shard Dataset and loader: content, order, transforms, statistics, workers, errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from train_support import write_shards

from calq_common.errors import ImageError, ShardError
from calq_datagen import shards
from calq_datagen.shards import ShardReader
from calq_train.data import ShardDataset, compute_normalisation, split_index, to_network_input
from calq_train.loader import EpochShuffleSampler, LoaderSpec, make_loader, to_device


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("shards")
    return write_shards(
        root, {"train": 20, "test": 6}, size=(160, 128), channels=3, per_shard=8, seed=3
    )


def _reference(root, split):
    """Every sample of a split in order, read with ShardReader directly."""
    lefts, rights, wode = [], [], []
    for path in shards.shard_paths(root, split):
        with ShardReader(path) as r:
            for i in range(len(r)):
                a, b = r.pair(i)
                lefts.append(a)
                rights.append(b)
            wode.append(r.labels()["wode"])
    return np.stack(lefts), np.stack(rights), np.concatenate(wode)


def test_split_index_from_manifest(dataset_root):
    index = split_index(dataset_root, "train")
    assert len(index) == 20
    assert [s.count for s in index.shards] == [8, 8, 4]
    assert [s.offset for s in index.shards] == [0, 8, 16]
    k, j = index.locate(np.array([0, 7, 8, 19]))
    assert k.tolist() == [0, 0, 1, 2] and j.tolist() == [0, 7, 0, 3]
    assert len(index.manifest_sha256) == 64


def test_items_equal_the_shards_in_any_order(dataset_root):
    left, right, wode = _reference(dataset_root, "train")
    ds = ShardDataset(dataset_root, "train")
    assert len(ds) == 20 and ds.image_shape == (128, 160, 3)
    order = [17, 3, 8, 8, 0, 19, 9]  # across shards, repeated, unsorted
    batch = ds.__getitems__(order)
    assert batch["left"].dtype == torch.uint8 and batch["left"].shape == (7, 128, 160, 3)
    np.testing.assert_array_equal(batch["left"].numpy(), left[order])
    np.testing.assert_array_equal(batch["right"].numpy(), right[order])
    np.testing.assert_array_equal(batch["target"].numpy()[:, 0], wode[order])
    assert batch["position"].tolist() == order
    one = ds[5]
    np.testing.assert_array_equal(one["left"].numpy(), left[5])
    np.testing.assert_allclose(ds.labels()[:, 0], wode)
    ds.close()


def test_subset_resize_and_grayscale(dataset_root):
    left, _, wode = _reference(dataset_root, "test")
    ds = ShardDataset(dataset_root, "test", input_size=(128, 128), channels=1, positions=[4, 1])
    batch = ds.__getitems__([0, 1])
    assert batch["left"].shape == (2, 128, 128, 1)
    gray = cv2.cvtColor(left[4], cv2.COLOR_RGB2GRAY)
    expected = cv2.resize(gray, (128, 128), interpolation=cv2.INTER_AREA)
    np.testing.assert_array_equal(batch["left"][0, :, :, 0].numpy(), expected)
    np.testing.assert_array_equal(batch["target"].numpy()[:, 0], wode[[4, 1]])
    assert batch["position"].tolist() == [4, 1]


def test_to_network_input_identity_and_channels():
    img = np.random.default_rng(0).integers(0, 256, (128, 160), dtype=np.uint8)
    out = to_network_input(img, (160, 128), 1)
    assert out.shape == (128, 160, 1)
    np.testing.assert_array_equal(out[:, :, 0], img)
    with pytest.raises(ImageError, match="1 channel"):
        to_network_input(img, (160, 128), 3)


def test_normalisation_matches_numpy(dataset_root):
    left, right, _ = _reference(dataset_root, "train")
    ds = ShardDataset(dataset_root, "train")
    norm = compute_normalisation(ds, max_samples=1000)
    pixels = np.concatenate([left, right]).reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose(norm.mean, pixels.mean(axis=0), rtol=1e-9)
    np.testing.assert_allclose(norm.std, pixels.std(axis=0), rtol=1e-9)
    assert not ds._readers  # closed again: nothing open before workers start
    bounded = compute_normalisation(ds, max_samples=4)
    assert bounded.mean != norm.mean


def test_loader_with_workers_equals_in_process(dataset_root):
    ds = ShardDataset(dataset_root, "train")
    seq = [
        {k: v.clone() for k, v in b.items()}
        for b in make_loader(ds, LoaderSpec(6, workers=0, shuffle=True, seed=5))
    ]
    ds.close()
    loader = make_loader(ds, LoaderSpec(6, workers=2, shuffle=True, seed=5))
    par = list(loader)
    assert not ds._readers, "the parent must not open shards for its workers"
    assert [b["left"].shape[0] for b in par] == [6, 6, 6, 2]
    for a, b in zip(seq, par, strict=True):
        for key in a:
            assert torch.equal(a[key], b[key])
    positions = torch.cat([b["position"] for b in par]).tolist()
    assert sorted(positions) == list(range(20)) and positions != list(range(20))
    loader.batch_sampler.sampler.set_epoch(1)
    again = torch.cat([b["position"] for b in loader]).tolist()
    assert again != positions and sorted(again) == list(range(20))


def test_to_device_layout(dataset_root):
    ds = ShardDataset(dataset_root, "test")
    left, _, y = to_device(ds.__getitems__([0, 1]), torch.device("cpu"))
    assert left.shape == (2, 3, 128, 160) and left.dtype == torch.float32
    assert left.is_contiguous(memory_format=torch.channels_last)
    assert float(left.max()) <= 255.0 and y.dtype == torch.float32
    assert torch.equal(left[0, :, 3, 5], ds[0]["left"][3, 5].float())


@pytest.mark.parametrize("world", [1, 2, 3])
def test_sampler_partitions_and_reshuffles(world):
    n = 10
    samplers = [
        EpochShuffleSampler(n, shuffle=True, seed=1, rank=r, world_size=world) for r in range(world)
    ]
    parts = [list(s) for s in samplers]
    assert len({len(p) for p in parts}) == 1  # same number of steps on every process
    assert all(len(p) == len(s) for p, s in zip(parts, samplers, strict=True))
    assert set().union(*map(set, parts)) == set(range(n))
    exact = [
        list(EpochShuffleSampler(n, shuffle=False, rank=r, world_size=world, pad=False))
        for r in range(world)
    ]
    assert sorted(i for part in exact for i in part) == list(range(n))
    for s in samplers:
        s.set_epoch(1)
    assert [list(s) for s in samplers] != parts


def test_errors_name_the_problem(dataset_root, tmp_path, monkeypatch):
    with pytest.raises(ShardError, match="unknown split"):
        ShardDataset(dataset_root, "val")
    with pytest.raises(ShardError, match="'seen' has no samples"):
        ShardDataset(dataset_root, "seen")
    with pytest.raises(ShardError, match="manifest not found"):
        ShardDataset(tmp_path, "train")
    with pytest.raises(ShardError, match="cannot give 3"):
        gray = write_shards(tmp_path / "gray", {"train": 2}, channels=1)
        ShardDataset(gray, "train", channels=3)
    monkeypatch.setattr(shards, "SCHEMA_VERSION", 99)
    other = write_shards(tmp_path / "v99", {"train": 2})
    monkeypatch.undo()
    assert json.loads((other / "manifest.json").read_text())["schema_version"] == 99
    with pytest.raises(ShardError, match="schema_version 99, expected 1"):
        ShardDataset(other, "train")


def test_make_loader_from_a_folder(dataset_root):
    loader = make_loader(dataset_root, LoaderSpec(4, workers=0), "test")
    batches = list(loader)
    assert [len(b["target"]) for b in batches] == [4, 2]
    assert batches[0]["left"].shape == (4, 128, 160, 3)
    with pytest.raises(ShardError, match="needs a split"):
        make_loader(dataset_root, LoaderSpec(4))

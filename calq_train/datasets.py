"""Training on several datasets (issue 25): which folders, whether they fit together, their
union as one dataset, and what the checkpoint records of them.

``fit --shards A --shards B:2`` (or the training config's ``datasets:``) trains on the union
of the folders' train splits, drawn by weight (:class:`calq_train.config.DatasetSource`,
:class:`calq_train.loader.Mix`), and measures test loss and sigma on the union of their test
splits. One network reads them all, so before anything is opened or trained every dataset is
compared with the first (:func:`probe_datasets`): the same output size and channels (the
network's input; with ``grayscale`` every dataset is read grey, so colour and grey datasets
train together), the same geometry (paper or drift: what a sample shows), the same labels
of those the network trains held (a rendered dataset's extra exact labels do not count), and,
when ``wode`` is trained, the same ``d_thr`` (WODE is relative to it). A mismatch is one line
naming both folders and the attribute. The physical labels (``misalignment_px`` in px,
``depth_error``) mean the same under any ``d_thr``: the first dataset's label
thresholds normalise the targets of all.

The checkpoint's ``data`` stays the first dataset's entry (the rig ``check`` prepares live
pairs like); ``data["datasets"]`` lists every dataset: folder, manifest SHA-256 and config
hash, train and test samples, weight, expected share of the train draws, and its rig's
rectification settings. :func:`calq_train.checkpoint.datasets_of` reads it, and an older
checkpoint's single ``data`` as one dataset of weight 1.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from calq_common.errors import CheckpointError, ConfigError, ShardError
from calq_datagen.shards import DatasetInfo
from calq_train.archs import check_spec
from calq_train.archs.base import ModelSpec
from calq_train.checkpoint import datasets_of, rectify_settings
from calq_train.config import DatasetSource, TrainConfig
from calq_train.data import (
    ShardDataset,
    SplitIndex,
    _uint8_buffer,
    batch_index,
    read_info,
    split_index,
)
from calq_train.loader import Mix
from calq_train.targets import Targets

NO_DATA = "fit: no data; give --shards PATH[:WEIGHT] (repeatable) or datasets: in the config"


def resolve_sources(
    shards: str | Path | Sequence[str | Path | DatasetSource] | None, config: TrainConfig
) -> tuple[DatasetSource, ...]:
    """The datasets of a fit: ``shards`` (a folder, or folders and :class:`DatasetSource`)
    when given, else the config's ``datasets``; ConfigError when there is none or a folder
    is given twice."""
    if shards is None:
        sources = tuple(config.datasets)
    elif isinstance(shards, str | Path):
        sources = (DatasetSource(str(shards)),)
    else:
        sources = tuple(
            s if isinstance(s, DatasetSource) else DatasetSource(str(s)) for s in shards
        )
    if not sources:
        raise ConfigError(NO_DATA)
    seen: set[Path] = set()
    for s in sources:
        where = Path(s.shards).resolve()
        if where in seen:
            raise ConfigError(f"datasets: {s.shards} is given twice (weigh it instead)")
        seen.add(where)
    return sources


@dataclass(frozen=True)
class Probe:
    """A dataset's train split, looked at before it is opened: its source, split index and
    what its first shard records (:class:`DatasetInfo`)."""

    source: DatasetSource
    index: SplitIndex
    info: DatasetInfo

    @property
    def root(self) -> Path:
        return Path(self.source.shards)


def _size_text(shape: Sequence[int]) -> str:
    return f"{int(shape[1])}x{int(shape[0])}"


def _traits(p: Probe, labels: Sequence[str], grayscale: bool) -> dict[str, str]:
    """What every dataset must share, as text to compare and to print (not the channels when
    the network reads every dataset grey)."""
    shape = p.info.image_shape
    traits = {"output size": _size_text(shape)}
    if not grayscale:
        traits["channels"] = str(int(shape[2]))
    held = [name for name in sorted(labels) if name in p.info.labels]  # the ones it trains
    traits |= {"geometry": p.info.geometry, "labels": ", ".join(held) or "none of them"}
    if "wode" in labels:  # WODE is delta / delta_thr: relative to the dataset's d_thr
        traits["d_thr (wode is relative to it)"] = str(list(p.info.d_thr))
    return traits


def probe_datasets(
    sources: Sequence[DatasetSource], labels: Sequence[str], grayscale: bool = False
) -> list[Probe]:
    """Every dataset's :class:`Probe`, each checked against the first: ShardError (one line
    naming both folders and the attribute) when they differ in what one network needs
    shared (channels only when it does not read them all grey, ``grayscale``); ConfigError
    when two folders hold the same data (one manifest)."""
    probes = []
    for s in sources:
        index = split_index(s.shards, "train")
        probes.append(Probe(s, index, read_info(index)))
    first = probes[0]
    want = _traits(first, labels, grayscale)
    for p in probes[1:]:
        if p.index.manifest_sha256 == first.index.manifest_sha256:
            raise ConfigError(
                f"datasets {first.root} and {p.root} are the same data (one manifest); "
                "give one of them a weight instead"
            )
        for key, value in _traits(p, labels, grayscale).items():
            if value != want[key]:
                raise ShardError(
                    f"datasets {first.root} and {p.root} differ in {key}: {want[key]} against "
                    f"{value}; one network trains on datasets that share it"
                )
    return probes


class UnionDataset(Dataset):
    """The items of several :class:`ShardDataset` (same input size, channels and labels) one
    after the other, batch-aware like them; ``mix`` says how a shuffled loader draws them.

    An item's ``position`` is unique across the union: its position in its own split plus
    the sizes of the splits before it (:meth:`part_of`)."""

    def __init__(self, parts: Sequence[ShardDataset], weights: Sequence[float] | None = None):
        self.parts = tuple(parts)
        self.weights = tuple(float(w) for w in weights or [1.0] * len(self.parts))
        self.starts = np.cumsum([0, *(len(p) for p in self.parts)])[:-1].astype(np.int64)
        sizes = [len(p.index) for p in self.parts]
        self.position_bases = np.cumsum([0, *sizes])[:-1].astype(np.int64)
        first = self.parts[0]
        self.input_size, self.channels = first.input_size, first.channels
        self.label_names = first.label_names

    @property
    def mix(self) -> Mix:
        return Mix(tuple(len(p) for p in self.parts), self.weights)

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return self.parts[0].image_shape

    def __len__(self) -> int:
        return sum(len(p) for p in self.parts)

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def part_of(self, positions: np.ndarray) -> np.ndarray:
        """The dataset number of each union ``position`` (n,)."""
        return np.searchsorted(self.position_bases, positions, side="right") - 1

    def labels(self) -> np.ndarray:
        """The target of every item, (len, L) float32 in label units."""
        return np.concatenate([p.labels() for p in self.parts])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, items: Sequence[int]) -> dict[str, torch.Tensor]:
        """A batch, as :meth:`ShardDataset.__getitems__` gives it (one dataset: its very
        batch)."""
        if len(self.parts) == 1:
            return self.parts[0].__getitems__(items)
        idx = batch_index(items, len(self))
        b = int(idx.size)
        left, right = _uint8_buffer((b, *self.image_shape)), _uint8_buffer((b, *self.image_shape))
        target, position = self.read_batch_into(idx, left.numpy(), right.numpy())
        return {
            "left": left,
            "right": right,
            "target": torch.from_numpy(target),
            "position": torch.from_numpy(position),
        }

    def read_batch_into(
        self, items: Sequence[int] | np.ndarray, left: np.ndarray, right: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Read the items ``items`` into ``left`` and ``right`` ((B, h, w, C) uint8, B at least
        the batch's size); their (target (b, L) float32, position (b,) int64), as
        :meth:`ShardDataset.read_batch_into` gives them."""
        if len(self.parts) == 1:
            return self.parts[0].read_batch_into(items, left, right)
        n = len(self)
        idx = batch_index(items, n) % max(n, 1)
        part = np.searchsorted(self.starts, idx, side="right") - 1
        local = idx - self.starts[part]
        target = np.empty((idx.size, len(self.label_names)), dtype=np.float32)
        position = np.empty(idx.size, dtype=np.int64)
        for p, (k, j) in enumerate(zip(part.tolist(), local.tolist(), strict=True)):
            ds = self.parts[k]
            ds.read_into(j, left[p], right[p])
            target[p] = ds.targets[j]
            position[p] = self.position_bases[k] + ds.positions[j]
        return target, position


@dataclass(frozen=True)
class TrainingData:
    """The two splits (unions of every dataset's) at the network's input size, the network's
    spec, the checkpoint's ``data`` entry, the labels and how they become targets."""

    train: UnionDataset
    test: UnionDataset
    spec: ModelSpec
    meta: dict[str, Any]
    labels: tuple[str, ...]
    targets: Targets

    def close(self) -> None:
        self.train.close()
        self.test.close()


def open_training_data(probes: Sequence[Probe], config: TrainConfig) -> TrainingData:
    """Every dataset's train and test split, read at ``config.input_size`` (default: the
    shards' size) and channels, with the labels of ``config.labels``; ``max_train_samples``
    and ``max_test_samples`` apply to each dataset."""
    labels = tuple(config.labels)
    H, W, C = probes[0].info.image_shape
    size, channels = config.input_size or (W, H), 1 if config.grayscale else C
    spec = check_spec(ModelSpec(size, channels, config.dropout, config.arch, len(labels)))
    io = (spec.input_size, spec.in_channels)
    trains = [
        ShardDataset(p.root, "train", *io, max_samples=config.max_train_samples, labels=labels)
        for p in probes
    ]
    tests = [
        ShardDataset(p.root, "test", *io, max_samples=config.max_test_samples, labels=labels)
        for p in probes
    ]
    weights = [p.source.weight for p in probes]
    train, test = UnionDataset(trains, weights), UnionDataset(tests)
    shares = train.mix.counts(len(train))
    entries = [
        _entry(p, tr, te, share / max(len(train), 1))
        for p, tr, te, share in zip(probes, trains, tests, shares, strict=True)
    ]
    meta = {k: v for k, v in entries[0].items() if k not in _LIST_ONLY}
    meta["datasets"] = entries
    thresholds = trains[0].thresholds
    targets = Targets(tuple(thresholds[k] for k in labels), config.weights())
    return TrainingData(train, test, spec, meta, labels, targets)


_LIST_ONLY = ("weight", "share", "label_thresholds")


def _entry(p: Probe, train: ShardDataset, test: ShardDataset, share: float) -> dict[str, Any]:
    """A dataset's record in the checkpoint (the first's, less the list-only keys, is
    ``data`` itself, as a one-dataset fit always wrote it)."""
    return {
        "shards": str(p.root),
        "manifest_sha256": train.index.manifest_sha256,
        "config_hash": train.index.config_hash,
        "train_samples": len(train),
        "test_samples": len(test),
        **rectify_settings(train.info),
        "weight": p.source.weight,
        "share": round(share, 6),
        "label_thresholds": dict(train.thresholds),
    }


def datasets_line(entries: Sequence[dict[str, Any]]) -> str:
    """The fit's line naming its datasets: samples, weight, share of the train draws."""
    return "datasets: " + "; ".join(
        f"{d['shards']} ({d['train_samples']} train / {d['test_samples']} test, weight "
        f"{d['weight']:g}, {100 * d['share']:.0f} % of the train draws)"
        for d in entries
    )


def validate_resume_data(ckpt: dict[str, Any], meta: dict[str, Any], last_path: Path) -> None:
    """CheckpointError unless a resumed fit has the stored run's datasets (by manifest, in
    order) and weights."""
    stored, given = datasets_of(ckpt), meta["datasets"]
    if len(stored) != len(given):
        raise CheckpointError(
            f"{last_path}: trained on {len(stored)} dataset(s), resumed with {len(given)}"
        )
    for old, new in zip(stored, given, strict=True):
        if old.get("manifest_sha256") != new["manifest_sha256"]:
            raise CheckpointError(
                f"{last_path}: trained on other shards (manifest hash differs from {new['shards']})"
            )
        if float(old.get("weight", 1.0)) != float(new["weight"]):
            raise ConfigError(
                f"{last_path}: resume must keep the dataset weights; {new['shards']} was "
                f"weighted {old.get('weight', 1.0)}, now {new['weight']}"
            )

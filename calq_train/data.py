"""Training data: a torch ``Dataset`` over one split of a calq shard folder, and its
normalisation statistics. Batching and loading (the sampler, ``make_loader``, ``to_device``)
live in :mod:`calq_train.loader`, above this module; a union of several folders in
:mod:`calq_train.datasets`.

Shards are read through :class:`calq_datagen.shards.ShardReader` only (the one owner of the
HDF5 schema). The design keeps a GPU fed from two CPU cores:

- The parent never opens a shard while workers exist: the split's index (shard paths and
  counts) comes from ``manifest.json``; readers open lazily inside each worker (a reader
  inherited across ``fork`` is dropped and reopened by ``ShardReader`` itself).
- The dataset is batch-aware (``__getitems__``): a worker fills one whole batch, reading both
  images of a sample in one call (:meth:`ShardReader.pair`, a direct chunk read when the shard
  is uncompressed) straight into a shared-memory ``uint8`` tensor, so a batch crosses the
  process boundary without another copy and without collation.
- Images stay ``uint8`` (B, H, W, C) through the loader (4x fewer bytes than float); the
  conversion to float, the (B, C, H, W) view, augmentation and normalisation happen on the
  device, in the training step (:func:`calq_train.loader.to_device`), normalisation inside
  the network.

Per-channel normalisation statistics come from a bounded, evenly spaced sample of the train
split (:func:`compute_normalisation`) and are stored in the checkpoint.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from calq_common.errors import ImageError, ShardError
from calq_datagen.shards import SPLITS, DatasetInfo, ShardReader, read_manifest

_MAX_OPEN_READERS = 32


def collate_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``collate_fn`` for the batch-aware datasets: their ``__getitems__`` built the batch."""
    return batch


@dataclass(frozen=True)
class ShardEntry:
    """One shard of a split: its file, sample count, and first position within the split."""

    path: Path
    count: int
    offset: int


@dataclass(frozen=True)
class SplitIndex:
    """The shards of one split of a dataset folder, from its manifest (no file is opened).

    ``manifest_sha256`` identifies the data exactly (the manifest lists every shard's sha256).
    """

    root: Path
    split: str
    shards: tuple[ShardEntry, ...]
    manifest_sha256: str
    config_hash: str

    def __len__(self) -> int:
        return self.shards[-1].offset + self.shards[-1].count if self.shards else 0

    def locate(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split positions (n,) int -> (shard number (n,), index within that shard (n,))."""
        offsets = np.array([s.offset for s in self.shards], dtype=np.int64)
        k = np.searchsorted(offsets, positions, side="right") - 1
        return k, positions - offsets[k]


def split_index(root: str | Path, split: str) -> SplitIndex:
    """The :class:`SplitIndex` of ``split`` in the dataset folder ``root``.

    Raises :class:`ShardError` when the folder has no valid manifest (of this schema version),
    when ``split`` is unknown or empty, or when a listed shard file is missing.
    """
    root = Path(root)
    if split not in SPLITS:
        raise ShardError(f"unknown split {split!r}, expected one of {', '.join(SPLITS)}")
    manifest = read_manifest(root)
    entries: list[ShardEntry] = []
    offset = 0
    for e in manifest["shards"]:
        if e["split"] != split or int(e["count"]) == 0:
            continue
        path = root / e["path"]
        if not path.is_file():
            raise ShardError(f"{path}: shard listed in {root / 'manifest.json'} not found")
        entries.append(ShardEntry(path=path, count=int(e["count"]), offset=offset))
        offset += int(e["count"])
    if not entries:
        key = {"sequence": "sequence_split:", "drift": "drift_split:"}.get(split)
        made = f" (a pipeline's {key} makes it)" if key else ""
        raise ShardError(f"{root}: split {split!r} has no samples{made}")
    digest = hashlib.sha256((root / "manifest.json").read_bytes()).hexdigest()
    return SplitIndex(root, split, tuple(entries), digest, str(manifest["config_hash"]))


def read_info(index: SplitIndex) -> DatasetInfo:
    """The :class:`DatasetInfo` of the split's first shard (opened and closed here, in the
    caller)."""
    with ShardReader(index.shards[0].path) as reader:
        return reader.info


def to_network_input(img: np.ndarray, input_size: tuple[int, int], channels: int) -> np.ndarray:
    """One image (H, W, C) or (H, W) uint8 -> (h, w, channels) uint8 for the network.

    ``input_size`` is ``(w, h)``. RGB becomes grayscale when ``channels`` is 1 (OpenCV's
    ITU-R 601 weights); the resize is area interpolation (an average of the covered pixels,
    no aliasing when shrinking) and skipped when the size already matches. This is the one
    transform of training, evaluation and ``check``.
    """
    a = img if img.ndim == 3 else img[:, :, None]
    if a.shape[2] == 3 and channels == 1:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY)[:, :, None]
    elif a.shape[2] != channels:
        raise ImageError(f"image has {a.shape[2]} channel(s), the network expects {channels}")
    w, h = input_size
    if (a.shape[1], a.shape[0]) != (w, h):
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
        if a.ndim == 2:
            a = a[:, :, None]
    return a


_MADV_POPULATE_WRITE = 23  # Linux >= 5.14


@functools.cache
def _madvise() -> Callable[[int, int, int], int] | None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


def _uint8_buffer(shape: tuple[int, ...]) -> torch.Tensor:
    """An uninitialised uint8 tensor; in shared memory when built inside a loader worker.

    A worker's batch goes to the main process in fresh shared memory (that is how torch's
    DataLoader passes tensors); it is written straight into it, and its pages are faulted in
    with one ``madvise(MADV_POPULATE_WRITE)`` instead of one fault per page (where the kernel
    has it; otherwise the pages fault in as they are written).
    """
    if get_worker_info() is None:
        return torch.empty(shape, dtype=torch.uint8)
    n = math.prod(shape)
    storage = torch.UntypedStorage._new_shared(n)
    madvise = _madvise()
    if madvise is not None and n:
        madvise(storage.data_ptr(), n, _MADV_POPULATE_WRITE)  # a failure changes nothing
    return torch.empty(0, dtype=torch.uint8).set_(storage).view(shape)


class ShardDataset(Dataset):
    """Samples of one split of a shard folder, as uint8 network input.

    Args:
        root: dataset folder (``manifest.json``, ``<split>/shard-NNNNN.h5``).
        split: ``"train"``, ``"test"`` or ``"seen"``.
        input_size: network input ``(w, h)``; ``None`` keeps the shards' output size.
        channels: 1 (grayscale; RGB shards are converted) or 3; ``None`` keeps the shards'.
        positions: which samples of the split (positions 0..N-1) form the dataset, in order;
            ``None``: all of them.
        max_samples: keep at most this many of them, evenly spaced (``None``: all).
        labels: the label datasets that form the target, in this order; every shard of the
            split must hold them (read here, once: they are small).

    An item is a dict: ``left``, ``right`` uint8 (h, w, C); ``target`` float32 (L,) the labels in
    label units; ``position`` int64 () (the sample's position in the split).
    ``thresholds`` ({label: value}) are the shards' ``label_thresholds``, the value of each label
    at ``d = d_thr`` that the network's targets are divided by. :meth:`__getitems__` returns
    the same keys batched, ``left``/``right`` (B, h, w, C); use :func:`collate_batch` as
    ``collate_fn``.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        input_size: tuple[int, int] | None = None,
        channels: int | None = None,
        positions: Sequence[int] | np.ndarray | None = None,
        max_samples: int | None = None,
        labels: Sequence[str] = ("wode",),
    ):
        self.index = split_index(root, split)
        self.info = read_info(self.index)
        H, W, C = self.info.image_shape
        self.shard_image_shape = (H, W, C)
        w, h = (W, H) if input_size is None else (int(v) for v in input_size)
        self.input_size: tuple[int, int] = (w, h)
        self.channels = C if channels is None else int(channels)
        if self.channels not in (1, 3) or (self.channels == 3 and C == 1):
            raise ShardError(
                f"{self.index.root}: cannot give {channels} channel(s) from {C}-channel shards"
            )
        n = len(self.index)
        if positions is None:
            self.positions = np.arange(n, dtype=np.int64)
        else:
            self.positions = np.asarray(positions, dtype=np.int64).reshape(-1)
            if self.positions.size and (self.positions.min() < 0 or self.positions.max() >= n):
                raise ShardError(f"{self.index.root}: sample positions outside 0..{n - 1}")
        if max_samples is not None:
            self.positions = self.positions[spaced_positions(self.positions.size, max_samples)]
        self._shard_of, self._local = self.index.locate(self.positions)
        self.label_names = tuple(labels)
        self.targets = self._read_targets()
        self.thresholds = self.info.thresholds_of(self.label_names, self.index.shards[0].path)
        self._readers: OrderedDict[int, ShardReader] = OrderedDict()

    # -- worker-local state ---------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_readers"] = OrderedDict()  # never ship an open handle to a worker
        return state

    def close(self) -> None:
        """Close every reader this process opened."""
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()

    def _read_targets(self) -> np.ndarray:
        """The requested labels of every item, (len, L) float32, shard by shard (each opened
        and closed here); ShardError naming the shard when one lacks a label."""
        out = np.empty((len(self), len(self.label_names)), dtype=np.float32)
        for k in np.unique(self._shard_of):
            entry = self.index.shards[int(k)]
            with ShardReader(entry.path) as reader:
                stored = reader.labels()
            for c, name in enumerate(self.label_names):
                if name not in stored:
                    raise ShardError(f"{entry.path}: shard has no label {name!r} to train on")
                values = np.asarray(stored[name], dtype=np.float32)
                if len(values) != entry.count:
                    raise ShardError(
                        f"{entry.path}: holds {len(values)} samples, the manifest says "
                        f"{entry.count}"
                    )
                sel = self._shard_of == k
                out[sel, c] = values[self._local[sel]]
        return out

    def _reader(self, k: int) -> ShardReader:
        got = self._readers.get(k)
        if got is not None:
            self._readers.move_to_end(k)
            return got
        reader = ShardReader(self.index.shards[k].path)
        self._readers[k] = reader
        while len(self._readers) > _MAX_OPEN_READERS:
            _, old = self._readers.popitem(last=False)
            old.close()
        return reader

    # -- access ---------------------------------------------------------------------------

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """(h, w, C) of the images the dataset yields."""
        return (self.input_size[1], self.input_size[0], self.channels)

    def needs_transform(self) -> bool:
        H, W, C = self.shard_image_shape
        return self.input_size != (W, H) or self.channels != C

    def __len__(self) -> int:
        return int(self.positions.size)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, items: Sequence[int]) -> dict[str, torch.Tensor]:
        """A batch of dataset items: left/right (B, h, w, C) uint8, target (B, L) float32,
        position (B,)."""
        idx = batch_index(items, len(self))
        shape = (int(idx.size), *self.image_shape)
        left, right = _uint8_buffer(shape), _uint8_buffer(shape)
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
        the batch's size); their (target (b, L) float32, position (b,) int64)."""
        idx = batch_index(items, len(self))
        for p, i in enumerate(idx.tolist()):
            self.read_into(i, left[p], right[p])
        return self.targets[idx], self.positions[idx]

    def read_into(self, i: int, left: np.ndarray, right: np.ndarray) -> None:
        """Item ``i``'s images, as network input, into ``left`` and ``right`` (h, w, C) uint8."""
        k, j = int(self._shard_of[i]), int(self._local[i])
        reader = self._reader(k)
        if self.needs_transform():
            img_left, img_right = reader.pair(j)
            left[...] = to_network_input(img_left, self.input_size, self.channels)
            right[...] = to_network_input(img_right, self.input_size, self.channels)
        else:  # straight from the file into the batch
            reader.read_pair_into(j, left, right)

    def labels(self) -> np.ndarray:
        """The target of every item, (len, L) float32 in label units."""
        return self.targets.copy()


def batch_index(items: Sequence[int] | np.ndarray, n: int) -> np.ndarray:
    """The items of a batch of a dataset of ``n`` as (b,) int64; IndexError when one is
    outside ``-n..n-1``."""
    idx = np.asarray(items, dtype=np.int64).reshape(-1)
    if idx.size and (idx.min() < -n or idx.max() >= n):
        raise IndexError(f"dataset index out of range 0..{n - 1}")
    return idx


def spaced_positions(n: int, limit: int | None) -> np.ndarray:
    """``min(n, limit)`` positions spread evenly over ``0..n-1`` (all when ``limit`` is None)."""
    if limit is None or limit >= n:
        return np.arange(n, dtype=np.int64)
    if limit <= 0:
        raise ShardError(f"sample limit must be positive, got {limit}")
    return np.unique(np.linspace(0, n - 1, int(limit)).round().astype(np.int64))


# -- normalisation --------------------------------------------------------------------------


@dataclass(frozen=True)
class Normalisation:
    """Per-channel statistics in pixel units (0..255): ``mean`` (C,), ``std`` (C,)."""

    mean: tuple[float, ...]
    std: tuple[float, ...]

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        return cls(tuple(float(v) for v in d["mean"]), tuple(float(v) for v in d["std"]))


class BatchSource(Protocol):
    """A batch-aware dataset (:class:`ShardDataset`, :class:`calq_train.datasets.UnionDataset`)
    as :func:`compute_normalisation` reads it."""

    channels: int

    def __len__(self) -> int: ...

    def __getitems__(self, items: Sequence[int]) -> dict[str, torch.Tensor]: ...

    def close(self) -> None: ...


def compute_normalisation(
    dataset: BatchSource, max_samples: int = 256, batch_size: int = 32
) -> Normalisation:
    """Per-channel mean and standard deviation over both images of up to ``max_samples``
    evenly spaced items of ``dataset`` (read here, in the calling process, then closed)."""
    picks = spaced_positions(len(dataset), max_samples)
    c = dataset.channels
    total = np.zeros(c)
    total_sq = np.zeros(c)
    count = 0
    try:
        for s in range(0, picks.size, batch_size):
            batch = dataset.__getitems__(picks[s : s + batch_size].tolist())
            for key in ("left", "right"):
                x = batch[key].numpy().reshape(-1, c).astype(np.float64)
                total += x.sum(axis=0)
                total_sq += np.square(x).sum(axis=0)
                count += x.shape[0]
    finally:
        dataset.close()
    mean = total / count
    std = np.sqrt(np.maximum(total_sq / count - np.square(mean), 0.0))
    std = np.maximum(std, 1.0)  # a flat channel must not blow up the input
    return Normalisation(tuple(mean.tolist()), tuple(std.tolist()))

"""The shard reader and the shard files of a dataset folder (their verification is in
:mod:`calq_datagen.shards.verify`)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from calq_common.errors import DamagedDataError, ShardError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.shards.info import DatasetInfo, decode_attrs, decode_value
from calq_datagen.shards.manifest import manifest_path, read_manifest
from calq_datagen.shards.schema import (
    EXTRA_LABEL_DTYPES,
    IMAGE_DATASETS,
    LABEL_DTYPES,
    READABLE_VERSIONS,
    RECTIFICATION_SHAPES,
    SEQUENCE_DATASETS,
    SPLITS,
)

_SHARD_RE = re.compile(r"^shard-\d{5}\.h5$")
_HDF5_ERRORS = (RuntimeError, KeyError, OSError, ValueError, TypeError)  # what damage raises


@contextlib.contextmanager
def hdf5_errors(path: Path) -> Iterator[None]:
    """Turn the errors HDF5 raises on damaged metadata into one line naming the shard."""
    try:
        yield
    except ShardError:
        raise
    except _HDF5_ERRORS as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0].strip("'\"")
        raise DamagedDataError(f"{path}: damaged shard, HDF5 cannot read it ({first})") from None


@dataclass(frozen=True)
class StoredDataset:
    """How a shard stores one dataset: its shape, dtype, chunk shape (``None``: contiguous)
    and whether it holds UTF-8 text (``frame``)."""

    shape: tuple[int, ...]
    dtype: np.dtype
    chunks: tuple[int, ...] | None
    text: bool


class ShardReader:
    """Read one shard; opens the file lazily and reopens it in a forked or spawned worker.

    Safe to hand to ``torch.utils.data.DataLoader`` workers: the HDF5 handle is never pickled,
    and a handle inherited across ``fork`` is dropped and reopened in the child.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file: h5py.File | None = None
        self._pid: int | None = None
        self._attrs: dict[str, Any] | None = None
        self._len: int | None = None
        self._offsets: dict[str, np.ndarray] | None = None  # byte offset of each raw chunk
        self._direct: bool | None = None  # whether images can be read without HDF5
        self._fd: int | None = None

    # -- handle ---------------------------------------------------------------------------

    def _h5(self) -> h5py.File:
        if self._file is not None and self._pid == os.getpid():
            return self._file
        self._file, self._fd, self._offsets, self._direct = None, None, None, None
        if not self.path.is_file():
            raise ShardError(f"{self.path}: shard not found")
        with contextlib.suppress(ImportError):
            import hdf5plugin  # noqa: F401  (Blosc-compressed shards)
        try:
            f = h5py.File(self.path, "r")
        except OSError as exc:
            raise ShardError(f"{self.path}: not a readable HDF5 shard ({exc})") from exc
        try:
            with hdf5_errors(self.path):
                self._verify_layout(f)
        except ShardError:
            f.close()
            raise
        self._file, self._pid = f, os.getpid()
        return f

    def _verify_layout(self, f: h5py.File) -> None:
        version = decode_value(f.attrs.get("schema_version"))
        if version is None:
            raise DamagedDataError(f"{self.path}: no schema_version (damaged, or not a shard)")
        if version not in READABLE_VERSIONS:
            expected = " or ".join(str(v) for v in READABLE_VERSIONS)
            raise ShardError(f"{self.path}: schema_version {version!r}, expected {expected}")
        missing = [n for n in (*IMAGE_DATASETS, *LABEL_DTYPES, "frame") if n not in f]
        if missing:
            raise ShardError(f"{self.path}: missing dataset(s) {', '.join(missing)}")

    def close(self) -> None:
        if self._pid == os.getpid():
            if self._file is not None:
                with contextlib.suppress(Exception):
                    self._file.close()
            if self._fd is not None:
                with contextlib.suppress(OSError):
                    os.close(self._fd)
        self._file, self._fd, self._offsets, self._direct = None, None, None, None

    def __enter__(self) -> ShardReader:
        self._h5()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "_attrs": self._attrs, "_len": self._len}

    def __setstate__(self, state: dict[str, Any]) -> None:
        ShardReader.__init__(self, state["path"])
        self._attrs, self._len = state["_attrs"], state["_len"]

    # -- content --------------------------------------------------------------------------

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes as Python values, with the defaults of older shards
        (:func:`~calq_datagen.shards.info.decode_attrs`); :attr:`info` types them."""
        if self._attrs is None:
            f = self._h5()
            with hdf5_errors(self.path):
                self._attrs = decode_attrs(f.attrs, lambda name: name in f)
        return self._attrs

    @property
    def info(self) -> DatasetInfo:
        """The recipe the shard's samples were made with (:class:`DatasetInfo`); ShardError
        naming the shard when its attributes are unusable."""
        return DatasetInfo.from_attrs(self.attrs, self.image_shape, self.path)

    @property
    def geometry(self) -> str:
        """``"paper"`` or ``"drift"`` (version 1 shards: ``"paper"``)."""
        return str(self.attrs["geometry"])

    @property
    def split(self) -> str:
        return str(self.attrs.get("split", ""))

    @property
    def calibration(self) -> StereoCalibration:
        """The true calibration the shard's samples were labelled with."""
        return StereoCalibration.from_json(self.attrs["calibration"], source=str(self.path))

    @property
    def config_hash(self) -> str | None:
        """The SHA-256 of the ``pipeline`` attribute (the config hash of the dataset the shard
        belongs to, as its manifest records it); ``None`` when the shard has none."""
        pipeline = self.attrs.get("pipeline")
        if pipeline is None:
            return None
        return hashlib.sha256(str(pipeline).encode("utf-8")).hexdigest()

    @property
    def pipeline(self) -> dict[str, Any]:
        """The resolved pipeline config the shard was made with."""
        return json.loads(self.attrs["pipeline"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """``(H, W, C)`` of the stored images."""
        f = self._h5()
        with hdf5_errors(self.path):
            return tuple(f["left"].shape[1:])  # type: ignore[return-value]

    def __len__(self) -> int:
        if self._len is None:
            f = self._h5()
            with hdf5_errors(self.path):
                self._len = int(f["left"].shape[0])
        return self._len

    def _check_index(self, i: int) -> int:
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"{self.path}: sample {i} out of range (0..{n - 1})")
        return j

    def pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Sample ``i``: ``(left, right)``, each ``(H, W, C)`` uint8."""
        shape = self.image_shape
        left, right = np.empty(shape, np.uint8), np.empty(shape, np.uint8)
        self.read_pair_into(i, left, right)
        return left, right

    def read_pair_into(self, i: int, left: np.ndarray, right: np.ndarray) -> None:
        """Read sample ``i`` into ``left`` and ``right`` (C-contiguous ``(H, W, C)`` uint8).

        Uncompressed shards store each image as one contiguous chunk: it is read straight from
        the file into the destination (one ``preadv``, no intermediate buffer, the GIL
        released); compressed ones are decoded by HDF5 into the destination.
        """
        j = self._check_index(i)
        with hdf5_errors(self.path):
            offsets = self._chunk_offsets()
            if offsets is None:
                f = self._h5()
                for name, out in (("left", left), ("right", right)):
                    f[name].read_direct(out, source_sel=np.s_[j])
                return
        assert self._fd is not None
        for name, out in (("left", left), ("right", right)):
            view = memoryview(out).cast("B")  # type: ignore[arg-type]
            got = os.preadv(self._fd, [view], int(offsets[name][j]))
            if got != view.nbytes:
                raise ShardError(f"{self.path}: sample {j} {name} image is truncated")

    def _chunk_offsets(self) -> dict[str, np.ndarray] | None:
        """File offsets of the one-sample chunks of ``left`` and ``right`` (``None`` when a
        filter or another chunk layout needs HDF5 to read them)."""
        f = self._h5()
        if self._direct is not None:
            return self._offsets
        self._direct = False
        n, shape = len(self), f["left"].shape[1:]
        nbytes = int(np.prod(shape))
        offsets = {}
        for name in IMAGE_DATASETS:
            d = f[name]
            plist = d.id.get_create_plist()
            if plist.get_nfilters() or d.chunks != (1, *shape) or d.id.get_num_chunks() != n:
                return None
            o = np.full(n, -1, dtype=np.int64)
            for k in range(n):
                info = d.id.get_chunk_info(k)
                if info.size != nbytes:
                    return None
                o[info.chunk_offset[0]] = info.byte_offset
            if (o < 0).any():
                return None
            offsets[name] = o
        self._fd = os.open(self.path, os.O_RDONLY)
        self._offsets, self._direct = offsets, True
        return offsets

    def pairs(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Samples ``start:stop``: ``(left, right)``, each ``(n, H, W, C)`` uint8."""
        f = self._h5()
        with hdf5_errors(self.path):
            return f["left"][start:stop], f["right"][start:stop]

    def datasets(self) -> dict[str, StoredDataset]:
        """Every dataset of the shard by name, as stored (nothing is read)."""
        f = self._h5()
        with hdf5_errors(self.path):
            return {
                name: StoredDataset(
                    tuple(d.shape),
                    d.dtype,
                    None if d.chunks is None else tuple(d.chunks),
                    h5py.check_string_dtype(d.dtype) is not None,
                )
                for name, d in f.items()
                if isinstance(d, h5py.Dataset)
            }

    def labels(self) -> dict[str, np.ndarray]:
        """Every label array present: wode (N,), delta (N,), disturbance (N, 6), weights
        (N, 6), crop (N, 4), frame (N,) str, sample_index (N,), and when stored e_epi /
        matches, misalignment_px / depth_error and their ``*_exact`` forms (N,)."""
        f = self._h5()
        out: dict[str, np.ndarray] = {}
        with hdf5_errors(self.path):
            for key in (*LABEL_DTYPES, *EXTRA_LABEL_DTYPES):
                if key in f:
                    out[key] = f[key][()]
            frames = f["frame"].asstr()[()]
        out["frame"] = np.array(list(frames), dtype=str) if len(frames) else np.zeros(0, str)
        return out

    def rectification(self) -> dict[str, np.ndarray]:
        """The rectification each sample was made with: ``R1``, ``R2`` (N, 3, 3) and ``P1``,
        ``P2`` (N, 3, 4) float64; empty for shards without it (version 1)."""
        f = self._h5()
        if not all(k in f for k in RECTIFICATION_SHAPES):
            return {}
        return {k: f[k][()] for k in RECTIFICATION_SHAPES}

    def sequence(self) -> dict[str, np.ndarray]:
        """The ``sequence`` split's per-sample ``sequence_id`` (the group, unique in the split)
        and ``sequence_pos`` (the frame's position in its group, 0..K-1), each (N,) int32;
        empty for shards without them (every other split); ShardError when only one is
        stored."""
        f = self._h5()
        present = [k for k in SEQUENCE_DATASETS if k in f]
        if not present:
            return {}
        if len(present) != len(SEQUENCE_DATASETS):
            missing = next(k for k in SEQUENCE_DATASETS if k not in f)
            raise ShardError(f"{self.path}: has {present[0]} but no {missing}, expected both")
        with hdf5_errors(self.path):
            return {k: f[k][()] for k in SEQUENCE_DATASETS}


def _split_of(path: Path) -> str:
    return path.parent.name


def shard_paths(root_or_shard: str | Path, split: str | None = None) -> list[Path]:
    """The shard files of a dataset folder (in manifest order) or ``[path]`` for one shard.

    Without a manifest, the folder's ``<split>/shard-NNNNN.h5`` files are listed in name order.
    ``split`` keeps only that split's shards.
    """
    p = Path(root_or_shard)
    if split is not None and split not in SPLITS:
        raise ShardError(f"unknown split {split!r}, expected one of {', '.join(SPLITS)}")
    if p.is_file():
        return [p]
    if not p.is_dir():
        raise ShardError(f"{p}: no such shard file or dataset folder")
    if manifest_path(p).is_file():
        entries = read_manifest(p)["shards"]
        return [p / e["path"] for e in entries if split is None or e["split"] == split]
    splits = SPLITS if split is None else (split,)
    found = [
        f
        for s in splits
        if (p / s).is_dir()
        for f in sorted((p / s).iterdir())
        if _SHARD_RE.match(f.name)
    ]
    if not found and _SHARD_RE.match(p.name) is None:
        found = [f for f in sorted(p.iterdir()) if _SHARD_RE.match(f.name)]
        if split is not None:
            found = [f for f in found if _split_of(f) == split]
    return found


def iter_readers(root_or_shard: str | Path, split: str | None = None) -> Iterator[ShardReader]:
    """A :class:`ShardReader` for each shard of :func:`shard_paths`."""
    for path in shard_paths(root_or_shard, split):
        yield ShardReader(path)

"""The shard writer: one HDF5 file per contiguous range of samples, written through a temporary
name, checksummed and renamed into place (the schema is in :mod:`calq_datagen.shards`)."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from calq_common.atomic import fsync_path, temp_sibling
from calq_common.errors import ShardError
from calq_datagen import __version__
from calq_datagen.shards.manifest import sha256_file
from calq_datagen.shards.schema import (
    COMPRESSIONS,
    EXTRA_LABEL_DTYPES,
    IMAGE_DATASETS,
    JSON_ATTRS,
    LABEL_DTYPES,
    LABEL_WIDTHS,
    LIBVER,
    RECTIFICATION_SHAPES,
    REQUIRED_ATTRS,
    SCHEMA_VERSION,
    SEQUENCE_DATASETS,
)

_BLOSC_FILTER_ID = 32001
_BLOSC_LZ4_OPTS = (0, 0, 0, 0, 5, 1, 1)  # clevel 5, byte shuffle, lz4 (hdf5plugin's layout)
_STR = h5py.string_dtype("utf-8")


@dataclass(frozen=True)
class ShardLayout:
    """How a shard stores its samples.

    Args:
        image_shape: ``(H, W, C)`` of every image, ``C`` 1 or 3.
        compression: ``None``/``"none"``, ``"lzf"`` or ``"blosc-lz4"`` (needs hdf5plugin).
        extra_labels: optional label datasets, names of
            :data:`~calq_datagen.shards.schema.EXTRA_LABEL_DTYPES` (``e_epi`` with ``matches``,
            the harm labels ``misalignment_px``, ``depth_error`` and their ``*_exact`` forms).
        rectification: whether every sample carries its rectification ``R1, R2, P1, P2`` (the
            generator's shards always do; a shard without them reads like version 1's).
        sequence: whether every sample carries ``sequence_id`` and ``sequence_pos`` (the
            ``sequence`` split's shards).
    """

    image_shape: tuple[int, int, int]
    compression: str | None = None
    extra_labels: tuple[str, ...] = ()
    rectification: bool = False
    sequence: bool = False


@dataclass(frozen=True)
class SampleRecord:
    """One sample as a shard stores it (the table in :mod:`calq_datagen.shards`).

    Args:
        left, right: ``(H, W, C)`` uint8 images (``(H, W)`` when ``C = 1``).
        wode: the label, ``delta / delta_thr``.
        delta: WODE before normalisation.
        disturbance: ``(6,)`` ``(x, y, z, alpha, beta, gamma)``, metres, radians.
        weights: ``(6,)`` per-DoF WODE weights, radians.
        crop: ``(x, y, w, h)`` in the full-size rectified image, pixels.
        frame: frame id of the source frame.
        sample_index: global sample index (the disturbance seed).
        extra: the shard's extra labels by name (``e_epi`` and ``misalignment_px`` pixels,
            ``matches``, ``depth_error`` relative), exactly those of its
            :attr:`ShardLayout.extra_labels`.
        R1, R2, P1, P2: the rectification the sample was made with, (3, 3), (3, 3), (3, 4),
            (3, 4); required when the layout stores it, else left ``None``.
        sequence_id, sequence_pos: the sample's group and its frame's position in the group;
            required when the layout stores them, else left ``None``.
    """

    left: np.ndarray
    right: np.ndarray
    wode: float
    delta: float
    disturbance: np.ndarray
    weights: np.ndarray
    crop: tuple[int, int, int, int] | np.ndarray
    frame: str
    sample_index: int
    extra: Mapping[str, float | int] = field(default_factory=dict)
    R1: np.ndarray | None = None
    R2: np.ndarray | None = None
    P1: np.ndarray | None = None
    P2: np.ndarray | None = None
    sequence_id: int | None = None
    sequence_pos: int | None = None

    def rectification(self) -> dict[str, np.ndarray | None]:
        """``{"R1": ..., "R2": ..., "P1": ..., "P2": ...}`` as given (``None`` when absent)."""
        return {"R1": self.R1, "R2": self.R2, "P1": self.P1, "P2": self.P2}


def _compression_kwargs(compression: str | None) -> dict[str, Any]:
    if compression in (None, "none"):
        return {}
    if compression == "lzf":
        return {"compression": "lzf"}
    if compression == "blosc-lz4":
        try:
            import hdf5plugin  # noqa: F401  (registers the Blosc filter with HDF5)
        except ImportError as exc:
            raise ShardError(
                "compression 'blosc-lz4' needs the hdf5plugin package (pip install calq[blosc])"
            ) from exc
        return {"compression": _BLOSC_FILTER_ID, "compression_opts": _BLOSC_LZ4_OPTS}
    raise ShardError(
        f"unknown compression {compression!r}, expected one of {', '.join(COMPRESSIONS)}"
    )


def _encode_attr(key: str, value: Any) -> Any:
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping) or key in JSON_ATTRS:
        return json.dumps(value, sort_keys=True, separators=(",", ":"))
    if isinstance(value, bool | np.bool_):
        return np.int64(int(value))
    if isinstance(value, int | np.integer):
        return np.int64(value)
    if isinstance(value, float | np.floating):
        return np.float64(value)
    arr = np.asarray(value)
    if arr.dtype.kind in "iu":
        return arr.astype(np.int64)
    if arr.dtype.kind == "f":
        return arr.astype(np.float64)
    raise ShardError(
        f"shard attribute {key!r}: cannot store a value of type {type(value).__name__}"
    )


class ShardWriter:
    """Write one shard; a context manager.

    Images go to disk as they are appended (one chunk per sample: a direct chunk write when
    uncompressed, batched writes through the filter otherwise), so memory stays flat; the small
    label arrays are kept and written once when the shard is finalised.

    On a clean exit the file is closed, flushed (and with ``fsync`` synced to disk), checksummed
    (:attr:`sha256`) and renamed from ``<name>.tmp-<pid>`` to ``path``; on an exception the
    temporary file is removed and nothing appears under ``path``. A killed process therefore
    never leaves a partial shard under a final name; after a power loss a shard written without
    ``fsync`` may be torn, which its recorded checksum reveals (the generator re-verifies every
    shard it keeps on resume, so it is regenerated).

    Args:
        path: final path ``.../<split>/shard-NNNNN.h5``; parent folders are created.
        layout: image shape, compression and extra labels of the shard.
        capacity: the most samples this shard will hold (it may end with fewer).
        attrs: root attributes; must hold :data:`REQUIRED_ATTRS`. ``schema_version`` and
            ``calq_version`` are added. Mappings (and :data:`JSON_ATTRS`, e.g. ``labels``) are
            stored as JSON, other lists as arrays.
        batch_size: samples per write when compressed.
        fsync: sync the file to disk before the rename (default). A shard is a few hundred MB
            at full size and syncing it costs more than making its samples; the generator
            turns it off and relies on its checksums instead.
        defer_commit: on a clean exit only close the temporary file; the caller then calls
            :meth:`commit` (sync, checksum, rename), possibly from another thread so that it
            overlaps the next shard's work, or :meth:`abort`. Nothing appears under ``path``
            before :meth:`commit` returns.
    """

    def __init__(
        self,
        path: str | Path,
        layout: ShardLayout,
        *,
        capacity: int,
        attrs: Mapping[str, Any],
        batch_size: int = 16,
        fsync: bool = True,
        defer_commit: bool = False,
    ) -> None:
        self.path = Path(path)
        image_shape, compression = layout.image_shape, layout.compression
        extra_labels = tuple(layout.extra_labels)
        if len(image_shape) != 3 or image_shape[2] not in (1, 3) or min(image_shape) <= 0:
            raise ShardError(f"{self.path}: image_shape must be (H, W, 1 or 3), got {image_shape}")
        if int(capacity) < 0:
            raise ShardError(f"{self.path}: capacity must be >= 0, got {capacity}")
        missing = [k for k in REQUIRED_ATTRS if k not in attrs]
        if missing:
            raise ShardError(f"{self.path}: missing shard attribute(s) {', '.join(missing)}")
        unknown = [k for k in extra_labels if k not in EXTRA_LABEL_DTYPES]
        if unknown:
            raise ShardError(
                f"{self.path}: unknown extra label(s) {', '.join(unknown)}, expected "
                f"{', '.join(EXTRA_LABEL_DTYPES)}"
            )
        self.image_shape = tuple(int(v) for v in image_shape)
        self.capacity = int(capacity)
        self.attrs = dict(attrs)
        self.compression = None if compression in (None, "none") else compression
        self._filter = _compression_kwargs(compression)
        self.extra_labels = extra_labels
        self.rectification = bool(layout.rectification)
        self.sequence = bool(layout.sequence)
        self.batch_size = max(1, int(batch_size))
        self.fsync = bool(fsync)
        self.defer_commit = bool(defer_commit)
        self.tmp_path = temp_sibling(self.path)
        self.count = 0
        self.sha256: str | None = None
        self._file: h5py.File | None = None
        self._images: dict[str, h5py.Dataset] = {}
        self._buffer: dict[str, np.ndarray] = {}
        self._buffered = 0
        self._labels: dict[str, list[Any]] = {}

    # -- context manager ------------------------------------------------------------------

    def __enter__(self) -> ShardWriter:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = h5py.File(self.tmp_path, "w", libver=LIBVER, track_order=False)
        except OSError as exc:
            raise ShardError(f"{self.path.parent}: cannot write a shard here ({exc})") from exc
        f = self._file
        attrs = {**self.attrs, "schema_version": SCHEMA_VERSION, "calq_version": __version__}
        for key in sorted(attrs):
            f.attrs[key] = _encode_attr(key, attrs[key])
        n, (H, W, C) = self.capacity, self.image_shape
        for name in IMAGE_DATASETS:
            self._images[name] = f.create_dataset(
                name,
                shape=(n, H, W, C),
                maxshape=(None, H, W, C),
                dtype=np.uint8,
                chunks=(1, H, W, C),
                track_times=False,
                **self._filter,
            )
            if self.compression is not None:
                self._buffer[name] = np.empty((self.batch_size, H, W, C), dtype=np.uint8)
        rect = RECTIFICATION_SHAPES if self.rectification else {}
        seq = SEQUENCE_DATASETS if self.sequence else {}
        self._labels = {k: [] for k in (*LABEL_DTYPES, "frame", *self.extra_labels, *rect, *seq)}
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self._close()
                if not self.defer_commit:
                    self.commit()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()

    def abort(self) -> None:
        """Close and remove the temporary file (idempotent); nothing appears under ``path``."""
        if self._file is not None:
            with contextlib.suppress(Exception):
                self._file.close()
            self._file = None
        with contextlib.suppress(OSError):
            self.tmp_path.unlink()

    # -- writing --------------------------------------------------------------------------

    def _image(self, name: str, img: np.ndarray) -> np.ndarray:
        a = np.asarray(img)
        H, W, C = self.image_shape
        if a.ndim == 2 and C == 1:
            a = a[:, :, None]
        if a.shape != (H, W, C) or a.dtype != np.uint8:
            raise ShardError(
                f"{self.path}: {name} image must be uint8 {(H, W, C)}, got {a.dtype} {a.shape}"
            )
        return np.ascontiguousarray(a)

    def append(self, sample: SampleRecord) -> None:
        """Add one sample (its images ``(H, W, C)`` uint8, ``(H, W)`` when ``C = 1``)."""
        if self._file is None:
            raise ShardError(f"{self.path}: append outside the writer's 'with' block")
        if self.count >= self.capacity:
            raise ShardError(f"{self.path}: shard is full ({self.capacity} samples)")
        extra = dict(sample.extra)
        if set(extra) != set(self.extra_labels):
            raise ShardError(
                f"{self.path}: expected extra labels {sorted(self.extra_labels)}, "
                f"got {sorted(extra)}"
            )
        images = {
            "left": self._image("left", sample.left),
            "right": self._image("right", sample.right),
        }
        values: dict[str, Any] = {
            "wode": sample.wode,
            "delta": sample.delta,
            "disturbance": np.asarray(sample.disturbance, dtype=np.float64).reshape(-1),
            "weights": np.asarray(sample.weights, dtype=np.float64).reshape(-1),
            "crop": np.asarray(sample.crop, dtype=np.int64).reshape(-1),
            "sample_index": int(sample.sample_index),
            "frame": str(sample.frame),
            **extra,
            **self._rectification(sample),
            **self._sequence(sample),
        }
        for key, width in LABEL_WIDTHS.items():
            shape = np.shape(values[key])
            if shape != (width,):
                raise ShardError(f"{self.path}: {key} must have {width} values, got {shape}")
        i = self.count
        if self.compression is None:
            for name, img in images.items():
                self._images[name].id.write_direct_chunk((i, 0, 0, 0), img)
        else:
            for name, img in images.items():
                self._buffer[name][self._buffered] = img
            self._buffered += 1
        for key, value in values.items():
            self._labels[key].append(value)
        self.count += 1
        if self._buffered == self.batch_size:
            self._flush()

    def _rectification(self, sample: SampleRecord) -> dict[str, np.ndarray]:
        """The sample's ``R1, R2, P1, P2`` as float64 arrays, checked against the layout."""
        given = sample.rectification()
        present = [k for k, v in given.items() if v is not None]
        if not self.rectification:
            if present:
                raise ShardError(f"{self.path}: the layout stores no rectification, got {present}")
            return {}
        out = {}
        for key, shape in RECTIFICATION_SHAPES.items():
            value = given[key]
            a = None if value is None else np.asarray(value, dtype=np.float64)
            if a is None or a.shape != shape:
                got = "nothing" if a is None else a.shape
                raise ShardError(f"{self.path}: {key} must be a {shape} matrix, got {got}")
            out[key] = a
        return out

    def _sequence(self, sample: SampleRecord) -> dict[str, int]:
        """The sample's ``sequence_id`` and ``sequence_pos``, checked against the layout."""
        given = {"sequence_id": sample.sequence_id, "sequence_pos": sample.sequence_pos}
        if not self.sequence:
            present = [k for k, v in given.items() if v is not None]
            if present:
                raise ShardError(f"{self.path}: the layout stores no sequence, got {present}")
            return {}
        for key, value in given.items():
            if value is None or int(value) < 0:
                raise ShardError(f"{self.path}: {key} must be an integer >= 0, got {value!r}")
        return {k: int(v) for k, v in given.items() if v is not None}

    def _flush(self) -> None:
        """Write the buffered samples ``count - buffered .. count`` (compressed shards)."""
        if self._buffered == 0:
            return
        start = self.count - self._buffered
        for name, dset in self._images.items():
            dset[start : self.count] = self._buffer[name][: self._buffered]
        self._buffered = 0

    def _close(self) -> None:
        """Write the buffered images and the label datasets, close the temporary file."""
        assert self._file is not None
        self._flush()
        f, n = self._file, self.count
        if n < self.capacity:
            for dset in self._images.values():
                dset.resize(n, axis=0)
        for key, dtype in {**LABEL_DTYPES, **EXTRA_LABEL_DTYPES, **SEQUENCE_DATASETS}.items():
            if key not in self._labels:
                continue
            width = LABEL_WIDTHS.get(key)
            shape = (n,) if width is None else (n, width)
            data = np.asarray(self._labels[key], dtype=dtype).reshape(shape)
            f.create_dataset(key, data=data, track_times=False)
        for key, mshape in RECTIFICATION_SHAPES.items():
            if key in self._labels:
                data = np.asarray(self._labels[key], dtype=np.float64).reshape((n, *mshape))
                f.create_dataset(key, data=data, track_times=False)
        frames = np.array(self._labels["frame"], dtype=object)
        f.create_dataset("frame", shape=(n,), dtype=_STR, data=frames, track_times=False)
        f.flush()
        f.close()
        self._file = None

    def commit(self) -> str:
        """Sync (with ``fsync``), checksum and rename the closed temporary file into place;
        its SHA-256. On an error the temporary file is removed and :class:`ShardError` raised."""
        if self._file is not None or self.sha256 is not None:
            raise ShardError(f"{self.path}: commit before the writer's 'with' block ended")
        try:
            self._commit()
        except BaseException:
            self.abort()
            raise
        return str(self.sha256)

    def _commit(self) -> None:
        if self.fsync:
            try:
                fsync_path(self.tmp_path)
            except OSError as exc:
                raise ShardError(f"{self.tmp_path}: cannot sync ({exc.strerror})") from exc
        digest = sha256_file(self.tmp_path)
        try:
            os.replace(self.tmp_path, self.path)
        except OSError as exc:
            raise ShardError(f"{self.path}: cannot rename into place ({exc.strerror})") from exc
        self.sha256 = digest
        if self.fsync:
            with contextlib.suppress(OSError):
                fsync_path(self.path.parent)

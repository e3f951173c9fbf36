"""The shard schema: the one owner of calq's HDF5 format (writer, reader, manifest).

Layout of a dataset folder::

    OUT/
      manifest.json               config, config hash, every shard, totals (written last)
      train/shard-00000.h5        one HDF5 file per contiguous range of global sample indices
      test/shard-00000.h5
      seen/shard-00000.h5

Datasets of a shard with ``N`` samples of ``(H, W, C)`` images (``C = 1`` for grayscale):

==============  ===========  =========================================================
name            dtype        shape and meaning
==============  ===========  =========================================================
left, right     uint8        (N, H, W, C) rectified, cropped, resized pair; one chunk
                             per sample
wode            float32      (N,) the label, ``delta / delta_thr``
delta           float64      (N,) WODE before normalisation
disturbance     float64      (N, 6) ``(x, y, z, alpha, beta, gamma)``, metres, radians
weights         float64      (N, 6) per-DoF WODE weights ``w_i(d_i)``, radians
crop            int32        (N, 4) ``(x, y, w, h)`` in the full-size rectified image
frame           UTF-8 str    (N,) frame id of the source frame
sample_index    int64        (N,) global sample index (the disturbance seed)
e_epi           float64      (N,) optional: epipolar error, pixels (NaN: too few matches)
matches         int32        (N,) optional: SIFT matches behind ``e_epi``
==============  ===========  =========================================================

Root attributes: ``schema_version`` (int), ``calibration`` (JSON of the true calibration),
``d_thr`` (6 floats), ``delta_thr``, ``range_factor``, ``seed``, ``split``, ``output_size``
(``[w, h]``), ``pipeline`` (the resolved config as JSON), ``calq_version``.

Files are reproducible byte for byte: no timestamps (``track_times=False``), a fixed HDF5
``libver``, attributes written in sorted order, label datasets written once at the end. A
shard is written under ``<name>.tmp-<pid>``, fsynced, checksummed and renamed into place, so
a final name never holds a half-written file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from calq_common.atomic import atomic_write_text, fsync_path, temp_sibling
from calq_common.errors import ShardError
from calq_datagen import __version__
from calq_datagen.geometry.calibration import StereoCalibration

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "test", "seen")
COMPRESSIONS = ("none", "lzf", "blosc-lz4")
LIBVER = ("v110", "v110")

IMAGE_DATASETS = ("left", "right")
LABEL_DTYPES: dict[str, np.dtype] = {
    "wode": np.dtype(np.float32),
    "delta": np.dtype(np.float64),
    "disturbance": np.dtype(np.float64),
    "weights": np.dtype(np.float64),
    "crop": np.dtype(np.int32),
    "sample_index": np.dtype(np.int64),
}
LABEL_WIDTHS = {"disturbance": 6, "weights": 6, "crop": 4}
EXTRA_LABEL_DTYPES: dict[str, np.dtype] = {
    "e_epi": np.dtype(np.float64),
    "matches": np.dtype(np.int32),
}
REQUIRED_ATTRS = (
    "calibration",
    "d_thr",
    "delta_thr",
    "range_factor",
    "seed",
    "split",
    "output_size",
    "pipeline",
)
_SHARD_RE = re.compile(r"^shard-\d{5}\.h5$")
_BLOSC_FILTER_ID = 32001
_BLOSC_LZ4_OPTS = (0, 0, 0, 0, 5, 1, 1)  # clevel 5, byte shuffle, lz4 (hdf5plugin's layout)
_STR = h5py.string_dtype("utf-8")
_HASH_BLOCK = 1 << 22


def shard_name(index: int) -> str:
    """File name of shard number ``index`` within its split, e.g. ``shard-00003.h5``."""
    return f"shard-{index:05d}.h5"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            while block := f.read(_HASH_BLOCK):
                h.update(block)
    except OSError as exc:
        raise ShardError(f"{path}: cannot read ({exc.strerror})") from exc
    return h.hexdigest()


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically; :class:`ShardError` naming the file on failure."""
    try:
        atomic_write_text(path, text)
    except OSError as exc:
        raise ShardError(f"{path}: cannot write ({exc.strerror})") from exc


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
    if isinstance(value, Mapping):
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


def _decode_attr(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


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
        image_shape: ``(H, W, C)`` of every image, ``C`` 1 or 3.
        capacity: the most samples this shard will hold (it may end with fewer).
        attrs: root attributes; must hold :data:`REQUIRED_ATTRS`. ``schema_version`` and
            ``calq_version`` are added. Mappings are stored as JSON, lists as arrays.
        compression: ``None``/``"none"``, ``"lzf"`` or ``"blosc-lz4"`` (needs hdf5plugin).
        extra_labels: optional label datasets, a subset of ``("e_epi", "matches")``.
        batch_size: samples per write when compressed.
        fsync: sync the file to disk before the rename (default). A shard is a few hundred MB
            at full size and syncing it costs more than making its samples; the generator
            turns it off and relies on its checksums instead.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        image_shape: tuple[int, int, int],
        capacity: int,
        attrs: Mapping[str, Any],
        compression: str | None = None,
        extra_labels: tuple[str, ...] = (),
        batch_size: int = 16,
        fsync: bool = True,
    ) -> None:
        self.path = Path(path)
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
        self.extra_labels = tuple(extra_labels)
        self.batch_size = max(1, int(batch_size))
        self.fsync = bool(fsync)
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
        self._labels = {k: [] for k in (*LABEL_DTYPES, "frame", *self.extra_labels)}
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                self._finalise()
            except BaseException:
                self._abort()
                raise
        else:
            self._abort()

    def _abort(self) -> None:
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

    def append(
        self,
        *,
        left: np.ndarray,
        right: np.ndarray,
        wode: float,
        delta: float,
        disturbance: np.ndarray,
        weights: np.ndarray,
        crop: tuple[int, int, int, int] | np.ndarray,
        frame: str,
        sample_index: int,
        **extra: Any,
    ) -> None:
        """Add one sample. Images ``(H, W, C)`` uint8 (``(H, W)`` when ``C = 1``)."""
        if self._file is None:
            raise ShardError(f"{self.path}: append outside the writer's 'with' block")
        if self.count >= self.capacity:
            raise ShardError(f"{self.path}: shard is full ({self.capacity} samples)")
        if set(extra) != set(self.extra_labels):
            raise ShardError(
                f"{self.path}: expected extra labels {sorted(self.extra_labels)}, "
                f"got {sorted(extra)}"
            )
        images = {"left": self._image("left", left), "right": self._image("right", right)}
        values = {
            "wode": wode,
            "delta": delta,
            "disturbance": np.asarray(disturbance, dtype=np.float64).reshape(-1),
            "weights": np.asarray(weights, dtype=np.float64).reshape(-1),
            "crop": np.asarray(crop, dtype=np.int64).reshape(-1),
            "sample_index": int(sample_index),
            "frame": str(frame),
            **extra,
        }
        for key, width in LABEL_WIDTHS.items():
            if values[key].shape != (width,):
                raise ShardError(
                    f"{self.path}: {key} must have {width} values, got {values[key].shape}"
                )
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

    def _flush(self) -> None:
        """Write the buffered samples ``count - buffered .. count`` (compressed shards)."""
        if self._buffered == 0:
            return
        start = self.count - self._buffered
        for name, dset in self._images.items():
            dset[start : self.count] = self._buffer[name][: self._buffered]
        self._buffered = 0

    def _finalise(self) -> None:
        assert self._file is not None
        self._flush()
        f, n = self._file, self.count
        if n < self.capacity:
            for dset in self._images.values():
                dset.resize(n, axis=0)
        for key, dtype in {**LABEL_DTYPES, **EXTRA_LABEL_DTYPES}.items():
            if key not in self._labels:
                continue
            width = LABEL_WIDTHS.get(key)
            shape = (n,) if width is None else (n, width)
            data = np.asarray(self._labels[key], dtype=dtype).reshape(shape)
            f.create_dataset(key, data=data, track_times=False)
        frames = np.array(self._labels["frame"], dtype=object)
        f.create_dataset("frame", shape=(n,), dtype=_STR, data=frames, track_times=False)
        f.flush()
        f.close()
        self._file = None
        if self.fsync:
            try:
                fsync_path(self.tmp_path)
            except OSError as exc:
                raise ShardError(f"{self.tmp_path}: cannot sync ({exc.strerror})") from exc
        self.sha256 = sha256_file(self.tmp_path)
        try:
            os.replace(self.tmp_path, self.path)
        except OSError as exc:
            raise ShardError(f"{self.path}: cannot rename into place ({exc.strerror})") from exc
        if self.fsync:
            with contextlib.suppress(OSError):
                fsync_path(self.path.parent)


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
        version = _decode_attr(f.attrs.get("schema_version"))
        if version != SCHEMA_VERSION:
            f.close()
            raise ShardError(f"{self.path}: schema_version {version!r}, expected {SCHEMA_VERSION}")
        missing = [n for n in (*IMAGE_DATASETS, *LABEL_DTYPES, "frame") if n not in f]
        if missing:
            f.close()
            raise ShardError(f"{self.path}: missing dataset(s) {', '.join(missing)}")
        self._file, self._pid = f, os.getpid()
        return f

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
        self.__init__(state["path"])
        self._attrs, self._len = state["_attrs"], state["_len"]

    # -- content --------------------------------------------------------------------------

    @property
    def attrs(self) -> dict[str, Any]:
        """Root attributes: JSON strings stay ``str``, arrays become lists, scalars Python."""
        if self._attrs is None:
            f = self._h5()
            self._attrs = {k: _decode_attr(f.attrs[k]) for k in sorted(f.attrs)}
        return self._attrs

    @property
    def split(self) -> str:
        return str(self.attrs.get("split", ""))

    @property
    def calibration(self) -> StereoCalibration:
        """The true calibration the shard's samples were labelled with."""
        return StereoCalibration.from_json(self.attrs["calibration"], source=str(self.path))

    @property
    def pipeline(self) -> dict[str, Any]:
        """The resolved pipeline config the shard was made with."""
        return json.loads(self.attrs["pipeline"])

    @property
    def image_shape(self) -> tuple[int, int, int]:
        """``(H, W, C)`` of the stored images."""
        return tuple(self._h5()["left"].shape[1:])  # type: ignore[return-value]

    def __len__(self) -> int:
        if self._len is None:
            self._len = int(self._h5()["left"].shape[0])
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
        offsets = self._chunk_offsets()
        if offsets is None:
            f = self._h5()
            for name, out in (("left", left), ("right", right)):
                f[name].read_direct(out, source_sel=np.s_[j])
            return
        assert self._fd is not None
        for name, out in (("left", left), ("right", right)):
            view = memoryview(out).cast("B")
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
        return f["left"][start:stop], f["right"][start:stop]

    def labels(self) -> dict[str, np.ndarray]:
        """Every label array: wode (N,), delta (N,), disturbance (N, 6), weights (N, 6),
        crop (N, 4), frame (N,) str, sample_index (N,), and e_epi / matches when stored."""
        f = self._h5()
        out: dict[str, np.ndarray] = {}
        for key in (*LABEL_DTYPES, *EXTRA_LABEL_DTYPES):
            if key in f:
                out[key] = f[key][()]
        frames = f["frame"].asstr()[()]
        out["frame"] = np.array(list(frames), dtype=str) if len(frames) else np.zeros(0, str)
        return out


# -- schema check ---------------------------------------------------------------------------


def check_shard(path: str | Path) -> list[str]:
    """Schema problems of one shard file (empty list: it conforms). Never raises."""
    p = Path(path)
    try:
        reader = ShardReader(p)
        f = reader._h5()
    except ShardError as exc:
        return [str(exc)]
    problems: list[str] = []
    try:
        attrs = reader.attrs
        for key in (*REQUIRED_ATTRS, "calq_version"):
            if key not in attrs:
                problems.append(f"missing attribute {key}")
        if "d_thr" in attrs and np.shape(attrs["d_thr"]) != (6,):
            problems.append("attribute d_thr must hold 6 numbers")
        if "output_size" in attrs and np.shape(attrs["output_size"]) != (2,):
            problems.append("attribute output_size must be [w, h]")
        left, right = f["left"], f["right"]
        n = left.shape[0]
        if left.dtype != np.uint8 or left.ndim != 4 or left.shape[3] not in (1, 3):
            problems.append(f"left must be uint8 (N, H, W, 1|3), got {left.dtype} {left.shape}")
        if right.shape != left.shape or right.dtype != left.dtype:
            problems.append(f"right {right.shape} differs from left {left.shape}")
        if left.ndim == 4 and left.chunks != (1, *left.shape[1:]):
            problems.append(f"left must have one chunk per sample, got chunks {left.chunks}")
        if "output_size" in attrs and left.ndim == 4:
            w, h = attrs["output_size"]
            if (left.shape[2], left.shape[1]) != (w, h):
                problems.append(
                    f"images are {left.shape[2]}x{left.shape[1]}, attribute says {w}x{h}"
                )
        for key, dtype in {**LABEL_DTYPES, **EXTRA_LABEL_DTYPES}.items():
            if key not in f:
                continue
            d = f[key]
            width = LABEL_WIDTHS.get(key)
            shape = (n,) if width is None else (n, width)
            if d.shape != shape or d.dtype != dtype:
                problems.append(f"{key} must be {dtype} {shape}, got {d.dtype} {d.shape}")
        if f["frame"].shape != (n,) or h5py.check_string_dtype(f["frame"].dtype) is None:
            problems.append(f"frame must be UTF-8 strings ({n},)")
        if ("e_epi" in f) != ("matches" in f):
            problems.append("e_epi and matches must be stored together")
        if not problems and n:
            reader.pair(n - 1)
            labels = reader.labels()
            if not np.all(np.isfinite(labels["wode"])):
                problems.append("wode holds NaN or inf")
    except Exception as exc:  # a damaged file can fail anywhere inside HDF5
        problems.append(f"unreadable content ({type(exc).__name__}: {exc})")
    finally:
        reader.close()
    return [f"{p}: {m}" for m in problems]


# -- dataset folders ------------------------------------------------------------------------


def manifest_path(root: str | Path) -> Path:
    return Path(root) / MANIFEST_NAME


def write_manifest(root: str | Path, manifest: Mapping[str, Any]) -> Path:
    """Write ``root/manifest.json`` atomically (sorted keys, so reproducible)."""
    path = manifest_path(root)
    write_text(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return path


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The parsed ``root/manifest.json``; :class:`ShardError` when missing or corrupt."""
    path = manifest_path(root)
    if not path.is_file():
        raise ShardError(f"{path}: manifest not found (is {root} a calq dataset folder?)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ShardError(f"{path}: not a readable manifest ({exc})") from exc
    if not isinstance(manifest, dict):
        raise ShardError(f"{path}: expected a JSON object")
    for key in ("schema_version", "config", "config_hash", "shards", "totals"):
        if key not in manifest:
            raise ShardError(f"{path}: missing key {key!r}")
    if manifest["schema_version"] != SCHEMA_VERSION:
        raise ShardError(
            f"{path}: schema_version {manifest['schema_version']!r}, expected {SCHEMA_VERSION}"
        )
    shards = manifest["shards"]
    if not isinstance(shards, list) or not all(
        isinstance(s, dict) and {"path", "split", "count", "sha256"} <= set(s) for s in shards
    ):
        raise ShardError(f"{path}: 'shards' must list objects with path, split, count, sha256")
    return manifest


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

"""Golden datasets compared by content with stated tolerances, so that they hold on any CPU.

Why not file hashes: the float64 geometry goes through OpenBLAS, whose kernel is chosen per CPU
(``OPENBLAS_CORETYPE``: SkylakeX on the Intel Xeon the old hashes were pinned on, Haswell on the
AMD EPYC of issue [1/7]). The kernels round differently in the last bits (measured: labels and
matrices 1e-15 to 3e-9 apart relatively, a KITTI pixel now and then one grey level apart), and any
such bit changes a file hash. Byte identity stays a promise *on one machine* (any worker count,
either backend, resume: ``tests/run``); across machines the golden tests compare arrays:

- structure exactly: dataset names, dtypes, shapes, chunking, compression;
- integers and strings exactly (sample indices, frames, crops, JSON keys);
- float64 arrays and JSON numbers to a relative ``RTOL`` = 1e-9 of the dataset's largest
  magnitude (a label or matrix entry near zero is held to the same absolute error as its largest
  entry); float32 arrays (labels stored in float32, such as ``wode``) to one float32 unit in the
  last place, since their float64 value, 1e-9 apart, may round to either neighbour;
- 8-bit images at most ``PIXEL_TOL`` = 1 grey level apart on at most ``PIXEL_SHARE`` = 0.1 % of
  the pixels compared. Small images are stored whole; larger ones (KITTI) as a fixed probe of
  ``PROBE_PIXELS`` pixels per dataset (no KITTI image is copied into the repository) plus each
  image's sum, which may move by at most ``PIXEL_SHARE`` of its pixel count.

The references in ``tests/golden/*.npz`` are recorded with ``python tests/golden_support.py
record DATASET_DIR OUT.npz``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

RTOL = 1e-9
PIXEL_TOL = 1
PIXEL_SHARE = 1e-3
PROBE_PIXELS = 65536
FULL_IMAGE_LIMIT = 1 << 21  # image datasets up to this many values are stored whole
_HASH = np.uint64(2654435761)  # Knuth's multiplicative hash: a fixed, portable probe order
_SHA_KEYS = ("sha256", "checksum")  # manifest entries that hash file bytes


def probe_indices(size: int, n: int = PROBE_PIXELS) -> np.ndarray:
    """``n`` flat indices spread over ``[0, size)``, the same on every machine."""
    k = np.arange(min(n, size), dtype=np.uint64)
    return np.unique((k * _HASH) % np.uint64(size)).astype(np.int64)


def _is_image(name: str, a: np.ndarray) -> bool:
    return a.dtype == np.uint8 and a.ndim >= 3


def _dataset_entries(key: str, ds: h5py.Dataset) -> Iterator[tuple[str, np.ndarray]]:
    a = np.asarray(ds.asstr()[()]).astype(str) if ds.dtype.kind in "OS" else np.asarray(ds[()])
    meta = {
        "dtype": str(ds.dtype),
        "shape": list(ds.shape),
        "chunks": list(ds.chunks) if ds.chunks else None,
        "compression": ds.compression,
    }
    yield f"{key}#meta", np.asarray(json.dumps(meta, sort_keys=True))
    if _is_image(key, a) and a.size > FULL_IMAGE_LIMIT:
        yield f"{key}#probe", a.reshape(-1)[probe_indices(a.size)]
        yield f"{key}#sums", a.reshape(len(a), -1).sum(axis=1, dtype=np.int64)
    else:
        yield key, a


def snapshot(out: Path) -> dict[str, np.ndarray]:
    """Every shard's datasets (images probed when large) and attributes, and the manifest
    without its file checksums, keyed by path relative to ``out``."""
    snap: dict[str, np.ndarray] = {}
    for path in sorted(out.rglob("*.h5")):
        rel = path.relative_to(out).as_posix()
        with h5py.File(path, "r") as f:
            for name in sorted(f.keys()):
                snap.update(_dataset_entries(f"{rel}/{name}", f[name]))
            for name in sorted(f.attrs):
                v = f.attrs[name]
                v = np.asarray(v.decode() if isinstance(v, bytes) else v)
                snap[f"{rel}@{name}"] = v.astype(str) if v.dtype == object else v
    manifest = json.loads((out / "manifest.json").read_text())
    snap["manifest.json"] = np.asarray(json.dumps(_without_checksums(manifest), sort_keys=True))
    return snap


def _without_checksums(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_checksums(v) for k, v in value.items() if k not in _SHA_KEYS}
    if isinstance(value, list):
        return [_without_checksums(v) for v in value]
    return value


def _json_or_none(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return None


def _close_json(a: Any, b: Any, scale: float) -> bool:
    """Same structure and strings; numbers within ``RTOL`` of ``scale``."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close_json(a[k], b[k], scale) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close_json(x, y, scale) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float):
        return type(a) is type(b) and a == b
    if not isinstance(b, int | float):
        return False
    return bool(abs(a - b) <= RTOL * max(scale, abs(b)))


def _compare_text(key: str, got: str, ref: str) -> str | None:
    if got == ref:
        return None
    g, r = _json_or_none(got), _json_or_none(ref)
    if g is not None and r is not None and _close_json(g, r, 0.0):
        return None
    return f"{key}: {got[:120]!r} differs from the reference {ref[:120]!r}"


def _compare_images(key: str, got: np.ndarray, ref: np.ndarray) -> str | None:
    d = np.abs(got.astype(np.int64) - ref.astype(np.int64))
    share = float(np.mean(d > 0)) if d.size else 0.0
    if d.size and (d.max() > PIXEL_TOL or share > PIXEL_SHARE):
        return (
            f"{key}: {int(np.sum(d > 0))} of {d.size} pixels differ (share {share:.2e}, max "
            f"{int(d.max())} grey levels); tolerated: {PIXEL_TOL} grey level on {PIXEL_SHARE:.0e}"
        )
    return None


def _compare_sums(key: str, got: np.ndarray, ref: np.ndarray, pixels: int) -> str | None:
    d = np.abs(got - ref)
    if d.max(initial=0) > PIXEL_SHARE * pixels:
        tolerated = PIXEL_SHARE * pixels
        return f"{key}: an image's pixel sum moved by {int(d.max())} (tolerated {tolerated:.0f})"
    return None


def _compare_numbers(key: str, got: np.ndarray, ref: np.ndarray) -> str | None:
    if np.issubdtype(ref.dtype, np.integer) or ref.dtype == bool:
        return None if np.array_equal(got, ref) else f"{key}: integers differ from the reference"
    finite = np.isfinite(ref)
    if not np.array_equal(finite, np.isfinite(got)) or not np.array_equal(
        got[~finite], ref[~finite]
    ):
        return f"{key}: NaN or inf where the reference has none (or the other way)"
    g, r = got[finite], ref[finite]
    if ref.dtype == np.float32:
        ulps = np.abs(g.astype(np.float64) - r) / np.spacing(np.abs(r)).astype(np.float64)
        if ulps.size and ulps.max() > 1:
            return f"{key}: off by {ulps.max():.3g} float32 units in the last place, beyond 1"
        return None
    scale = float(np.max(np.abs(r), initial=0.0))
    err = np.abs(g.astype(np.float64) - r)
    if err.size and err.max() > RTOL * scale:
        return f"{key}: off by {err.max():.3g}, beyond {RTOL:g} of its scale {scale:.3g}"
    return None


def _pixels_per_image(snap: dict[str, np.ndarray], key: str) -> int:
    shape = json.loads(str(snap[key.rsplit("#", 1)[0] + "#meta"]))["shape"]
    return int(np.prod(shape[1:]))


def compare(got: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> list[str]:
    """What in ``got`` lies outside the tolerances of the reference ``ref`` (empty: equal)."""
    problems = []
    if sorted(got) != sorted(ref):
        missing, extra = sorted(set(ref) - set(got)), sorted(set(got) - set(ref))
        problems.append(f"entries differ: missing {missing[:5]}, unexpected {extra[:5]}")
    for key in sorted(set(got) & set(ref)):
        g, r = got[key], ref[key]
        if g.shape != r.shape or (g.dtype.kind in "US") != (r.dtype.kind in "US"):
            problems.append(
                f"{key}: shape or type {g.shape} {g.dtype}, expected {r.shape} {r.dtype}"
            )
        elif r.dtype.kind in "US":
            texts = zip(g.ravel().tolist(), r.ravel().tolist(), strict=True)
            problems.append(next(filter(None, (_compare_text(key, a, b) for a, b in texts)), ""))
        elif key.endswith("#sums"):
            problems.append(_compare_sums(key, g, r, _pixels_per_image(ref, key)) or "")
        elif r.dtype == np.uint8 and (key.endswith("#probe") or r.ndim >= 3):
            problems.append(_compare_images(key, g, r) or "")
        else:
            problems.append(_compare_numbers(key, g, r) or "")
    return [p for p in problems if p]


def load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def record(out: Path, path: Path) -> None:
    np.savez_compressed(path, **snapshot(out))


if __name__ == "__main__":
    if len(sys.argv) != 4 or sys.argv[1] != "record":
        sys.exit("usage: python tests/golden_support.py record DATASET_DIR OUT.npz")
    record(Path(sys.argv[2]), Path(sys.argv[3]))

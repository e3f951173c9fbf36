"""Verifying shards and datasets against the schema and the manifest.

- :func:`verify_shard`: the schema problems of one shard file (attributes, image and label
  datasets, the per-sample rectification and sequence, readable content); never raises.
- :func:`verify_dataset`: every shard of a dataset folder against its manifest (exists,
  conforms, count, SHA-256, made by the manifest's config, no unlisted shard), or the schema
  of a shard file or a folder without a manifest (``calq-datagen verify``).
- :func:`verify_splits`: the quick check before training or evaluating on some splits
  (checksums and split attributes), raising on the first problem.

"Verify" is the name of these checks of stored data; a pipeline's keys are *validated*
(:mod:`calq_datagen.run.validate`) and "check" is ``calq-check``'s verdict on a live rig.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.errors import DamagedDataError, ShardError
from calq_datagen.shards.manifest import manifest_path, read_manifest, sha256_file
from calq_datagen.shards.reader import ShardReader, StoredDataset, shard_paths
from calq_datagen.shards.schema import (
    EXTRA_LABEL_DTYPES,
    GEOMETRIES,
    LABEL_DTYPES,
    LABEL_WIDTHS,
    MANIFEST_NAME,
    RECTIFICATION_SHAPES,
    REQUIRED_ATTRS,
    SEQUENCE_DATASETS,
    SPLITS,
)

Datasets = Mapping[str, StoredDataset]


# -- one shard ------------------------------------------------------------------------------


def _attribute_problems(attrs: Mapping[str, Any]) -> list[str]:
    """The root attributes: every required one present, ``d_thr`` 6 numbers, ``output_size``
    ``[w, h]``, ``geometry`` known."""
    problems = [
        f"missing attribute {k}" for k in (*REQUIRED_ATTRS, "calq_version") if k not in attrs
    ]
    if "d_thr" in attrs and np.shape(attrs["d_thr"]) != (6,):
        problems.append("attribute d_thr must hold 6 numbers")
    if "output_size" in attrs and np.shape(attrs["output_size"]) != (2,):
        problems.append("attribute output_size must be [w, h]")
    if attrs.get("geometry") not in GEOMETRIES:
        problems.append(f"attribute geometry must be one of {', '.join(GEOMETRIES)}")
    return problems


def _image_problems(ds: Datasets, attrs: Mapping[str, Any]) -> list[str]:
    """``left`` and ``right``: uint8 ``(N, H, W, 1|3)``, alike, one chunk per sample, of the
    attributes' output size."""
    left, right = ds["left"], ds["right"]
    problems = []
    if left.dtype != np.uint8 or len(left.shape) != 4 or left.shape[3] not in (1, 3):
        problems.append(f"left must be uint8 (N, H, W, 1|3), got {left.dtype} {left.shape}")
    if right.shape != left.shape or right.dtype != left.dtype:
        problems.append(f"right {right.shape} differs from left {left.shape}")
    if len(left.shape) == 4 and left.chunks != (1, *left.shape[1:]):
        problems.append(f"left must have one chunk per sample, got chunks {left.chunks}")
    if np.shape(attrs.get("output_size", ())) == (2,) and len(left.shape) == 4:
        w, h = attrs["output_size"]
        if (left.shape[2], left.shape[1]) != (w, h):
            problems.append(f"images are {left.shape[2]}x{left.shape[1]}, attribute says {w}x{h}")
    return problems


def _label_problems(ds: Datasets, n: int) -> list[str]:
    """The label datasets present: their dtypes and shapes; ``frame`` UTF-8 ``(N,)``;
    ``e_epi`` with ``matches``."""
    problems = []
    for key, dtype in {**LABEL_DTYPES, **EXTRA_LABEL_DTYPES}.items():
        if key not in ds:
            continue
        width = LABEL_WIDTHS.get(key)
        shape = (n,) if width is None else (n, width)
        if ds[key].shape != shape or ds[key].dtype != dtype:
            problems.append(f"{key} must be {dtype} {shape}, got {ds[key].dtype} {ds[key].shape}")
    if ds["frame"].shape != (n,) or not ds["frame"].text:
        problems.append(f"frame must be UTF-8 strings ({n},)")
    if ("e_epi" in ds) != ("matches" in ds):
        problems.append("e_epi and matches must be stored together")
    return problems


def _rectification_problems(ds: Datasets, n: int) -> list[str]:
    """Problems of the ``R1, R2, P1, P2`` datasets: all or none, float64 ``(N, *shape)``."""
    present = [k for k in RECTIFICATION_SHAPES if k in ds]
    if not present:
        return []
    if len(present) != len(RECTIFICATION_SHAPES):
        return [f"R1, R2, P1, P2 must be stored together, got {', '.join(present)}"]
    return [
        f"{key} must be float64 {(n, *shape)}, got {ds[key].dtype} {ds[key].shape}"
        for key, shape in RECTIFICATION_SHAPES.items()
        if ds[key].shape != (n, *shape) or ds[key].dtype != np.float64
    ]


def _sequence_problems(ds: Datasets, n: int) -> list[str]:
    """Problems of ``sequence_id`` and ``sequence_pos``: both or neither, int32 ``(N,)``."""
    present = [k for k in SEQUENCE_DATASETS if k in ds]
    if not present:
        return []
    if len(present) != len(SEQUENCE_DATASETS):
        return [f"sequence_id and sequence_pos must be stored together, got {present[0]}"]
    return [
        f"{key} must be {dtype} ({n},), got {ds[key].dtype} {ds[key].shape}"
        for key, dtype in SEQUENCE_DATASETS.items()
        if ds[key].shape != (n,) or ds[key].dtype != dtype
    ]


def _content_problems(reader: ShardReader, n: int) -> list[str]:
    """What reading shows: the last sample's images decode, every WODE label is finite."""
    if not n:
        return []
    reader.pair(n - 1)
    if not np.all(np.isfinite(reader.labels()["wode"])):
        return ["wode holds NaN or inf"]
    return []


def verify_shard(path: str | Path) -> list[str]:
    """Schema problems of one shard file, each ``"<path>: <problem>"`` (empty list: it
    conforms). Never raises: a file HDF5 cannot read is one problem."""
    p = Path(path)
    reader = ShardReader(p)
    try:
        ds = reader.datasets()  # opens the file, checks the version and the datasets' names
    except ShardError as exc:
        return [str(exc)]
    problems: list[str] = []
    try:
        attrs = reader.attrs
        n = ds["left"].shape[0]
        problems += _attribute_problems(attrs)
        problems += _image_problems(ds, attrs)
        problems += _label_problems(ds, n)
        problems += _rectification_problems(ds, n)
        problems += _sequence_problems(ds, n)
        if not problems:
            problems += _content_problems(reader, n)
    except Exception as exc:  # a damaged file can fail anywhere inside HDF5
        problems.append(f"unreadable content ({type(exc).__name__}: {exc})")
    finally:
        reader.close()
    return [f"{p}: {m}" for m in problems]


# -- a dataset ------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifyResult:
    """Outcome of :func:`verify_dataset`: ``bad`` maps a shard path to its problems;
    ``checksums``: whether they were compared with a manifest's."""

    path: Path
    checked: int
    bad: dict[str, list[str]] = field(default_factory=dict)
    checksums: bool = True

    @property
    def ok(self) -> bool:
        return not self.bad


def shard_paths_on_disk(root: Path) -> list[Path]:
    """Shard files in ``root/<split>/`` whatever the manifest says."""
    return [f for s in SPLITS if (root / s).is_dir() for f in sorted((root / s).glob("shard-*.h5"))]


def _listed_problems(path: Path, entry: Mapping[str, Any], config_hash: str) -> list[str]:
    """Problems of a shard the manifest lists: missing, checksum, schema, count, config, split."""
    if not path.is_file():
        return ["missing"]
    problems = []
    digest = sha256_file(path)
    if digest != entry["sha256"]:
        problems.append(
            f"checksum {digest[:12]} differs from the manifest's {entry['sha256'][:12]}"
        )
    schema = verify_shard(path)
    problems += [s.split(": ", 1)[-1] for s in schema]
    if not schema:
        with ShardReader(path) as r:
            if len(r) != int(entry["count"]):
                problems.append(f"{len(r)} samples, the manifest lists {entry['count']}")
            if r.config_hash != config_hash:
                problems.append("made by another config than the manifest's")
            if r.split != entry["split"]:
                problems.append(f"split {r.split!r}, the manifest lists {entry['split']!r}")
    return problems


def _verify_manifest(root: Path) -> VerifyResult:
    """Every shard the manifest of ``root`` lists, the unlisted ones, the totals."""
    manifest = read_manifest(root)
    bad: dict[str, list[str]] = {}
    listed = set()
    for e in manifest["shards"]:
        sp = root / e["path"]
        listed.add(sp.resolve())
        problems = _listed_problems(sp, e, manifest["config_hash"])
        if problems:
            bad[e["path"]] = problems
    for sp in shard_paths_on_disk(root):
        if sp.resolve() not in listed:
            bad[str(sp.relative_to(root))] = ["not listed in the manifest"]
    total = sum(int(e["count"]) for e in manifest["shards"])
    if manifest["totals"].get("all", total) != total:
        bad[MANIFEST_NAME] = [f"totals.all {manifest['totals'].get('all')} != {total}"]
    return VerifyResult(root, len(manifest["shards"]), bad, True)


def verify_dataset(path: str | Path) -> VerifyResult:
    """Check schema and checksums of every shard.

    For a folder with a manifest: every listed shard exists, conforms to the schema, has the
    listed count and SHA-256 and was made by the manifest's config; no unlisted shard lies in
    the split folders. For one shard file or a folder without a manifest: the schema only.

    Raises:
        ShardError: nothing at ``path``, no shards there, or an unreadable manifest.
    """
    p = Path(path)
    if not p.exists():
        raise ShardError(f"{p}: no such dataset folder or shard")
    if p.is_dir() and (p / MANIFEST_NAME).is_file():
        return _verify_manifest(p)
    paths = shard_paths(p)
    if not paths:
        raise ShardError(f"{p}: no shards found")
    bad = {str(sp): problems for sp in paths if (problems := verify_shard(sp))}
    return VerifyResult(p, len(paths), bad, False)


def verify_splits(root: str | Path, splits: tuple[str, ...]) -> int:
    """Check the shards of ``splits`` in the dataset folder ``root`` against its manifest,
    before training or evaluating on them: each file's SHA-256 (one sequential read) and its
    ``split`` attribute. Returns the number of shards checked.

    Raises:
        DamagedDataError: a shard's checksum differs from the manifest's, or HDF5 cannot read it.
        ShardError: a shard is missing, or its split attribute disagrees with the manifest.
    """
    p = Path(root)
    checked = 0
    for e in read_manifest(p)["shards"]:
        if e["split"] not in splits:
            continue
        path = p / e["path"]
        if not path.is_file():
            raise ShardError(f"{path}: shard listed in {manifest_path(p)} not found")
        if sha256_file(path) != e["sha256"]:
            raise DamagedDataError(
                f"{path}: checksum differs from the manifest's (damaged or edited); "
                f"see calq-datagen verify {p}, or pass --no-verify"
            )
        with ShardReader(path) as reader:
            stored = reader.split
        if stored != e["split"]:
            raise ShardError(
                f"{path}: the shard's split attribute is {stored!r}, the manifest lists it as "
                f"{e['split']!r} (edited manifest?)"
            )
        checked += 1
    return checked

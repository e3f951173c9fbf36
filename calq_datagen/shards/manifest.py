"""Names, checksums and the dataset manifest: ``shard-NNNNN.h5``, SHA-256 of a file, atomic
text writes and ``OUT/manifest.json`` (read, checked, written)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from calq_common.atomic import atomic_write_text
from calq_common.errors import ShardError
from calq_datagen.shards.schema import MANIFEST_NAME, READABLE_VERSIONS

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
    if manifest["schema_version"] not in READABLE_VERSIONS:
        raise ShardError(
            f"{path}: schema_version {manifest['schema_version']!r}, expected "
            + " or ".join(str(v) for v in READABLE_VERSIONS)
        )
    shards = manifest["shards"]
    if not isinstance(shards, list) or not all(
        isinstance(s, dict) and {"path", "split", "count", "sha256"} <= set(s) for s in shards
    ):
        raise ShardError(f"{path}: 'shards' must list objects with path, split, count, sha256")
    return manifest

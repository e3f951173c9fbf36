"""The output folder of a run: claiming it (or refusing another config's dataset), the resume
records (a sidecar ``OUT/.partial/<split>-shard-NNNNN.json`` per finished shard, and the
manifest's entries), the shards that can be kept, and the manifest written last."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calq_common.errors import ConfigError, ShardError
from calq_datagen.run.config import PipelineConfig
from calq_datagen.run.plan import ShardJob
from calq_datagen.shards import (
    MANIFEST_NAME,
    SPLITS,
    read_manifest,
    sha256_file,
    write_manifest,
    write_text,
)

PARTIAL_DIR = ".partial"
_CONFIG_RECORD = "config.json"


@dataclass(frozen=True)
class ShardResult:
    """What a task returns (and what its sidecar records)."""

    path: str
    split: str
    start: int
    stop: int
    count: int
    sha256: str
    fingerprint: str
    skipped_frames: tuple[str, ...] = ()
    seconds: float = 0.0
    peak_rss_mb: float = 0.0

    def entry(self) -> dict[str, Any]:
        """The manifest entry of this shard."""
        return {
            "path": self.path,
            "split": self.split,
            "count": self.count,
            "start": self.start,
            "stop": self.stop,
            "sha256": self.sha256,
            "fingerprint": self.fingerprint,
            "skipped_frames": list(self.skipped_frames),
        }

    @classmethod
    def from_entry(cls, e: dict[str, Any]) -> ShardResult:
        return cls(
            path=e["path"],
            split=e["split"],
            start=int(e["start"]),
            stop=int(e["stop"]),
            count=int(e["count"]),
            sha256=e["sha256"],
            fingerprint=e.get("fingerprint", ""),
            skipped_frames=tuple(e.get("skipped_frames", ())),
        )


def write_sidecar(out: Path, job: ShardJob, result: ShardResult) -> None:
    """Record a finished shard in ``out/.partial`` (what a resumed run keeps)."""
    record = json.dumps(result.entry(), sort_keys=True, indent=1)
    write_text(out / PARTIAL_DIR / job.record_name, record + "\n")


@dataclass(frozen=True)
class OutputState:
    """The output folder's state before a run: the records of an earlier run, by shard path."""

    out: Path
    records: dict[str, ShardResult] = field(default_factory=dict)


def _calq_entries(out: Path) -> list[Path]:
    return [out / n for n in (*SPLITS, PARTIAL_DIR, MANIFEST_NAME) if (out / n).exists()]


def _existing_hash(out: Path) -> str | None:
    if (out / MANIFEST_NAME).is_file():
        try:
            return str(read_manifest(out)["config_hash"])
        except ShardError:
            return "unreadable manifest"
    rec = out / PARTIAL_DIR / _CONFIG_RECORD
    if rec.is_file():
        try:
            return str(json.loads(rec.read_text())["config_hash"])
        except (OSError, ValueError, KeyError, TypeError):
            return "unreadable record"
    return None


def _remove_dataset(out: Path) -> None:
    for p in _calq_entries(out):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink()


def prepare_output(out: Path, config: PipelineConfig, overwrite: bool) -> OutputState:
    """Check and claim the output folder; load the records of a resumable earlier run.

    Raises :class:`ShardError` when the folder cannot be written and :class:`ConfigError` when
    it holds another config (unless ``overwrite``, which removes the old dataset first).
    """
    h = config.config_hash()
    if out.exists() and not out.is_dir():
        raise ShardError(f"{out}: output exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ShardError(f"{out}: cannot create the output folder ({exc.strerror})") from exc
    if not os.access(out, os.W_OK | os.X_OK):
        raise ShardError(f"{out}: output folder is not writable")
    existing = _existing_hash(out)
    if overwrite:
        try:
            _remove_dataset(out)
        except OSError as exc:
            raise ShardError(f"{out}: cannot remove the old dataset ({exc.strerror})") from exc
    elif existing is not None and existing.startswith("unreadable"):
        raise ShardError(f"{out}: holds an {existing} of an earlier run; use --overwrite")
    elif existing is not None and existing != h:
        raise ConfigError(
            f"{out}: holds a dataset of another config (hash {existing[:12]}, this run "
            f"{h[:12]}); use --overwrite or another --out"
        )
    elif existing is None and any(out.iterdir()):
        raise ConfigError(f"{out}: folder is not empty and holds no calq dataset; use --overwrite")
    partial = out / PARTIAL_DIR
    try:
        partial.mkdir(exist_ok=True)
        record = {"config": config.to_dict(), "config_hash": h}
        write_text(partial / _CONFIG_RECORD, json.dumps(record, sort_keys=True) + "\n")
    except (OSError, ShardError) as exc:
        raise ShardError(f"{out}: output folder is not writable ({exc})") from exc
    state = OutputState(out)
    if (out / MANIFEST_NAME).is_file():
        for e in read_manifest(out)["shards"]:
            state.records[e["path"]] = ShardResult.from_entry(e)
    for rec in sorted(partial.glob("*.json")):
        if rec.name == _CONFIG_RECORD:
            continue
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
            r = ShardResult.from_entry(json.loads(rec.read_text()))
            state.records[r.path] = r
    remove_temporaries(out)  # leftovers of a killed run
    return state


def remove_temporaries(out: Path) -> None:
    """Remove the temporary shards and records a killed or failed run left behind."""
    for folder in (*SPLITS, PARTIAL_DIR):
        if (out / folder).is_dir():
            for tmp in (out / folder).glob("*.tmp-*"):
                with contextlib.suppress(OSError):
                    tmp.unlink()


def kept_record(job: ShardJob, out: Path, records: dict[str, ShardResult]) -> ShardResult | None:
    """The record of ``job``'s shard when it can be kept: same fingerprint and sample range, and
    the file's checksum matches; ``None`` when it must be made again."""
    r = records.get(job.path)
    path = out / job.path
    if r is None or r.fingerprint != job.fingerprint or (r.start, r.stop) != (job.start, job.stop):
        return None
    if not path.is_file() or sha256_file(path) != r.sha256:
        return None
    return r


def finish_output(out: Path, manifest: dict[str, Any]) -> None:
    """Write ``out/manifest.json`` (atomically, last) and remove the resume records."""
    write_manifest(out, manifest)
    shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)

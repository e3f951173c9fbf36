"""The output folder of a run: locking and claiming it (or refusing another config's dataset,
and anything calq did not write), the resume records (a sidecar
``OUT/.partial/<split>-shard-NNNNN.json`` per finished shard, and the manifest's entries), the
shards that can be kept (each re-checked against its file, so that a lost manifest is rebuilt
and a stale entry corrected), and the manifest written last."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calq_common.errors import ConfigError, ShardError
from calq_common.folders import make_folder
from calq_common.lock import LOCK_NAME, FolderLock, folder_lock
from calq_datagen.run.config import PipelineConfig
from calq_datagen.run.plan import ShardJob
from calq_datagen.shards import (
    MANIFEST_NAME,
    SPLITS,
    ShardReader,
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
    """The output folder's state before a run: the records of an earlier run, by shard path,
    and the folder's lock (held until the run ends: :meth:`FolderLock.release`)."""

    out: Path
    lock: FolderLock
    records: dict[str, ShardResult] = field(default_factory=dict)


_SHARD_FILE = re.compile(r"^shard-\d{5}(\.tmp-\d+)?\.h5$")
_TOP_FILES = re.compile(r"^manifest(\.tmp-\d+)?\.json$")


def _foreign_files(out: Path) -> list[str]:
    """Paths (relative to ``out``) of what calq did not write: anything but the manifest, the
    resume records, the lock, and files of shard naming in the split folders."""
    foreign: list[str] = []
    for entry in sorted(out.iterdir()):
        name = entry.name
        if name in (PARTIAL_DIR, LOCK_NAME) or _TOP_FILES.match(name):
            continue
        if name in SPLITS and entry.is_dir() and not entry.is_symlink():
            for f in sorted(entry.iterdir()):
                if not (_SHARD_FILE.match(f.name) and f.is_file() and not f.is_symlink()):
                    foreign.append(f"{name}/{f.name}")
            continue
        foreign.append(name)
    return foreign


def _listing(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (
        f" and {len(names) - limit} more" if len(names) > limit else ""
    )


def _existing_hash(out: Path) -> str | None:
    """The config hash of the dataset in ``out`` (manifest, else resume record), ``None`` when
    there is none or it is unreadable (a lost or damaged manifest is rebuilt from the shards)."""
    with contextlib.suppress(ShardError):
        if (out / MANIFEST_NAME).is_file():
            return str(read_manifest(out)["config_hash"])
    rec = out / PARTIAL_DIR / _CONFIG_RECORD
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        return str(json.loads(rec.read_text())["config_hash"])
    return None


def _shard_hashes(out: Path) -> set[str]:
    """The config hashes of the shards in the split folders (damaged ones left out)."""
    hashes = set()
    for split in SPLITS:
        for f in sorted((out / split).glob("shard-?????.h5")) if (out / split).is_dir() else ():
            with contextlib.suppress(ShardError), ShardReader(f) as r:
                if r.config_hash is not None:
                    hashes.add(r.config_hash)
    return hashes


def _remove_dataset(out: Path) -> None:
    """Remove what calq wrote in ``out`` (:func:`_foreign_files` must be empty)."""
    for name in os.listdir(out):
        p = out / name
        if name == PARTIAL_DIR:
            shutil.rmtree(p)
        elif name in SPLITS:
            for f in p.iterdir():
                f.unlink()
            p.rmdir()
        elif name != LOCK_NAME:
            p.unlink()


def _claim(out: Path, config_hash: str, overwrite: bool) -> None:
    """Refuse ``out`` when it holds another config's dataset, or files calq did not write and
    no dataset; with ``overwrite`` remove the calq dataset in it, only when nothing else is
    there (a user's own files are never deleted)."""
    foreign = _foreign_files(out)
    if overwrite:
        if foreign:
            raise ConfigError(
                f"{out}: --overwrite removes only what calq wrote, and the folder also holds "
                f"{_listing(foreign)}; move them or choose another --out"
            )
        try:
            _remove_dataset(out)
        except OSError as exc:
            raise ShardError(f"{out}: cannot remove the old dataset ({exc.strerror})") from exc
        return
    existing = _existing_hash(out)
    found = {existing} if existing is not None else _shard_hashes(out)
    if not found and foreign:
        raise ConfigError(
            f"{out}: folder is not empty and holds no calq dataset ({_listing(foreign)}); "
            "choose another --out"
        )
    others = found - {config_hash}
    if others:
        raise ConfigError(
            f"{out}: holds a dataset of another config (hash {sorted(others)[0][:12]}, this run "
            f"{config_hash[:12]}); use --overwrite or another --out"
        )


def prepare_output(out: Path, config: PipelineConfig, overwrite: bool) -> OutputState:
    """Check, lock and claim the output folder; load the records of a resumable earlier run.

    Raises :class:`ShardError` when the folder cannot be written, :class:`LockError` when
    another run holds it, and :class:`ConfigError` when it holds another config (unless
    ``overwrite``, which removes the old dataset first) or files calq did not write and no
    dataset.
    """
    if out.exists() and not out.is_dir():
        raise ShardError(f"{out}: output exists and is not a folder")
    reason = make_folder(out)
    if reason is not None:
        raise ShardError(f"{out}: cannot create the output folder ({reason})")
    if not os.access(out, os.W_OK | os.X_OK):
        raise ShardError(f"{out}: output folder is not writable")
    try:
        lock = folder_lock(out, "dataset folder")
    except OSError as exc:
        raise ShardError(f"{out}: output folder is not writable ({exc.strerror})") from exc
    try:
        return _claimed_state(out, config, overwrite, lock)
    except BaseException:
        lock.release()
        raise


def _claimed_state(
    out: Path, config: PipelineConfig, overwrite: bool, lock: FolderLock
) -> OutputState:
    h = config.config_hash()
    _claim(out, h, overwrite)
    partial = out / PARTIAL_DIR
    try:
        partial.mkdir(exist_ok=True)
        record = {"config": config.to_dict(), "config_hash": h}
        write_text(partial / _CONFIG_RECORD, json.dumps(record, sort_keys=True) + "\n")
    except (OSError, ShardError) as exc:
        raise ShardError(f"{out}: output folder is not writable ({exc})") from exc
    state = OutputState(out, lock)
    with contextlib.suppress(ShardError):  # an unreadable manifest is rebuilt from the shards
        if (out / MANIFEST_NAME).is_file():
            for e in read_manifest(out)["shards"]:
                with contextlib.suppress(KeyError, TypeError, ValueError):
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


@dataclass(frozen=True)
class Kept:
    """A shard an earlier run left that this run keeps: its record as checked against the
    file, and what was wrong with the earlier record (``""``: nothing)."""

    record: ShardResult
    note: str = ""


def kept_record(
    job: ShardJob, out: Path, records: dict[str, ShardResult], config_hash: str
) -> Kept | None:
    """``job``'s shard when it can be kept, else ``None`` (it must be made again).

    A recorded shard is kept when its plan fingerprint and sample range are unchanged and the
    file's checksum matches the record; a shard without a record (its manifest was lost) when
    the file is of this config. Either way the record is rebuilt from the file itself (split,
    count, frames, sample indices), so an edited or stale entry is corrected, not kept.
    """
    r = records.get(job.path)
    path = out / job.path
    if not path.is_file():
        return None
    if r is not None and (
        r.fingerprint != job.fingerprint or (r.start, r.stop) != (job.start, job.stop)
    ):
        return None
    digest = sha256_file(path)
    if r is not None and digest != r.sha256:
        return None
    checked = _record_from_shard(job, path, digest, config_hash)
    if checked is None:
        return None
    if r is None:
        return Kept(checked, f"recovered {job.path} from the shard (no record of it)")
    if r.entry() != checked.entry():
        diff = [k for k in checked.entry() if checked.entry()[k] != r.entry()[k]]
        was = ", ".join(f"{k} {r.entry()[k]} -> {checked.entry()[k]}" for k in diff)
        return Kept(checked, f"corrected the record of {job.path} ({was})")
    return Kept(checked)


def _record_from_shard(
    job: ShardJob, path: Path, digest: str, config_hash: str
) -> ShardResult | None:
    """The record of ``job`` that the shard file at ``path`` supports, or ``None`` when the file
    is not ``job``'s (another config or split, other frames or samples) or is unreadable."""
    try:
        with ShardReader(path) as reader:
            shard_hash, split = reader.config_hash, reader.split
            labels = reader.labels()
    except ShardError:
        return None
    if shard_hash != config_hash or split != job.split:
        return None
    frames = [str(f) for f in labels["frame"]]
    indices = [int(k) for k in labels["sample_index"]]
    expected_frames: list[str] = []
    expected: list[int] = []
    skipped: list[str] = []
    present = set(frames)
    for g in job.groups:
        fid = str(g.frame.frame_id)
        if fid in present:
            expected_frames += [fid] * len(g.sample_indices)
            expected += [int(k) for k in g.sample_indices]
        else:
            skipped.append(fid)
    if frames != expected_frames or indices != expected:
        return None
    return ShardResult(
        path=job.path,
        split=job.split,
        start=job.start,
        stop=job.stop,
        count=len(indices),
        sha256=digest,
        fingerprint=job.fingerprint,
        skipped_frames=tuple(skipped),
    )


def stray_shards(out: Path, planned: set[str]) -> list[str]:
    """Shard files in ``out``'s split folders that the plan has no job for (relative paths)."""
    return [
        f"{s}/{f.name}"
        for s in SPLITS
        if (out / s).is_dir()
        for f in sorted((out / s).glob("shard-?????.h5"))
        if f"{s}/{f.name}" not in planned
    ]


def finish_output(out: Path, manifest: dict[str, Any]) -> None:
    """Write ``out/manifest.json`` (atomically, last) and remove the resume records."""
    write_manifest(out, manifest)
    shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)

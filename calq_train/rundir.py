"""The run folder of a fit: claiming and locking it, the per-epoch commit and the recovery rule
after a kill, and the checksum files beside each checkpoint.

Per epoch, rank 0 commits one unit (:func:`calq_common.commit.commit_files`): ``last.pt``, its
``last.pt.sha256``, when the test loss improved ``best.pt`` (the same bytes) and
``best.pt.sha256``, and ``metrics.csv`` (a row per epoch of the checkpoint's history). The
files are staged, a journal listing their hashes is the commit point, then they are renamed
into place. :func:`repair_run` (run by ``fit --resume`` before it continues) applies the
recovery rule: a journal is rolled forward, anything else staged is dropped. A kill at any
step so resumes to epoch ``e`` or ``e - 1`` whole: ``best.pt`` the best epoch of
``metrics.csv``, every epoch in it once, the epoch after it trained again.

A folder written before the unit commit (``last.pt``, its checksum, ``best.pt`` and its
checksum, ``metrics.csv``, each renamed into place on its own) is repaired by the rule of that
order: ``last.pt`` is trusted over a checksum file that differs only when it is one epoch
ahead of ``metrics.csv`` (the kill between the two writes); ``best.pt`` is copied from it when
it is the best epoch; ``metrics.csv`` is rewritten from its history.
"""

from __future__ import annotations

import csv
import io
import shutil
from pathlib import Path
from typing import Any

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.commit import JOURNAL, commit_files, recover_files, sha256_bytes, staged_path
from calq_common.errors import CheckpointError, ConfigError
from calq_common.folders import make_folder
from calq_common.lock import FolderLock, folder_lock
from calq_train.checkpoint import (
    checkpoint_bytes,
    checksum_path,
    checksum_text,
    load_checkpoint,
    sha256_file,
    stored_checksum,
    write_checksum,
)

LAST, BEST, METRICS = "last.pt", "best.pt", "metrics.csv"
RUN_FILES = (LAST, BEST, METRICS, f"{LAST}.sha256", f"{BEST}.sha256", JOURNAL)
"""What a fit writes in its run folder (``--overwrite`` removes exactly these and their
staged copies)."""


def refuse_existing_run(out: Path, *, resume: bool, overwrite: bool) -> None:
    """CheckpointError when ``out`` holds a run and neither ``resume`` nor ``overwrite`` is
    given (checked again under the lock by :func:`claim_run_folder`)."""
    if resume and overwrite:
        raise ConfigError("fit: give either --resume or --overwrite, not both")
    present = [n for n in RUN_FILES if (out / n).exists()]
    if present and not (resume or overwrite):
        raise CheckpointError(
            f"{out}: holds a run ({', '.join(present)}); pass --resume to continue it or "
            "--overwrite to replace it, or choose another --out"
        )


def claim_run_folder(out: Path, *, resume: bool, overwrite: bool) -> FolderLock:
    """Create and lock ``out`` for a fit; refuse an existing run unless ``resume`` (continue it)
    or ``overwrite`` (remove its files first). The lock is held until released."""
    reason = make_folder(out)
    if reason is not None:
        raise CheckpointError(f"{out}: cannot create the run folder ({reason})")
    try:
        lock = folder_lock(out, "run folder")
    except OSError as exc:
        raise CheckpointError(f"{out}: run folder is not writable ({exc.strerror})") from exc
    try:
        refuse_existing_run(out, resume=resume, overwrite=overwrite)
        if overwrite:
            for name in RUN_FILES:
                (out / name).unlink(missing_ok=True)
                staged_path(out / name).unlink(missing_ok=True)
    except BaseException:
        lock.release()
        raise
    return lock


def _copy_atomic(src: Path, dst: Path) -> None:
    try:
        with atomic_path(dst) as tmp:
            shutil.copyfile(src, tmp)
    except OSError as exc:
        raise CheckpointError(f"{dst}: cannot write checkpoint ({exc.strerror or exc})") from exc


def commit_epoch(out: Path, state: dict[str, Any], improved: bool, metrics: str) -> None:
    """Commit one epoch as one unit: ``last.pt`` and its checksum, ``best.pt`` and its
    checksum when ``improved``, and ``metrics`` as ``metrics.csv`` (module docstring)."""
    data = checkpoint_bytes(state)
    side = checksum_text(LAST, sha256_bytes(data)).encode()
    files = [(LAST, data), (f"{LAST}.sha256", side)]
    if improved:
        best_side = checksum_text(BEST, sha256_bytes(data)).encode()
        files += [(BEST, data), (f"{BEST}.sha256", best_side)]
    files.append((METRICS, metrics.encode()))
    try:
        commit_files(out, files)
    except OSError as exc:
        raise CheckpointError(
            f"{out}: cannot write the epoch's files ({exc.strerror or exc})"
        ) from exc


def _same_bytes(a: Path, b: Path) -> bool:
    if a.stat().st_size != b.stat().st_size:
        return False
    with open(a, "rb") as fa, open(b, "rb") as fb:
        while True:
            x, y = fa.read(1 << 20), fb.read(1 << 20)
            if x != y:
                return False
            if not x:
                return True


def repair_run(out: Path) -> dict[str, Any] | None:
    """Apply the recovery rule to a run folder (module docstring); returns the loaded, checked
    ``last.pt`` (None when the folder holds none). CheckpointError when ``last.pt`` differs
    from its checksum file and no interrupted write explains it."""
    try:
        recover_files(out, RUN_FILES)
    except OSError as exc:
        raise CheckpointError(f"{out}: cannot complete the interrupted commit ({exc})") from None
    last = out / LAST
    if not last.is_file():
        return None
    ckpt = load_checkpoint(last, verify=False)
    stored = stored_checksum(last)
    if stored != sha256_file(last):
        if stored is not None and int(ckpt["epoch"]) != _metrics_rows(out / METRICS) + 1:
            raise CheckpointError(
                f"{last}: damaged checkpoint, its SHA-256 differs from {LAST}.sha256 and no "
                "interrupted write explains it; restore it or start again with --overwrite"
            )
        write_checksum(last)
    _repair_best(out, ckpt)
    return ckpt


def _repair_best(out: Path, ckpt: dict[str, Any]) -> None:
    """``best.pt`` and its checksum brought up to ``last.pt`` when ``last.pt`` is the best
    epoch (a folder of the per-file writer: the unit commit never leaves them behind)."""
    last, best = out / LAST, out / BEST
    epoch, best_epoch = int(ckpt["epoch"]), int(ckpt.get("best_epoch", 0))
    if best_epoch != epoch or epoch <= 0:
        return
    stale = not best.is_file()
    if not stale:
        try:
            stale = int(load_checkpoint(best, verify=False)["epoch"]) != epoch
        except CheckpointError:
            stale = True
    if stale:
        _copy_atomic(last, best)
        write_checksum(best)
    elif _same_bytes(last, best) or not checksum_path(best).is_file():
        write_checksum(best)


def _metrics_rows(path: Path) -> int:
    """The data rows of a ``metrics.csv`` (0 when it is missing or unreadable)."""
    try:
        with open(path, encoding="utf-8", newline="") as f:
            return sum(1 for _ in csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error):
        return 0


# -- metrics.csv --------------------------------------------------------------------------

METRICS_COLUMNS = (
    "epoch",
    "train_loss",
    "test_loss",
    "test_sigma",
    "test_mae",
    "lr",
    "seconds",
    "train_samples_per_s",
)


def metrics_columns(labels: tuple[str, ...]) -> tuple[str, ...]:
    """The columns of ``metrics.csv``: :data:`METRICS_COLUMNS` for one label; with several,
    ``test_sigma_<label>`` and ``test_mae_<label>`` (label units) for each instead of
    ``test_sigma`` and ``test_mae``. ``train_loss`` and ``test_loss`` are the weighted MSE over
    the normalised targets."""
    if len(labels) == 1:
        return METRICS_COLUMNS
    per_label = [f"test_{m}_{k}" for k in labels for m in ("sigma", "mae")]
    return ("epoch", "train_loss", "test_loss", *per_label, "lr", "seconds", "train_samples_per_s")


def metrics_text(history: list[dict[str, float]], columns: tuple[str, ...]) -> str:
    """The text of ``metrics.csv``: a header and one row per epoch of ``history``, ``columns``
    (:func:`metrics_columns`)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: row[k] for k in columns})
    return buf.getvalue()


def write_metrics(path: Path, history: list[dict[str, float]], columns: tuple[str, ...]) -> None:
    """Write ``metrics.csv`` of a run from ``history`` (atomically; :func:`metrics_text`)."""
    atomic_write_text(path, metrics_text(history, columns), fsync=False)

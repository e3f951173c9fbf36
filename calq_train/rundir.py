"""The run folder of a fit: claiming and locking it, the per-epoch commit, its repair after a
kill, and the checksum files beside each checkpoint.

Per epoch, rank 0 writes, in this order: ``last.pt`` (atomically: this is the epoch's commit,
everything else follows from it), ``last.pt.sha256``, and when the test loss improved
``best.pt`` (a byte copy of ``last.pt``) and ``best.pt.sha256``; then ``metrics.csv``. A kill
between two of these writes leaves ``last.pt`` of epoch ``e`` (or ``e - 1``) whole, and the
files after it possibly behind: :func:`repair_run` (run by ``fit --resume`` before it
continues) brings them up to ``last.pt`` -- ``best.pt`` from ``last.pt`` when ``last.pt``
itself is the best epoch, both checksum files, ``metrics.csv`` from the stored history -- so
``best.pt`` never stays stale while ``--resume`` reports it current.
"""

from __future__ import annotations

import csv
import io
import shutil
from pathlib import Path
from typing import Any

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.errors import CheckpointError, ConfigError
from calq_common.folders import make_folder
from calq_common.lock import FolderLock, folder_lock
from calq_train.checkpoint import (
    checksum_path,
    load_checkpoint,
    save_checkpoint,
    write_checksum,
)

LAST, BEST, METRICS = "last.pt", "best.pt", "metrics.csv"
RUN_FILES = (LAST, BEST, METRICS, f"{LAST}.sha256", f"{BEST}.sha256")
"""What a fit writes in its run folder (``--overwrite`` removes exactly these)."""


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


def commit_epoch(out: Path, state: dict[str, Any], improved: bool) -> None:
    """Write one epoch's checkpoints: ``last.pt`` (the commit), then ``best.pt`` when
    ``improved``, each with its checksum file (``metrics.csv`` is the caller's, after)."""
    last = out / LAST
    save_checkpoint(state, last)
    if improved:
        _copy_atomic(last, out / BEST)
        write_checksum(out / BEST)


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


def repair_run(out: Path) -> dict[str, Any]:
    """Bring a run folder's files up to its ``last.pt`` (see the module docstring); returns
    the loaded ``last.pt``. ``last.pt`` is written atomically, so it is trusted over its
    checksum file, which a kill can leave one epoch behind."""
    last, best = out / LAST, out / BEST
    ckpt = load_checkpoint(last, verify=False)
    write_checksum(last)
    epoch, best_epoch = int(ckpt["epoch"]), int(ckpt.get("best_epoch", 0))
    if best_epoch == epoch and epoch > 0:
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
    return ckpt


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


def write_metrics(path: Path, history: list[dict[str, float]], columns: tuple[str, ...]) -> None:
    """``metrics.csv`` of a run: one row per epoch, ``columns`` (:func:`metrics_columns`)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: row[k] for k in columns})
    atomic_write_text(path, buf.getvalue(), fsync=False)

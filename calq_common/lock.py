"""An exclusive lock on an output folder, held for a run's life.

:func:`folder_lock` takes ``fcntl.flock`` on ``<folder>/.calq.lock`` without waiting and writes
this process's pid into it; a second run on the same folder fails at once with a
:class:`~calq_common.errors.LockError` naming the holder's pid. The kernel drops the lock when
the holder exits, however it exits (SIGKILL included), so a stale lock file never blocks a
later run. On release the file is removed; a taker checks that the file it locked is still
the one under the name (not one a releasing holder just unlinked), so two runs never both hold
the lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

LOCK_NAME = ".calq.lock"


def _holder(path: Path) -> str:
    """The pid written into a held lock file, as text ("unknown" when unreadable)."""
    try:
        text = path.read_text(encoding="utf-8").strip()
    except OSError:
        return "unknown"
    return text if text.isdigit() else "unknown"


class FolderLock:
    """A taken lock on a folder; :meth:`release` (or the ``with`` block's end) gives it back."""

    def __init__(self, folder: Path, fd: int) -> None:
        self.folder = folder
        self.path = folder / LOCK_NAME
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            self.path.unlink()
        os.close(self._fd)  # closing the descriptor drops the flock
        self._fd = None

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.release()


def folder_lock(folder: str | Path, what: str = "folder") -> FolderLock:
    """Take the exclusive lock of ``folder`` (which must exist) or raise at once.

    Args:
        folder: the output folder.
        what: what the folder is, for the message (``"dataset folder"``, ``"run folder"``).

    Raises:
        LockError: another process holds it (the message names its pid).
        OSError: the lock file cannot be created (callers turn it into their own error).
    """
    from calq_common.errors import LockError

    path = Path(folder) / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise LockError(
                f"{folder}: {what} is in use by another calq process (pid {_holder(path)}); "
                "wait for it to finish or stop it"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # a releasing holder unlinked the file we locked: take the new one
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return FolderLock(Path(folder), fd)

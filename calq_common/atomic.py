"""Atomic file output: nothing half-written ever appears under a final name.

Every writer in calq goes through :func:`atomic_path`: it yields a temporary sibling
``<stem>.tmp-<pid><suffix>`` (same folder, so the rename is atomic; same suffix, so libraries
that choose a format by extension still do), and on success syncs it and renames it into place
with :func:`os.replace`; on any exception the temporary file is removed and the final name is
untouched. ``OSError`` propagates: callers turn it into their own one-line error.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

TMP_MARK = ".tmp-"
"""Marks temporary names; leftovers of a killed run match ``*.tmp-*``."""


def temp_sibling(path: str | Path) -> Path:
    """``<stem>.tmp-<pid><suffix>`` next to ``path``."""
    p = Path(path)
    return p.with_name(f"{p.stem}{TMP_MARK}{os.getpid()}{p.suffix}")


def fsync_path(path: str | Path) -> None:
    """Flush a file's data (or a folder's entries) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path to write; on success move it to ``path`` atomically.

    Args:
        path: the final name.
        fsync: sync the file and its folder to disk around the rename (default); leave it off
            for large outputs whose integrity is checked otherwise (shards carry checksums).
    """
    final = Path(path)
    tmp = temp_sibling(final)
    try:
        yield tmp
        if fsync:
            fsync_path(tmp)
        os.replace(tmp, final)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if fsync:
        with contextlib.suppress(OSError):  # some file systems refuse to sync a folder
            fsync_path(final.parent)


def atomic_write_bytes(path: str | Path, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | Path, text: str, *, fsync: bool = True) -> Path:
    """Write UTF-8 ``text`` (``\\n`` line ends) to ``path`` atomically."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)
    return Path(path)

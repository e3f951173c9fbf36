"""Creating an output folder, with a reason a user can act on when it cannot be made.

``mkdir`` under a virtual file system (``/proc``, ``/sys``) fails with "No such file or
directory" although the parent exists; :func:`make_folder` names the real cause instead.
"""

from __future__ import annotations

import os
from pathlib import Path

_VIRTUAL = frozenset({"proc", "sysfs", "devtmpfs", "devpts", "cgroup", "cgroup2", "debugfs"})


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _fs_type(path: Path) -> str:
    """The file system type of ``path`` (``/proc/self/mounts``; "" where unknown)."""
    best, kind = "", ""
    try:
        with open("/proc/self/mounts", encoding="utf-8") as f:
            lines = f.read().splitlines()
    except OSError:
        return ""
    target = str(path.resolve())
    for line in lines:
        fields = line.split()
        if len(fields) < 3:
            continue
        mount = fields[1].replace("\\040", " ")
        inside = target == mount or target.startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best):
            best, kind = mount, fields[2]
    return kind


def unwritable_reason(path: str | Path, exc: OSError) -> str:
    """Why ``path`` could not be created or written, in words (``exc`` is what the OS said)."""
    anc = _existing_ancestor(Path(path))
    fs = _fs_type(anc)
    if fs in _VIRTUAL:
        return f"{anc} is on the virtual {fs} file system, which holds no files of yours"
    if not anc.is_dir():
        return f"{anc} exists and is not a folder"
    if not os.access(anc, os.W_OK | os.X_OK):
        return f"{anc} is not writable"
    return f"{exc.strerror or exc} under {anc}"


def make_folder(path: str | Path) -> str | None:
    """Create ``path`` (and its parents); ``None`` on success, else the reason it failed."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return unwritable_reason(path, exc)
    return None

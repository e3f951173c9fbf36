"""Several files of one folder committed as one unit: all of them or none, wherever a kill lands.

:func:`commit_files` writes a unit in four steps:

1. each file's bytes under its staged name ``<name>.staged`` (synced to disk);
2. the journal ``commit-pending.json`` (atomically, :mod:`calq_common.atomic`), listing each
   name with the SHA-256 of its bytes -- the commit point;
3. each staged file renamed onto its final name, in the unit's order;
4. the journal removed.

The recovery rule (:func:`recover_files`, run by every writer before it writes, and by whoever
resumes the folder): a journal means the unit was committed, so it is rolled forward -- each
staged file that holds its listed hash is renamed into place, a final file that already holds
it is kept -- and the journal goes; no journal means the unit never was, so its staged files
and temporary leftovers are removed and the folder holds the previous unit, whole. Recovery is
itself a sequence of renames and one removal, so a kill during it is recovered the same way.

Readers need not write: a file matches either its own record (a checksum file) or the hash a
pending journal lists for it (:func:`pending_sha256`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from calq_common.atomic import TMP_MARK, atomic_write_text, fsync_path

JOURNAL = "commit-pending.json"
STAGED = ".staged"
_FORMAT = "calq-commit"


class CommitError(OSError):
    """A pending commit that cannot be completed: a file it lists is missing or damaged."""


def staged_path(path: Path) -> Path:
    """``<name>.staged`` beside ``path``: where a unit's file waits for its commit."""
    return path.with_name(path.name + STAGED)


def sha256_bytes(data: bytes) -> str:
    """The hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """The hex SHA-256 of the file at ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def commit_files(folder: Path, files: Sequence[tuple[str, bytes]]) -> None:
    """Write ``files`` (``(name, bytes)`` in order) into ``folder`` as one unit (module
    docstring); a pending unit of an earlier, killed writer is completed first. OSError
    propagates."""
    names = [name for name, _ in files]
    recover_files(folder, names)
    entries = []
    for name, data in files:
        _stage(staged_path(folder / name), data)
        entries.append((name, sha256_bytes(data)))
    _write_journal(folder / JOURNAL, entries)
    for name in names:
        _move(staged_path(folder / name), folder / name)
    _sync_folder(folder)
    _drop(folder / JOURNAL)


def recover_files(folder: Path, names: Iterable[str] = ()) -> bool:
    """Apply the recovery rule to ``folder``: roll a journalled unit forward, then remove the
    staged files and temporary leftovers of ``names`` and of the journal. True when a unit was
    rolled forward. CommitError when a journalled file is neither staged nor in place."""
    journal = folder / JOURNAL
    entries = _read_journal(journal)
    if entries is not None:
        for name, digest in entries:
            staged, final = staged_path(folder / name), folder / name
            if staged.is_file() and sha256_file(staged) == digest:
                _move(staged, final)
            elif not (final.is_file() and sha256_file(final) == digest):
                raise CommitError(
                    f"{final}: a pending commit ({journal.name}) lists it, but neither it nor "
                    f"{staged.name} holds the committed bytes"
                )
        _sync_folder(folder)
        _drop(journal)
    for name in {*names, *(n for n, _ in entries or ()), JOURNAL}:
        _remove_leftovers(folder / name)
    return entries is not None


def pending_sha256(folder: Path, name: str) -> str | None:
    """The SHA-256 that a pending journal in ``folder`` lists for ``name``, else None."""
    for listed, digest in _read_journal(folder / JOURNAL) or ():
        if listed == name:
            return digest
    return None


def committed_path(folder: Path, name: str) -> Path:
    """Where ``name``'s committed bytes are now: its staged file while a pending journal lists
    it and the file waits there, else ``folder / name``."""
    staged = staged_path(folder / name)
    if pending_sha256(folder, name) is not None and staged.is_file():
        return staged
    return folder / name


# -- the steps (each a separate function: the kill-at-every-step test stops after any) --------


def _stage(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _write_journal(path: Path, entries: list[tuple[str, str]]) -> None:
    body = {"format": _FORMAT, "files": [[n, d] for n, d in entries]}
    atomic_write_text(path, json.dumps(body) + "\n")


def _move(src: Path, dst: Path) -> None:
    os.replace(src, dst)


def _drop(path: Path) -> None:
    path.unlink(missing_ok=True)
    _sync_folder(path.parent)


def _sync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # some file systems refuse to sync a folder
        fsync_path(folder)


def _read_journal(path: Path) -> list[tuple[str, str]] | None:
    """The entries of a journal, None when there is none. The journal is written atomically,
    so one that exists is whole; one that is not calq's is ignored like no journal."""
    try:
        body = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(body, dict) or body.get("format") != _FORMAT:
            return None
        return [(str(n), str(d)) for n, d in body["files"]]
    except (OSError, UnicodeDecodeError, ValueError, TypeError, KeyError):
        return None


def _remove_leftovers(path: Path) -> None:
    """Remove ``path``'s staged file and the temporary siblings a killed writer left."""
    staged_path(path).unlink(missing_ok=True)
    for tmp in path.parent.glob(f"{path.stem}{TMP_MARK}*{path.suffix}"):
        tmp.unlink(missing_ok=True)

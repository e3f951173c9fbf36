"""Mutations of shipped input files for the property tests of issue 28 ("inputs tried by the
thousand"): truncation, wrong types, NaN and inf, huge and negative numbers, missing and
duplicated lines (keys), numbers dropped or doubled (wrong matrix shapes), non-UTF-8 bytes.

:func:`mutations` draws a list of one to three :class:`Mutation`; :func:`apply` applies them to a
file's bytes, deterministically (positions are fractions of the file, indices wrap around), so
that hypothesis shrinks a failing case to a short list of small edits. :class:`Tally` counts the
cases a test tried and how they ended.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from hypothesis import strategies as st

NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
VALUES = (
    b"nan",
    b"NaN",
    b".nan",
    b"inf",
    b"-inf",
    b".inf",
    b"-.inf",
    b"1e308",
    b"1e999",
    b"-1e999",
    b"1e-320",
    b"-1",
    b"-1e9",
    b"0",
    b"-0.0",
    b"9" * 40,
    b"-" + b"9" * 400,
    b"abc",
    b'"1.5"',
    b"'x'",
    b"[]",
    b"{}",
    b"[1, 2]",
    b"[[1, 2], [3, 4]]",
    b"null",
    b"~",
    b"true",
    b"",
    b"0x10",
    b"1_000",
    b": :",
    b"- - -",
    b"{a: [",
    b"!!python/object:os.system",
    b"!!binary x",
    b"*alias",
    b"&a [1]",
    b"[" * 3000,
    b"<x>" * 3,
    b"%YAML:1.0",
)
BYTES = (b"\xff\xfe", b"\x00", b"\xc3\x28", b"\x80\x81\x82", b"\xed\xa0\x80", b"\r\n\r", b"\t")
KINDS = ("truncate", "value", "drop_number", "double_number", "drop_line", "double_line")
KINDS += ("swap_lines", "bytes", "scale")
SCALES = (b"1e6", b"-1", b"1e300", b"1e-300", b"-1e12")


@dataclass(frozen=True)
class Mutation:
    """One edit: ``kind`` (of :data:`KINDS`), where (``at``, a fraction of the file or of its
    numbers / lines) and with what (``pick``, an index into the kind's choices)."""

    kind: str
    at: float
    pick: int


def mutation() -> st.SearchStrategy[Mutation]:
    return st.builds(
        Mutation,
        st.sampled_from(KINDS),
        st.floats(0.0, 1.0, exclude_max=True, allow_nan=False),
        st.integers(0, 1000),
    )


def mutations(max_size: int = 3) -> st.SearchStrategy[list[Mutation]]:
    """One to ``max_size`` edits."""
    return st.lists(mutation(), min_size=1, max_size=max_size)


def _index(at: float, n: int) -> int:
    return min(int(at * n), n - 1)


def _edit_number(data: bytes, m: Mutation) -> bytes:
    found = list(NUMBER.finditer(data))
    if not found:
        return data[: _index(m.at, len(data) + 1)]
    hit = found[_index(m.at, len(found))]
    a, b = hit.span()
    if m.kind == "value":
        new = VALUES[m.pick % len(VALUES)]
    elif m.kind == "drop_number":
        end = b + (1 if data[b : b + 1] == b"," else 0)
        return data[:a] + data[end:]
    elif m.kind == "double_number":
        new = hit.group() + b", " + hit.group()
    else:  # scale: the number times a factor (huge, tiny, negative)
        factor = float(SCALES[m.pick % len(SCALES)])
        new = repr(float(hit.group()) * factor).encode()
    return data[:a] + new + data[b:]


def _edit_lines(data: bytes, m: Mutation) -> bytes:
    lines = data.splitlines(keepends=True)
    if not lines:
        return data
    i = _index(m.at, len(lines))
    if m.kind == "drop_line":
        del lines[i]
    elif m.kind == "double_line":
        lines.insert(i, lines[i])
    else:
        j = m.pick % len(lines)
        lines[i], lines[j] = lines[j], lines[i]
    return b"".join(lines)


def apply_one(data: bytes, m: Mutation) -> bytes:
    """``data`` with the edit ``m``."""
    if m.kind == "truncate":
        return data[: _index(m.at, len(data) + 1)]
    if m.kind == "bytes":
        at = _index(m.at, len(data) + 1)
        return data[:at] + BYTES[m.pick % len(BYTES)] + data[at:]
    if m.kind in ("drop_line", "double_line", "swap_lines"):
        return _edit_lines(data, m)
    return _edit_number(data, m)


def apply(data: bytes, edits: list[Mutation]) -> bytes:
    """``data`` with ``edits`` applied in order."""
    for m in edits:
        data = apply_one(data, m)
    return data


@dataclass
class Tally:
    """How the cases of one property test ended: loaded, or refused with a CalqError (by the
    error's class name)."""

    name: str
    loaded: int = 0
    refused: dict[str, int] = field(default_factory=dict)

    def refuse(self, exc: BaseException) -> None:
        kind = type(exc).__name__
        self.refused[kind] = self.refused.get(kind, 0) + 1

    @property
    def cases(self) -> int:
        return self.loaded + sum(self.refused.values())

    def line(self) -> str:
        refused = ", ".join(f"{n} {k}" for k, n in sorted(self.refused.items()))
        return f"fuzz {self.name}: {self.cases} cases, {self.loaded} loaded, refused: {refused}"

"""Spearman rank correlation of two columns of a CSV table (a sweep's, or any other).

:func:`correlate` reads the table (:func:`read_table`), keeps the rows where both columns are
finite and returns a :class:`Correlation`; e.g. WODE against ``e_epi`` in a sweep's
``sweep.csv``, or WODE against odometry drift in a trials table.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from calq_common.errors import CalqError

MIN_CORRELATION_ROWS = 3


class TableError(CalqError, ValueError):
    """A CSV table given for analysis is missing, malformed, or lacks a column or rows."""


@dataclass(frozen=True)
class Correlation:
    """Spearman rank correlation of two CSV columns over the rows where both are finite.

    Attributes:
        x, y: the column names; ``rho``: Spearman's rank correlation in [-1, 1];
        ``p_value``: two-sided p-value of ``rho = 0`` (scipy); ``n``: rows used;
        ``dropped``: rows ignored because a value was NaN, empty or infinite.
    """

    x: str
    y: str
    rho: float
    p_value: float
    n: int
    dropped: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "x": self.x,
            "y": self.y,
            "rho": self.rho,
            "p_value": self.p_value,
            "n": self.n,
            "dropped": self.dropped,
        }


def read_table(source: str | Path | TextIO) -> dict[str, list[str]]:
    """The columns of a CSV with a header row, as ``{name: [cell, ...]}`` (strings).

    Raises:
        TableError: the file is missing, unreadable or empty, a column name repeats, or a row
            has the wrong number of fields.
    """
    name = str(source) if isinstance(source, str | Path) else getattr(source, "name", "<stream>")
    if isinstance(source, str | Path):
        path = Path(source)
        if path.is_dir():
            raise TableError(f"{path}: expected a CSV file, found a folder")
        if not path.is_file():
            raise TableError(f"{path}: CSV file not found")
        try:
            text = path.read_text(encoding="utf-8-sig")  # tolerate a byte-order mark
        except (OSError, UnicodeDecodeError) as exc:
            raise TableError(f"{path}: not a readable UTF-8 text file ({exc})") from exc
        stream: TextIO = io.StringIO(text)
    else:
        stream = source
    try:
        rows = list(csv.reader(stream))
    except csv.Error as exc:
        raise TableError(f"{name}: not a valid CSV file ({exc})") from exc
    rows = [r for r in rows if r]
    if not rows:
        raise TableError(f"{name}: empty CSV file, expected a header row")
    header = [c.strip() for c in rows[0]]
    repeated = sorted({c for c in header if header.count(c) > 1})
    if repeated:
        raise TableError(f"{name}: repeated column name(s) {', '.join(map(repr, repeated))}")
    columns: dict[str, list[str]] = {c: [] for c in header}
    for line, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise TableError(
                f"{name}: row {line} has {len(row)} fields, expected {len(header)} as in the header"
            )
        for c, cell in zip(header, row, strict=True):
            columns[c].append(cell.strip())
    return columns


def _numeric(name: str, column: str, cells: list[str]) -> np.ndarray:
    values = np.empty(len(cells))
    for k, cell in enumerate(cells):
        if cell == "":
            values[k] = np.nan
            continue
        try:
            values[k] = float(cell)
        except ValueError:
            raise TableError(
                f"{name}: column {column!r}, row {k + 2}: expected a number, got {cell!r}"
            ) from None
    return values


def correlate(source: str | Path | TextIO, x: str, y: str) -> Correlation:
    """Spearman rank correlation (``scipy.stats.spearmanr``) of columns ``x`` and ``y``.

    Rows where either value is empty, NaN or infinite are ignored and counted in
    ``Correlation.dropped``.

    Raises:
        TableError: a missing or malformed file, an unknown column (the message names the
            available ones), a non-numeric cell, fewer than 3 usable rows, or a constant column.
    """
    from scipy.stats import spearmanr

    name = str(source) if isinstance(source, str | Path) else getattr(source, "name", "<stream>")
    table = read_table(source)
    for column in (x, y):
        if column not in table:
            raise TableError(f"{name}: no column {column!r}; available columns: {', '.join(table)}")
    xs = _numeric(name, x, table[x])
    ys = _numeric(name, y, table[y])
    ok = np.isfinite(xs) & np.isfinite(ys)
    n = int(ok.sum())
    if n < MIN_CORRELATION_ROWS:
        raise TableError(
            f"{name}: {n} rows with finite {x!r} and {y!r}, expected at least "
            f"{MIN_CORRELATION_ROWS} for a rank correlation"
        )
    for column, values in ((x, xs[ok]), (y, ys[ok])):
        if np.all(values == values[0]):
            raise TableError(
                f"{name}: column {column!r} is constant over the {n} usable rows, "
                "so its rank correlation is undefined"
            )
    res = spearmanr(xs[ok], ys[ok])
    return Correlation(
        x=x,
        y=y,
        rho=float(res.statistic),
        p_value=float(res.pvalue),
        n=n,
        dropped=len(xs) - n,
    )

"""``monitor --plot FILE.png``: the running estimate per frame with its interval against the
tolerance.

One panel per label: the window's running value after each frame (a line), its interval (a
band) and the tolerance (a dashed line); a decision is a vertical line. For the geometric
estimator (:func:`row_series`) the interval is its 95 % interval and the labels are
``misalignment_px``, and ``depth_error`` when a reference is given; for a network
(:func:`network_series`) the running median +- 2 sigma, the band its tolerance rule judges.
A frame that gave no estimate (skipped before any, or too few matches) leaves a gap. The
figure is drawn on matplotlib's Agg canvas (no display) and written through
:func:`calq_common.atomic.atomic_path`, so no half-written PNG appears under ``FILE``.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from calq_check.verdict import QUANTITIES, Quantity
from calq_common.atomic import atomic_path

if TYPE_CHECKING:
    from calq_check.aggregate import Step
    from calq_check.rowstream import RowStep

NAN = float("nan")


@dataclass(frozen=True)
class Series:
    """One label's running estimate: per frame its index, the value and the interval
    (``low``, ``high``; NaN where there was none), the tolerance (None: none drawn), what the
    interval is (``interval``: ``"95 %"``, ``"+- 2 sigma"``) and the frames that decided."""

    label: str
    index: tuple[int, ...]
    value: tuple[float, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    tolerance: float | None
    interval: str
    decided: tuple[int, ...] = ()


def row_series(
    steps: Sequence[RowStep], labels: Sequence[str], tolerances: dict[str, float]
) -> list[Series]:
    """The series of the estimator's ``labels`` over its stream ``steps``."""
    out = []
    decided = _first_decisions([(s.index, s.window_start, s.decided) for s in steps])
    for label in labels:
        rows = []
        for s in steps:
            iv = s.estimate.labels.get(label) if s.estimate is not None else None
            rows.append((NAN, NAN, NAN) if iv is None else (iv.value, iv.low, iv.high))
        value, low, high = (tuple(r[k] for r in rows) for k in range(3))
        index = tuple(s.index for s in steps)
        out.append(Series(label, index, value, low, high, tolerances[label], "95 %", decided))
    return out


def network_series(steps: Sequence[Step]) -> list[Series]:
    """The series of a network's running medians (+- 2 sigma) over its stream ``steps``."""
    if not steps:
        return []
    decided = _first_decisions([(s.index, s.window_start, s.decided) for s in steps])
    out = []
    for k, j0 in enumerate(steps[0].estimate.judgements):
        js = [s.estimate.judgements[k] for s in steps]
        out.append(
            Series(
                j0.label,
                tuple(s.index for s in steps),
                tuple(j.median for j in js),
                tuple(j.median - 2 * j.sigma for j in js),
                tuple(j.median + 2 * j.sigma for j in js),
                js[-1].tolerance,
                "+- 2 sigma",
                decided,
            )
        )
    return out


def _first_decisions(steps: Sequence[tuple[int, int, bool]]) -> tuple[int, ...]:
    """The index of each window's first decided step, of ``(index, window_start, decided)``."""
    out: list[int] = []
    seen: set[int] = set()
    for index, start, decided in steps:
        if decided and start not in seen:
            seen.add(start)
            out.append(index)
    return tuple(out)


def _panel(ax: Any, s: Series) -> None:
    q = QUANTITIES.get(s.label, Quantity(s.label, ""))
    scale = q.factor
    x = list(s.index)
    ax.fill_between(
        x,
        [v * scale for v in s.low],
        [v * scale for v in s.high],
        color="tab:blue",
        alpha=0.25,
        label=f"interval ({s.interval})",
    )
    ax.plot(x, [v * scale for v in s.value], "o-", color="tab:blue", ms=3, label="running")
    if s.tolerance is not None and math.isfinite(s.tolerance):
        ax.axhline(s.tolerance * scale, color="tab:red", ls="--", lw=1, label="tolerance")
    for k, i in enumerate(s.decided):
        ax.axvline(i, color="0.4", lw=0.8, ls=":", label="decided" if k == 0 else None)
    unit = f" [{q.unit}]" if q.unit else ""
    ax.set_ylabel(f"{q.name}{unit}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def plot_running(path: str | Path, series: Sequence[Series], title: str) -> Path:
    """Write the panels of ``series`` (one per label, frames on x) to ``path`` (PNG),
    atomically; OSError when it cannot be written."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(series))
    fig = Figure(figsize=(7.0, 2.6 * n), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    for ax, s in zip(axes, series, strict=False):
        _panel(ax, s)
    from matplotlib.ticker import MaxNLocator

    axes[0].set_title("\n".join(textwrap.wrap(title, 80)), fontsize=9)
    axes[-1].set_xlabel("frame")
    axes[-1].xaxis.set_major_locator(MaxNLocator(integer=True))
    out = Path(path)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    return out

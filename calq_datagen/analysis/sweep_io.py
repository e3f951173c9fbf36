"""A sweep's files: ``sweep.csv`` and the figures ``wode.png``, ``e_epi.png``, ``matches.png``.

:func:`write_sweep_csv` writes the CSV (columns :data:`~calq_datagen.analysis.sweep.CSV_COLUMNS`),
:func:`sweep_figures` builds the figures (matplotlib is imported only there) and
:func:`save_sweep` writes all four into a folder, each atomically.
"""

from __future__ import annotations

import csv
import math
import textwrap
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from calq_common.atomic import atomic_path
from calq_common.errors import ConfigError
from calq_datagen.analysis.sweep import CSV_COLUMNS, DOF_UNITS, SweepResult
from calq_datagen.geometry.disturbance import DOF_NAMES

if TYPE_CHECKING:
    from matplotlib.figure import Figure

_DOF_MEANING = ("along x", "along y", "along z", "about x", "about y", "about z")


def _format_float(v: float) -> str:
    return "nan" if math.isnan(v) else repr(float(v))


def write_sweep_csv(result: SweepResult, out: str | Path | TextIO) -> None:
    """Write ``result`` as CSV with the header :data:`CSV_COLUMNS` (NaN written as ``nan``).

    ``out`` is a path (written to a temporary name, then renamed into place) or a text file.
    """
    if not isinstance(out, str | Path):
        _write_rows(result, out)
        return
    with atomic_path(out) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        _write_rows(result, f)


def _write_rows(result: SweepResult, f: TextIO) -> None:
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in result.rows():
        writer.writerow(
            [
                row["dof"],
                _format_float(row["d"]),
                _format_float(row["wode"]),
                _format_float(row["e_epi"]),
                row["matches"],
            ]
        )


# -- the figures -------------------------------------------------------------------------------

_STYLES = ("-o", "--s", ":^")


def sweep_figures(result: SweepResult, title: str = "") -> dict[str, Figure]:
    """The three figures of a sweep, keyed ``"wode"``, ``"e_epi"``, ``"matches"``.

    Each figure has two panels sharing the y-axis: translations x, y, z against ``d_i`` in
    metres and rotations alpha, beta, gamma against ``d_i`` in radians, each with a legend
    naming the DoFs, a secondary top axis ``d_i / d_thr`` (when the panel's three thresholds
    are equal) and dotted lines at ``+-d_thr``. ``e_epi`` uses a log scale; steps where it is
    NaN (too few matches) are marked with crosses on the bottom edge.
    """
    from matplotlib.figure import Figure

    w, h = result.output_size
    specs = {
        "wode": ("WODE (dimensionless; 1 = every DoF at d_thr)", "WODE"),
        "e_epi": (f"e_epi (px at {w}x{h}, log scale)", "Epipolar error e_epi"),
        "matches": ("SIFT matches (count)", "SIFT matches behind e_epi"),
    }
    figures: dict[str, Figure] = {}
    for key, (ylabel, what) in specs.items():
        fig = Figure(figsize=(11.0, 4.4), layout="constrained")
        axes = fig.subplots(1, 2, sharey=True)
        for panel, ax in enumerate(axes):
            dofs = range(3 * panel, 3 * panel + 3)
            _draw_panel(ax, result, key, dofs)
            ax.set_ylabel(ylabel if panel == 0 else "")
        if key == "e_epi" and np.any(np.isfinite(result.e_epi) & (result.e_epi > 0)):
            axes[0].set_yscale("log")
        heading = f"{what} against a disturbance of one DoF (others 0)"
        fig.suptitle(f"{heading}\n{textwrap.fill(title, 120)}" if title else heading)
        figures[key] = fig
    return figures


def _draw_panel(ax: Any, result: SweepResult, key: str, dofs: Iterable[int]) -> None:
    dofs = list(dofs)
    unit = DOF_UNITS[dofs[0]]
    kind = "translation" if unit == "m" else "rotation"
    curves = [result.curve(DOF_NAMES[i]) for i in dofs]
    for style, i, c in zip(_STYLES, dofs, curves, strict=True):
        ax.plot(
            c.d,
            getattr(c, key),
            style,
            color=f"C{i}",  # six distinct colours across both panels
            markersize=3.5,
            linewidth=1.4,
            label=f"{c.dof} ({_DOF_MEANING[i]})",
        )
    if key == "e_epi":  # after the curves, so that the legend lists the DoFs first
        label = "x marks: NaN (too few matches)"
        for i, c in zip(dofs, curves, strict=True):
            bad = ~np.isfinite(c.e_epi)
            if np.any(bad):
                ax.plot(
                    c.d[bad],
                    np.full(int(bad.sum()), 0.02),  # just above the bottom edge
                    "x",
                    color=f"C{i}",
                    markersize=7,
                    transform=ax.get_xaxis_transform(),
                    label=label,
                )
                label = "_nolegend_"
    thr = result.d_thr[dofs]
    if np.allclose(thr, thr[0]):
        t = float(thr[0])
        for s in (-t, t):
            ax.axvline(s, color="0.5", linestyle=":", linewidth=1.0)
        top = ax.secondary_xaxis("top", functions=(lambda v, t=t: v / t, lambda v, t=t: v * t))
        top.set_xlabel(f"d_i / d_thr  (d_thr = {t:g} {unit}; dotted: +-d_thr)")
    ax.set_xlabel(f"d_i, {kind} ({unit})")
    ax.grid(True, alpha=0.3)
    ax.legend(title="degree of freedom", fontsize=8, title_fontsize=8, loc="best")


def save_sweep(result: SweepResult, out_dir: str | Path, title: str = "") -> dict[str, Path]:
    """Write ``sweep.csv``, ``wode.png``, ``e_epi.png`` and ``matches.png`` into ``out_dir``.

    The folder is created if needed; each file is written to a temporary name and renamed into
    place. Returns the paths keyed ``"csv"``, ``"wode"``, ``"e_epi"``, ``"matches"``.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{out}: expected an output folder, found a file")
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "sweep.csv"}
    write_sweep_csv(result, paths["csv"])
    for key, fig in sweep_figures(result, title=title).items():
        path = out / f"{key}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        paths[key] = path
    return paths

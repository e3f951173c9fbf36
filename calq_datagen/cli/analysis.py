"""calq-datagen verbs (analysis): ``sweep``, ``correlate`` and ``audit``.

Thin layers over :func:`calq_datagen.analysis.sweep.sweep` /
:func:`calq_datagen.analysis.sweep_io.save_sweep`,
:func:`calq_datagen.analysis.correlation.correlate` and
:func:`calq_datagen.analysis.audit.audit_dataset`: load, call, save, print.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import click

from calq_common.images import read_image
from calq_common.progress import progress_bar
from calq_datagen.analysis.audit import audit_dataset
from calq_datagen.analysis.audit_io import format_audit, plot_audit
from calq_datagen.analysis.correlation import correlate
from calq_datagen.analysis.sweep import (
    CSV_COLUMNS,
    DEFAULT_RANGE,
    DEFAULT_STEPS,
    DOF_NAMES,
    SweepSpec,
    sweep,
)
from calq_datagen.analysis.sweep_io import save_sweep
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import (
    D_THR,
    SIZE,
    calibration_options,
    d_thr_text,
    open_calibration,
)
from calq_datagen.shards import SPLITS, ShardReader, shard_paths


def _short(path: Path, parts: int = 3) -> str:
    """The last ``parts`` components of ``path`` (enough to tell the cameras apart)."""
    return "/".join(path.parts[-parts:])


def _default_workers() -> int:
    return max(1, os.cpu_count() or 1)


@cli.command(name="sweep")
@calibration_options("The rig's true calibration (file or folder, any supported format).")
@click.option(
    "--left", "left_path", required=True, type=click.Path(path_type=Path), help="Raw left image."
)
@click.option(
    "--right",
    "right_path",
    required=True,
    type=click.Path(path_type=Path),
    help="Raw right image.",
)
@click.option(
    "--d-thr",
    "d_thr",
    required=True,
    type=D_THR,
    help="Threshold d_thr, metres for translations and radians for rotations: one number "
    "(e.g. 0.05) or x,y,z,alpha,beta,gamma.",
)
@click.option(
    "--steps",
    type=int,
    default=DEFAULT_STEPS,
    show_default=True,
    help="Grid points per degree of freedom (odd, so that d = 0 is included).",
)
@click.option(
    "--range",
    "range_factor",
    type=float,
    default=DEFAULT_RANGE,
    show_default=True,
    help="Sweep d_i over [-RANGE d_thr, +RANGE d_thr].",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=Path("sweep"),
    show_default=True,
    help="Output folder for sweep.csv, wode.png, e_epi.png, matches.png.",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes (default: all CPU cores).",
)
@click.option(
    "--output-size",
    type=SIZE,
    default=None,
    help="Size WxH of the rectified images SIFT runs on (default: the raw size); "
    "e_epi is in pixels of this size. A smaller size is faster.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def sweep_cmd(
    calib_path: Path,
    left_path: Path,
    right_path: Path,
    d_thr: float | tuple[float, ...],
    steps: int,
    range_factor: float,
    out_dir: Path,
    workers: int | None,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    output_size: tuple[int, int] | None,
    as_json: bool,
    no_progress: bool,
) -> None:
    """Sweep each degree of freedom alone and record WODE, e_epi and the SIFT match count.

    Each of x, y, z (metres) and alpha, beta, gamma (radians) is disturbed alone over
    [-RANGE d_thr, +RANGE d_thr]; the raw pair is re-rectified with the disturbed calibration
    as the generator does. Writes OUT/sweep.csv (dof, d, wode, e_epi, matches) and the figures
    OUT/wode.png, OUT/e_epi.png, OUT/matches.png.
    """
    spec = SweepSpec(steps=steps, range_factor=range_factor, output_size=output_size)
    total = spec.evaluations  # checks the grid first
    calib = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    left = read_image(left_path)
    right = read_image(right_path)
    n_workers = workers or _default_workers()
    # a bar for people; nothing for logs, so errors stay one line
    shown = sys.stderr.isatty() and not no_progress
    with progress_bar(total=total, desc="sweep", unit="step", enabled=shown) as progress:
        result = sweep(left, right, calib, d_thr, spec, workers=n_workers, progress=progress)
    title = f"left {_short(left_path)}, right {_short(right_path)}; {calib.source or calib_path}"
    paths = save_sweep(result, out_dir, title=title)
    failed = sum(1 for v in result.e_epi if math.isnan(v))
    w, h = result.output_size
    if as_json:
        record = {
            "rows": len(result),
            "steps": result.steps,
            "d_thr": d_thr,
            "range": range_factor,
            "output_size": [w, h],
            "seconds": result.seconds,
            "cpu_seconds": result.cpu_seconds,
            "workers": n_workers,
            "e_epi_nan_rows": failed,
            "files": {k: str(v) for k, v in paths.items()},
        }
        click.echo(json.dumps(record, sort_keys=True))
        return
    click.echo(
        f"sweep: {len(result)} rows ({len(DOF_NAMES)} DoFs x {result.steps} steps, "
        f"d_thr {d_thr_text(d_thr)}, range {range_factor:g}) at {w}x{h} px in "
        f"{result.seconds:.1f} s "
        f"(CPU {result.cpu_seconds:.1f} s) with {n_workers} worker(s); "
        f"e_epi NaN in {failed} row(s)"
    )
    for key in ("csv", "wode", "e_epi", "matches"):
        click.echo(f"wrote {paths[key]}")


@cli.command(name="correlate")
@click.argument("csv_path", type=click.Path(path_type=Path), metavar="CSV")
@click.option("--x", "x", required=True, help=f"Column name, e.g. {CSV_COLUMNS[2]}.")
@click.option("--y", "y", required=True, help=f"Column name, e.g. {CSV_COLUMNS[3]}.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
def correlate_cmd(csv_path: Path, x: str, y: str, as_json: bool) -> None:
    """Spearman rank correlation of columns X and Y of a CSV, with its p-value.

    Rows where either value is empty or NaN (e.g. e_epi when matching failed) are ignored and
    counted.
    """
    result = correlate(csv_path, x, y)
    if as_json:
        click.echo(json.dumps(result.to_dict(), sort_keys=True))
        return
    click.echo(
        f"spearman rho({x}, {y}) = {result.rho:.4f}, p = {result.p_value:.3g}, "
        f"n = {result.n} ({result.dropped} row(s) with NaN ignored)"
    )


@cli.command(name="audit")
@click.option(
    "--shards",
    "path",
    required=True,
    type=click.Path(path_type=Path),
    help="Dataset folder (manifest.json), or one shard file.",
)
@click.option(
    "--split",
    type=click.Choice(SPLITS),
    default=None,
    help="Audit only this split (default: every split).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the audit as one JSON object.")
@click.option(
    "--plot", type=click.Path(path_type=Path, dir_okay=False), default=None, help="Write a PNG."
)
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def audit_cmd(
    path: Path, split: str | None, as_json: bool, plot: Path | None, no_progress: bool
) -> None:
    """Measure what of each label the nuisances a drifted rig never shows give away.

    Per nuisance (left view rotation and its tilt / pan / roll, rectified focal length,
    principal point, crop size, border fraction, brightness): its range and Spearman r with
    each label; per label: the cross-validated sigma of the better of a degree-2 ridge and a
    k-NN regressor from the nuisances alone, beside the label's spread, and a verdict.
    """
    n = sum(_count(p) for p in shard_paths(path, split)) if path.exists() else None
    with progress_bar(
        total=n,
        desc="audit",
        unit="sample",
        enabled=sys.stderr.isatty() and bool(n) and not no_progress,
    ) as progress:
        report = audit_dataset(path, split, progress=progress)
    if as_json:
        click.echo(json.dumps(report.to_dict(), indent=2, sort_keys=True))
    else:
        click.echo(format_audit(report))
    if plot is not None:
        written = plot_audit(report, plot)
        if not as_json:
            click.echo(f"plot: {written}")


def _count(shard: Path) -> int:
    with ShardReader(shard) as r:
        return len(r)

"""calq-datagen verbs (odometry): ``odometry``.

A thin layer over :func:`calq_datagen.odometry.trials.evaluate_odometry`: load the pipeline's
frames, call, print the summary. ORB-SLAM3 (``pyorbslam3``) is the optional extra ``slam``;
without it the verb exits 2 with one line saying so.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from calq_common.errors import ConfigError
from calq_datagen.cli import cli
from calq_datagen.geometry.disturbance import d_thr_vector
from calq_datagen.run.config import load_config


def _d_thr(value: str) -> float | tuple[float, ...]:
    try:
        parts = [float(v) for v in str(value).split(",")]
        d_thr_vector(parts)  # the generator's own check: one or six finite positive numbers
    except (ValueError, ConfigError):
        raise click.BadParameter(
            f"expected a positive number or 6 comma-separated positive numbers, got {value!r}",
            param_hint="--d-thr",
        ) from None
    return parts[0] if len(parts) == 1 else tuple(parts)


def _fmt(v: Any, spec: str = ".3g") -> str:
    return "n/a" if v is None else format(v, spec)


def _interval(ci: list[float] | None) -> str:
    return "" if ci is None else f"(95 % CI {ci[0]:.2f} to {ci[1]:.2f})"


def format_summary(summary: dict[str, Any]) -> str:
    """A few lines for the terminal: counts, the Spearman table, the 2 sigma rule."""
    u = summary["undisturbed"]
    lines = [
        f"trials: {summary['trials']} (undisturbed + {summary['trials'] - 1}), "
        f"{summary['frames']} frames, path {summary['path_length_m']:.1f} m, "
        f"{summary['seconds']:.0f} s",
        f"undisturbed: tracked {bool(u['tracked'])}, tracked_fraction "
        f"{u['tracked_fraction']:.3f}, ATE RMSE {_fmt(u['ate_rmse'])} m, RPE {_fmt(u['rpe'])} m",
        f"tracked to the end: {summary['tracked_to_end']}, odometry works (ATE < "
        f"{summary['ate_limit_m']:.3g} m, {summary['ate_limit_source']}): {summary['works']}",
        "Spearman of ATE RMSE with (successful runs):",
    ]
    for name, s in summary["spearman"].items():
        lines.append(
            f"  {name:15s} r = {_fmt(s['r'])} {_interval(s.get('ci95'))}  p = {_fmt(s['p'])}  "
            f"n = {s['n']}"
        )
    diff = summary.get("wode_vs_e_epi", {}).get("successful_runs")
    if diff:
        lines.append(
            f"  r(wode) - r(e_epi) = {_fmt(diff['r_difference'])} "
            f"{_interval(diff.get('ci95'))}  n = {diff['n']}"
        )
    by_dof = summary.get("spearman_by_dof", {})
    if by_dof:
        lines.append(
            "Spearman of ATE RMSE with |d_i|: "
            + ", ".join(f"{name} {_fmt(s['r'], '.2f')}" for name, s in by_dof.items())
        )
    rule = summary["rule"]
    lines.append(
        f"2 sigma rule on {rule['score']} (sigma {rule['sigma']:.3g}, {rule['sigma_source']}): "
        f"accuracy {_fmt(rule['accuracy'])}, precision {_fmt(rule['precision'])}"
    )
    return "\n".join(lines)


@cli.command(name="odometry")
@click.argument("pipeline", metavar="PIPELINE")
@click.option(
    "--data-root",
    type=click.Path(path_type=Path),
    default=None,
    help="Substituted for ${DATA_ROOT} in the pipeline's paths (default: $DATA_ROOT).",
)
@click.option(
    "--trials",
    type=click.IntRange(min=0),
    required=True,
    help="Random disturbances to evaluate (the undisturbed run comes on top).",
)
@click.option(
    "--d-thr",
    "d_thr",
    required=True,
    help="Disturbance threshold: one number or x,y,z,alpha,beta,gamma (metres, radians).",
)
@click.option(
    "--range",
    "range_factor",
    type=click.FloatRange(min=0, min_open=True),
    default=1.5,
    show_default=True,
    help="Disturbances are drawn uniformly in [-range d_thr, range d_thr].",
)
@click.option("--max-frames", type=click.IntRange(min=2), default=None, help="First M frames.")
@click.option(
    "--sequence", default=None, help="Sequence (drive) to use when the source has several."
)
@click.option(
    "--vocabulary",
    type=click.Path(path_type=Path),
    default=None,
    help="DBoW2 ORB text vocabulary (the official ORBvoc.txt); default: build a small one "
    "from the sequence's frames (cached next to the sequence).",
)
@click.option(
    "--checkpoint",
    type=click.Path(path_type=Path),
    default=None,
    help="CalQNet checkpoint: adds predicted_wode and its sigma for the 2 sigma rule, both "
    "converted to this run's --d-thr when the network was trained with another.",
)
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True)
@click.option(
    "--ate-limit",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="ATE RMSE (m) under which odometry still works; default 1 % of the path length.",
)
@click.option(
    "--sigma",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Sigma of the 2 sigma rule; default: the checkpoint's, else the paper's 0.130.",
)
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Disturbance seed.")
@click.option(
    "--e-epi-frames",
    type=click.IntRange(min=1),
    default=5,
    show_default=True,
    help="Evenly spaced frames whose median gives e_epi (and predicted_wode).",
)
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Output folder.")
@click.option("--json", "as_json", is_flag=True, help="Print summary.json instead.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def odometry_cmd(
    pipeline: str,
    data_root: Path | None,
    trials: int,
    d_thr: str,
    range_factor: float,
    max_frames: int | None,
    sequence: str | None,
    vocabulary: Path | None,
    checkpoint: Path | None,
    workers: int,
    ate_limit: float | None,
    sigma: float | None,
    seed: int | None,
    e_epi_frames: int,
    out: Path,
    as_json: bool,
    no_progress: bool,
) -> None:
    """Run stereo ORB-SLAM3 on PIPELINE's sequence rectified with N disturbed calibrations.

    Writes OUT/trials.csv, OUT/summary.json (Spearman of ATE with WODE and e_epi, the 2 sigma
    rule's accuracy and precision) and plots. Re-running the same command resumes.
    """
    from calq_datagen.cli.dataset import rendering_progress
    from calq_datagen.odometry.trials import evaluate_odometry, sequence_frames
    from calq_datagen.run.frames import open_frames

    threshold = _d_thr(d_thr)
    config = load_config(pipeline, data_root=data_root)
    with rendering_progress(config, enabled=not no_progress) as rendered:
        source = open_frames(config, workers=workers, progress=rendered)
    frames = sequence_frames(source.frames, sequence)
    if max_frames is not None:
        frames = frames[:max_frames]
    result = evaluate_odometry(
        frames,
        out,
        trials=trials,
        d_thr=threshold,
        range_factor=range_factor,
        seed=config.seed if seed is None else seed,
        alpha=config.alpha,
        method=config.method,
        vocabulary=vocabulary,
        checkpoint=checkpoint,
        workers=workers,
        ate_limit_m=ate_limit,
        sigma=sigma,
        e_epi_frames=e_epi_frames,
        progress=not no_progress,
    )
    if as_json:
        click.echo(json.dumps(result.summary, indent=2, sort_keys=True))
    else:
        click.echo(format_summary(result.summary))
        click.echo(f"wrote: {', '.join(str(p) for p in result.files)}")

"""calq-datagen verbs (odometry): ``odometry``.

A thin layer over :func:`calq_datagen.odometry.evaluate.evaluate_odometry`: load the pipeline's
frames, build the :class:`~calq_datagen.odometry.settings.OdometryConfig` and (with
``--checkpoint``) the predictor, call, print the summary. ORB-SLAM3 (``pyorbslam3``) is the
optional extra ``slam``; without it the verb exits 2 with one line saying so.
"""

from __future__ import annotations

import json
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from calq_common.progress import Progress, progress_bar
from calq_datagen.cli.dataset import rendering_progress
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import D_THR
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import d_thr_vector
from calq_datagen.odometry.evaluate import evaluate_odometry, sequence_frames
from calq_datagen.odometry.settings import OdometryConfig, OdometryError
from calq_datagen.odometry.vocabulary import MAX_TRAINING_FRAMES
from calq_datagen.run.config import load_config
from calq_datagen.run.frames import open_frames

if TYPE_CHECKING:
    from calq_check.check import Predictor


@dataclass(frozen=True)
class CheckpointPredictor:
    """``calq_train``'s :class:`~calq_check.check.Predictor` as the odometry's
    :class:`~calq_datagen.odometry.settings.WodePredictor`.

    It pickles as its checkpoint path: each trial's process loads the checkpoint again.
    """

    predictor: Predictor

    @classmethod
    def load(cls, checkpoint: Path) -> CheckpointPredictor:
        """OdometryError for a missing file; CheckpointError for one ``check`` cannot use."""
        from calq_check.check import Predictor  # torch is heavy: only with --checkpoint

        if not Path(checkpoint).is_file():
            raise OdometryError(f"{checkpoint}: checkpoint file not found")
        return cls(Predictor.load(checkpoint))

    def __reduce__(self) -> tuple[Any, tuple[Path]]:
        return (CheckpointPredictor.load, (self.checkpoint.resolve(),))

    @property
    def checkpoint(self) -> Path:
        return self.predictor.checkpoint

    @property
    def delta_thr(self) -> float | None:
        return self.predictor.delta_thr

    @property
    def sigma(self) -> float:
        return self.predictor.sigma

    def predict_pair(
        self, left: np.ndarray, right: np.ndarray, believed: StereoCalibration
    ) -> float:
        """WODE of a raw pair rectified with ``believed``, prepared as ``calq-train check``
        prepares it (the checkpoint's output size, alpha and method)."""
        p = self.predictor
        x_l, x_r = p.prepare(left, right, p.resolve_calibration(believed))
        return float(p.predict([x_l], [x_r])[0])


class _BarOnFirstCall:
    """A :data:`Progress` whose bar opens on its first call, so that a step that does not run
    (a cached vocabulary) draws none; the bar closes with ``stack``."""

    def __init__(self, stack: ExitStack, total: int, desc: str, unit: str, enabled: bool):
        self._open = lambda: stack.enter_context(
            progress_bar(total=total, desc=desc, unit=unit, enabled=enabled)
        )
        self._advance: Progress | None = None

    def __call__(self, n: int) -> None:
        if self._advance is None:
            self._advance = self._open()
        self._advance(n)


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
    type=D_THR,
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
    d_thr: float | tuple[float, ...],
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
    threshold = tuple(float(v) for v in d_thr_vector(d_thr))
    config = load_config(pipeline, data_root=data_root)
    odometry = OdometryConfig(
        trials=trials,
        d_thr=threshold,
        range_factor=range_factor,
        seed=config.seed if seed is None else seed,
        alpha=config.alpha,
        method=config.method,
        vocabulary=vocabulary,
        workers=workers,
        ate_limit_m=ate_limit,
        sigma=sigma,
        e_epi_frames=e_epi_frames,
    )
    with rendering_progress(config, enabled=not no_progress) as rendered:
        source = open_frames(config, workers=workers, progress=rendered)
    frames = sequence_frames(source.frames, sequence)
    if max_frames is not None:
        frames = frames[:max_frames]
    predictor = CheckpointPredictor.load(checkpoint) if checkpoint is not None else None
    show = not no_progress
    with ExitStack() as bars:
        vocabulary_bar = _BarOnFirstCall(
            bars, min(MAX_TRAINING_FRAMES, len(frames)), "vocabulary", "frame", show
        )
        trials_bar = _BarOnFirstCall(bars, trials + 1, "odometry", "trial", show)
        result = evaluate_odometry(frames, out, odometry, predictor, trials_bar, vocabulary_bar)
    if as_json:
        click.echo(json.dumps(result.summary, indent=2, sort_keys=True))
    else:
        click.echo(format_summary(result.summary))
        click.echo(f"wrote: {', '.join(str(p) for p in result.files)}")

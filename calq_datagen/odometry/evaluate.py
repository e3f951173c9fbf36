"""Odometry-coupled evaluation (method section 8): does WODE predict when stereo odometry breaks?

One *trial* rectifies every frame of a sequence with one calibration (the undisturbed one for
trial 0, a random disturbance for trials 1..N, drawn as in training: trial ``k`` from
``default_rng([seed, k])``), runs stereo ORB-SLAM3 on the full rectified images with the
rectified intrinsics and baseline of that calibration (what a rig that believes it would do),
and compares the trajectory with ground truth (evo). It also records the trial's WODE, its
``e_epi`` (median over a few frames), its harm labels ``misalignment_px`` and ``depth_error``
(method section 10, in the trials' paper geometry; recomputed for kept trials on every run,
without running ORB-SLAM3 again) and, with a predictor, the predicted WODE.

Output folder::

    OUT/
      run.json                  the settings shared by all trials (frames, calibration, ...)
      ground_truth.npz          the ground-truth poses and the frames' times
      predictor.pickle          the predictor the trials' processes load (with a checkpoint)
      trials/trial-NNNN.json    one result per trial, written atomically when it finishes
      trials/trial-NNNN.npz     per-frame tracking states and estimated poses
      trials/trial-NNNN.log     ORB-SLAM3's own output
      trials.csv                one row per trial, the undisturbed one first
      summary.json              Spearman correlations, the 2 sigma rule's accuracy, precision
      ate_vs_wode.png, ate_vs_e_epi.png, success_by_wode.png

Each trial runs in a fresh process (:mod:`.runner`). Re-running the same command resumes:
finished trials are kept, and more trials can be added with a larger ``--trials``.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.errors import ConfigError, SourceError
from calq_common.progress import Progress
from calq_datagen.geometry.disturbance import d_thr_vector
from calq_datagen.geometry.wode import wode_threshold
from calq_datagen.odometry.groundtruth import (
    euroc_mav0,
    kitti_drive,
    load_ground_truth,
)
from calq_datagen.odometry.plots import plot_trials
from calq_datagen.odometry.runner import run_trials
from calq_datagen.odometry.settings import (
    FrameRef,
    OdometryConfig,
    OdometryError,
    OdometryRun,
    OdometrySettings,
    TrialResult,
    WodePredictor,
)
from calq_datagen.odometry.slam import slam_available
from calq_datagen.odometry.store import write_atomic
from calq_datagen.odometry.summary import csv_text, summarize
from calq_datagen.odometry.trial import FullRectifier, prediction_scale, with_harm_labels
from calq_datagen.odometry.vocabulary import check_vocabulary, ensure_vocabulary
from calq_datagen.sources.base import single_calibration

CSV_NAME = "trials.csv"
SUMMARY_NAME = "summary.json"


def sequence_frames(frames: Sequence[Any], sequence: str | None) -> list[Any]:
    """The frames of one sequence (``sequence``, or the first one), in time order."""
    names = sorted({f.sequence for f in frames})
    if not names:
        raise SourceError("the source has no frames")
    name = names[0] if sequence is None else sequence
    if name not in names:
        raise SourceError(f"sequence {name!r} not found; the source has {', '.join(names)}")
    return sorted((f for f in frames if f.sequence == name), key=lambda f: f.timestamp)


def sequence_folder(frames: Sequence[Any]) -> Path:
    """The folder of a sequence (KITTI drive, EuRoC sequence, else the left image folder)."""
    first = Path(frames[0].left_path)
    drive = kitti_drive(first)
    if drive is not None:
        return drive
    mav0 = euroc_mav0(first)
    return mav0.parent if mav0 is not None else first.parent


def _frame_rate(times: np.ndarray) -> float:
    dt = np.diff(times)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else 10.0


def prepare_run(
    frames: Sequence[Any],
    out: Path,
    config: OdometryConfig,
    predictor: WodePredictor | None = None,
    progress: Progress | None = None,
) -> OdometryRun:
    """Ground truth, vocabulary and settings for the frames of one sequence.

    ``progress`` counts the frames of a vocabulary being built (none when one is given or
    cached). Raises :class:`SourceError` when the sequence has no ground truth or several
    calibrations, :class:`VocabularyError` for a file that is not a DBoW2 vocabulary.
    """
    if not frames:
        raise SourceError("no frames to evaluate")
    calib = single_calibration(frames)
    gt = load_ground_truth(frames)
    if config.vocabulary is not None:
        voc = check_vocabulary(config.vocabulary)
    else:
        full = FullRectifier.build(calib, config.alpha, 10.0)
        voc = ensure_vocabulary(
            frames,
            lambda f: full(*f.load()),
            key=f"{calib.to_json(include_source=False)} alpha={config.alpha}",
            folders=(sequence_folder(frames), out),
            progress=progress,
        )
    refs = tuple(
        FrameRef(f.frame_id, str(f.left_path), str(f.right_path), float(t))
        for f, t in zip(frames, gt.frame_times, strict=True)
    )
    settings = OdometrySettings(
        calibration=calib.to_json(include_source=False),
        d_thr=tuple(float(v) for v in d_thr_vector(config.d_thr)),
        range_factor=float(config.range_factor),
        seed=int(config.seed),
        alpha=float(config.alpha),
        method=config.method,
        frames=refs,
        vocabulary=str(Path(voc).resolve()),
        e_epi_frames=int(config.e_epi_frames),
        fps=_frame_rate(gt.frame_times),
        checkpoint=None if predictor is None else str(Path(predictor.checkpoint).resolve()),
    )
    return OdometryRun(settings, gt, predictor)


def checkpoint_sigma(run: OdometryRun, predictor: WodePredictor) -> tuple[float, str]:
    """The decision sigma stored with the checkpoint (by ``calq-train eval``), in this run's
    WODE units, and where it comes from."""
    settings = run.settings
    delta_thr, _ = wode_threshold(settings.calib, np.asarray(settings.d_thr))
    scale = prediction_scale(predictor, delta_thr)
    source = f"the checkpoint ({settings.checkpoint})"
    if scale != 1.0:
        source += f", times {scale:.4g} from its d_thr to this run's"
    return scale * float(predictor.sigma), source


@dataclass(frozen=True)
class OdometryResult:
    """A finished evaluation: the results in trial order, the summary and the written files."""

    results: tuple[TrialResult, ...]
    summary: dict[str, Any]
    files: tuple[Path, ...]
    seconds: float


def write_outputs(
    out: Path,
    results: Sequence[TrialResult],
    summary: dict[str, Any],
) -> tuple[Path, ...]:
    """``trials.csv``, ``summary.json`` and the plots."""
    csv_path = out / CSV_NAME
    write_atomic(csv_path, csv_text(results, summary["ate_limit_m"]))
    summary_path = out / SUMMARY_NAME
    write_atomic(summary_path, json.dumps(summary, indent=2, sort_keys=True, allow_nan=False))
    plots = plot_trials(results, summary["ate_limit_m"], out)
    return (csv_path, summary_path, *plots)


def evaluate_odometry(
    frames: Sequence[Any],
    out: str | Path,
    config: OdometryConfig,
    predictor: WodePredictor | None = None,
    progress: Progress | None = None,
    vocabulary_progress: Progress | None = None,
) -> OdometryResult:
    """The whole evaluation of one sequence's ``frames``: trials, then the table and summary.

    Args:
        predictor: CalQNet for ``predicted_wode`` and the rule's sigma (None: the true WODE).
        progress: counts the trials (first called with those already finished, maybe 0);
        vocabulary_progress: the frames of a vocabulary being built, if one is.

    Raises :class:`OdometryError` when ``pyorbslam3`` cannot be imported.
    """
    t0 = time.perf_counter()
    if int(config.trials) < 0:
        raise ConfigError(f"--trials: expected an integer >= 0, got {config.trials}")
    load_ground_truth(frames)  # input errors first: no ground truth,
    if config.vocabulary is not None:  # a file that is not a vocabulary,
        check_vocabulary(config.vocabulary)
    ok, why = slam_available()  # then the optional dependency
    if not ok:
        raise OdometryError(why)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = prepare_run(frames, out, config, predictor, vocabulary_progress)
    results = run_trials(run, out, int(config.trials), workers=config.workers, progress=progress)
    # the harm labels of every trial, kept ones included: functions of the calibration and d
    results = [with_harm_labels(r, run.settings) for r in results]
    sigma, sigma_source = config.sigma, None
    if sigma is not None:
        sigma_source = "--sigma"
    elif predictor is not None:
        sigma, sigma_source = checkpoint_sigma(run, predictor)
    summary = summarize(results, config.ate_limit_m, sigma, sigma_source)
    summary["seconds"] = time.perf_counter() - t0
    summary["frames"] = len(run.settings.frames)
    summary["vocabulary"] = run.settings.vocabulary
    files = write_outputs(out, results, summary)
    return OdometryResult(tuple(results), summary, files, summary["seconds"])

"""One trial, in the process that runs it: the labels, the rectified sequence through
ORB-SLAM3, and its errors against the ground truth.

The estimated poses are of the rectified left camera of the believed calibration; the rig maps
them back to its raw left camera with its believed ``R1``: ``T_world_raw = T_world_rect @
[R1 | 0]``, the camera of the ground truth.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from calq_common.images import read_image
from calq_common.pixels import to_gray
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.maps import undistort_rectify_map
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.sample import make_sample
from calq_datagen.geometry.tolerance import labels_for
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.odometry.groundtruth import GroundTruth
from calq_datagen.odometry.metrics import trajectory_errors
from calq_datagen.odometry.settings import (
    FrameRef,
    OdometryRun,
    OdometrySettings,
    TrialResult,
    WodePredictor,
    nan_to_none,
)
from calq_datagen.odometry.slam import StereoRig, run_stereo_slam
from calq_datagen.odometry.store import trial_path, write_atomic, write_result
from calq_datagen.run.plan import disturbance_for


def trial_disturbance(settings: OdometrySettings, trial: int) -> np.ndarray:
    """(6,) disturbance of ``trial``: zero for trial 0, else drawn as in training."""
    if trial == 0:
        return np.zeros(6)
    return disturbance_for(settings.seed, trial, settings.d_thr, settings.range_factor)


TRIAL_GEOMETRY = "paper"
"""The geometry of the trials: each sequence is rectified with the believed calibration
``C + d`` while its images were formed by the true rig ``C`` (:class:`FullRectifier`)."""


def with_harm_labels(result: TrialResult, settings: OdometrySettings) -> TrialResult:
    """``result`` with the harm labels of its calibration and disturbance (method section 10):
    paper geometry, the default disparities, the grid over the crop of the believed
    calibration's own rectification at the run's ``alpha`` (the trials rectify whole images;
    with ``alpha`` 0 that crop is within a pixel or two of the full image). Pure functions of
    the calibration and ``d``: recomputed for stored results without running anything."""
    labels = labels_for(
        settings.calib, np.asarray(result.disturbance), TRIAL_GEOMETRY, alpha=settings.alpha
    )
    return replace(result, misalignment_px=labels.misalignment_px, depth_error=labels.depth_error)


def _read_pair(ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
    return read_image(ref.left), read_image(ref.right)


def prediction_scale(predictor: WodePredictor, delta_thr: float) -> float:
    """The factor from a checkpoint's WODE to that of a run normalised by ``delta_thr``: WODE is
    ``delta / delta_thr``, and a network trained with another ``d_thr`` predicts in its own
    units; ``delta`` itself does not depend on ``d_thr``. 1 when the checkpoint does not store
    its ``delta_thr``."""
    if predictor.delta_thr is None:
        return 1.0
    scale = predictor.delta_thr / delta_thr
    return 1.0 if math.isclose(scale, 1.0, rel_tol=1e-9) else scale


def trial_labels(
    settings: OdometrySettings, d: np.ndarray, predictor: WodePredictor | None = None
) -> dict[str, float]:
    """WODE, ``e_epi`` (median over the evaluation frames) and the predictor's median
    prediction (NaN without one), converted to this run's ``d_thr`` (:func:`prediction_scale`).

    ``e_epi`` is measured on the full-size training-style sample (rectified with the believed
    calibration, validity crop, resized to the raw size); the predictor sees the raw pair and
    the believed calibration and prepares it as its training data was.
    """
    calib = settings.calib
    d_thr = np.asarray(settings.d_thr)
    believed = apply_disturbance(calib, d)
    e, matches, preds = [], [], []
    label = None
    spec = RectificationSpec(alpha=settings.alpha, method=settings.method)  # the raw size
    for i in settings.e_epi_indices():
        left, right = _read_pair(settings.frames[i])
        sample = make_sample(left, right, calib, d, d_thr, spec)
        label = sample.label
        ee = epipolar_error(sample.left, sample.right)
        e.append(ee.e_epi)
        matches.append(ee.matches)
        if predictor is not None:
            preds.append(predictor.predict_pair(left, right, believed))
    assert label is not None  # e_epi_indices is never empty
    finite = [v for v in e if math.isfinite(v)]
    predicted = float("nan")
    if predictor is not None and preds:  # in this run's units: the label's delta_thr
        predicted = prediction_scale(predictor, label.delta_thr) * float(np.median(preds))
    return {
        "wode": float(label.wode),
        "delta": float(label.delta),
        "e_epi": float(np.median(finite)) if finite else float("nan"),
        "e_epi_matches": float(np.median(matches)),
        "predicted_wode": predicted,
    }


@dataclass(frozen=True, eq=False)
class FullRectifier:
    """Rectifies whole raw pairs (no crop) with the calibration a rig believes.

    Attributes:
        rig: what ORB-SLAM3 is told (rectified left intrinsics ``P1``, baseline).
        T_rect_raw: (4, 4) raw left camera -> rectified left camera (the believed ``R1``).
        maps_left, maps_right: ``cv2.remap`` maps (fixed point) at the raw size.
    """

    rig: StereoRig
    T_rect_raw: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]

    @classmethod
    def build(cls, calib: StereoCalibration, alpha: float, fps: float) -> FullRectifier:
        rect = stereo_rectify(calib, alpha)
        size = calib.image_size
        ml = undistort_rectify_map(calib, "left", rect.R1, rect.P1, size, cv2.CV_16SC2)
        mr = undistort_rectify_map(calib, "right", rect.R2, rect.P2, size, cv2.CV_16SC2)
        T = np.eye(4)
        T[:3, :3] = rect.R1
        return cls(StereoRig.from_projections(rect.P1, rect.P2, size, fps), T, ml, mr)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grey rectified images (H, W) uint8 of a raw pair."""
        out = []
        for img, (m1, m2) in ((left, self.maps_left), (right, self.maps_right)):
            out.append(cv2.remap(to_gray(img), m1, m2, cv2.INTER_LINEAR))
        return out[0], out[1]


def _nearest(times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into sorted ``times`` (M,) of the sample nearest each of ``query`` (N,)."""
    if len(times) == 1:
        return np.zeros(len(query), dtype=np.int64)
    hi = np.clip(np.searchsorted(times, query), 1, len(times) - 1)
    take_lo = np.abs(times[hi - 1] - query) <= np.abs(times[hi] - query)
    return np.where(take_lo, hi - 1, hi)


def sequence_path_length(gt: GroundTruth) -> float:
    """Length (m) of the ground-truth path through the frames (the poses nearest their times)."""
    p = gt.T_world_cam[_nearest(gt.times, gt.frame_times), :3, 3]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def run_trial(run: OdometryRun, trial: int, out: Path) -> TrialResult:
    """Run one trial in this process: labels, the rectified sequence through ORB-SLAM3, errors.

    Writes ``trials/trial-NNNN.labels.json`` first (so a crash of ORB-SLAM3 keeps the labels),
    ``trial-NNNN.npz`` (states, poses) and the result ``trial-NNNN.json``, all atomically;
    ORB-SLAM3's output goes to ``trial-NNNN.log``.
    """
    settings, gt = run.settings, run.gt
    d = trial_disturbance(settings, trial)
    labels = trial_labels(settings, d, run.predictor)
    write_atomic(trial_path(out, trial, ".labels.json"), json.dumps(nan_to_none(labels)))
    rectify = FullRectifier.build(
        apply_disturbance(settings.calib, d), settings.alpha, settings.fps
    )

    def pairs() -> Iterator[tuple[np.ndarray, np.ndarray, float]]:
        for ref in settings.frames:
            left, right = rectify(*_read_pair(ref))
            yield left, right, ref.time

    work = trial_path(out, trial, ".work")
    work.mkdir(parents=True, exist_ok=True)
    slam = run_stereo_slam(
        pairs(),
        rectify.rig,
        settings.vocabulary,
        work,
        settings.orb,
        log_path=trial_path(out, trial, ".log"),
    )
    T_world_raw = slam.T_world_rect @ rectify.T_rect_raw
    T_world_raw[slam.first_lost :] = np.nan  # a new ORB-SLAM3 map lives in another frame
    times = np.asarray([f.time for f in settings.frames])
    err = trajectory_errors(times, T_world_raw, gt, settings.rpe_delta)
    buf = io.BytesIO()
    np.savez_compressed(buf, times=times, states=slam.states, T_world_cam=T_world_raw)
    write_atomic(trial_path(out, trial, ".npz"), buf.getvalue())
    result = TrialResult(
        trial=trial,
        disturbance=tuple(float(v) for v in d),
        wode=labels["wode"],
        delta=labels["delta"],
        e_epi=labels["e_epi"],
        e_epi_matches=labels["e_epi_matches"],
        predicted_wode=labels["predicted_wode"],
        tracked=slam.tracked_to_end,
        tracked_fraction=slam.tracked_fraction,
        first_lost=slam.first_lost,
        ate_rmse=err.ate_rmse,
        rpe=err.rpe,
        path_length=sequence_path_length(gt),
        status="ok",
        slam_seconds=slam.seconds,
    )
    result = with_harm_labels(result, settings)
    write_result(out, result, settings.key())
    for p in work.iterdir():
        p.unlink()
    work.rmdir()
    return result


def crashed_result(run: OdometryRun, trial: int, out: Path, status: str) -> TrialResult:
    """The result of a trial whose ORB-SLAM3 process died: a failed run, labels kept."""
    settings = run.settings
    try:
        labels = json.loads(trial_path(out, trial, ".labels.json").read_text())
    except (OSError, ValueError):
        labels = trial_labels(settings, trial_disturbance(settings, trial), run.predictor)
    labels = {k: (float("nan") if v is None else float(v)) for k, v in labels.items()}
    result = TrialResult(
        trial=trial,
        disturbance=tuple(float(v) for v in trial_disturbance(settings, trial)),
        wode=labels["wode"],
        delta=labels["delta"],
        e_epi=labels["e_epi"],
        e_epi_matches=labels["e_epi_matches"],
        predicted_wode=labels["predicted_wode"],
        tracked=False,
        tracked_fraction=0.0,
        first_lost=0,
        ate_rmse=float("nan"),
        rpe=float("nan"),
        path_length=sequence_path_length(run.gt),
        status=status,
        slam_seconds=float("nan"),
    )
    return with_harm_labels(result, settings)

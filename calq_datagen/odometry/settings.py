"""What an odometry evaluation is told and what its trials share and return (pure records).

- :class:`OdometryConfig`: the options of one evaluation, built once by the command line.
- :class:`WodePredictor`: what the trials need of CalQNet; the caller builds it from a
  checkpoint, so this package imports nothing from ``calq_train``.
- :class:`OdometrySettings`: everything every trial shares (``run.json``); its key identifies
  a run for resuming. :class:`OdometryRun`: the settings with the ground truth and predictor.
- :class:`TrialResult`: the outcome of one trial (``trials/trial-NNNN.json``).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from calq_common.errors import CalqError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.odometry.groundtruth import GroundTruth
from calq_datagen.odometry.slam import OrbParams

RESULT_VERSION = 1
DEFAULT_E_EPI_FRAMES = 5


class OdometryError(CalqError):
    """The odometry evaluation cannot run (no SLAM, a failed trial, a foreign output folder)."""


@dataclass(frozen=True)
class OdometryConfig:
    """The options of one evaluation (``calq-datagen odometry``).

    Attributes:
        trials: disturbed trials (the undisturbed trial 0 comes on top).
        d_thr: (6,) disturbance threshold, metres / radians; range_factor: disturbances are
            drawn in ``±range_factor d_thr``; seed: the disturbance seed.
        alpha, method: the rectification free scaling and ``rectify_pair``'s method.
        vocabulary: a DBoW2 ORB text vocabulary (None: build a small one from the frames).
        workers: trials at once, each in its own process.
        ate_limit_m: ATE RMSE (m) under which odometry works (None: 1 % of the path length).
        sigma: the 2 sigma rule's sigma (None: the predictor's, else the paper's).
        e_epi_frames: evenly spaced frames whose median gives ``e_epi`` and the prediction.
    """

    trials: int
    d_thr: tuple[float, ...]
    range_factor: float = 1.5
    seed: int = 0
    alpha: float = 0.0
    method: str = "fast"
    vocabulary: Path | None = None
    workers: int = 1
    ate_limit_m: float | None = None
    sigma: float | None = None
    e_epi_frames: int = DEFAULT_E_EPI_FRAMES


class WodePredictor(Protocol):
    """CalQNet as the trials use it: built by the caller from a checkpoint.

    It must pickle (each trial's process unpickles it from ``predictor.pickle``), cheaply:
    for example as the checkpoint path it loads again.
    """

    @property
    def checkpoint(self) -> Path:
        """The checkpoint it was loaded from (recorded in the settings)."""
        ...

    @property
    def delta_thr(self) -> float | None:
        """The WODE normalisation ``delta_thr`` of its training data, radians (None: unknown)."""
        ...

    @property
    def sigma(self) -> float:
        """Its decision sigma, in its own WODE units."""
        ...

    def predict_pair(
        self, left: np.ndarray, right: np.ndarray, believed: StereoCalibration
    ) -> float:
        """WODE of a raw pair (H, W[, C]) uint8 rectified with the ``believed`` calibration
        as its training data was (its own output size, alpha and method)."""
        ...


@dataclass(frozen=True)
class FrameRef:
    """A frame as the trials need it: paths and its time on the ground truth's clock (s)."""

    frame_id: str
    left: str
    right: str
    time: float


@dataclass(frozen=True)
class OdometrySettings:
    """Everything every trial shares; its :meth:`key` identifies a run for resuming.

    Attributes:
        calibration: JSON of the true calibration.
        d_thr: (6,) threshold, metres / radians; range_factor: disturbances in ``±f d_thr``.
        seed: disturbance seed; alpha: rectification free scaling.
        method: ``rectify_pair``'s method for the ``e_epi`` samples.
        frames: the sequence, in time order.
        vocabulary: the DBoW2 vocabulary ORB-SLAM3 loads.
        e_epi_frames: how many evenly spaced frames give ``e_epi`` (and the prediction).
        rpe_delta: frame distance of the RPE; fps: frame rate told to ORB-SLAM3.
        checkpoint: the CalQNet checkpoint behind ``predicted_wode`` (None: none).
        orb: ORB-SLAM3's extractor settings.
    """

    calibration: str
    d_thr: tuple[float, ...]
    range_factor: float
    seed: int
    alpha: float
    method: str
    frames: tuple[FrameRef, ...]
    vocabulary: str
    e_epi_frames: int = DEFAULT_E_EPI_FRAMES
    rpe_delta: int = 10
    fps: float = 10.0
    checkpoint: str | None = None
    orb: OrbParams = field(default_factory=OrbParams)

    @property
    def calib(self) -> StereoCalibration:
        return StereoCalibration.from_json(self.calibration)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OdometrySettings:
        d = dict(d)
        d["d_thr"] = tuple(d["d_thr"])
        d["frames"] = tuple(FrameRef(**f) for f in d["frames"])
        d["orb"] = OrbParams(**d["orb"])
        return cls(**d)

    def key(self) -> str:
        """SHA-256 of the canonical JSON (with the calq version): same key, same trials."""
        text = json.dumps({"v": RESULT_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def e_epi_indices(self) -> np.ndarray:
        """Indices of the evenly spaced frames that give ``e_epi`` and the prediction."""
        n = len(self.frames)
        k = max(1, min(int(self.e_epi_frames), n))
        return np.unique(np.linspace(0, n - 1, k).round().astype(int))


@dataclass(frozen=True)
class OdometryRun:
    """What every trial of a run needs: the settings, the ground truth of their frames and,
    when the settings name a checkpoint, its predictor."""

    settings: OdometrySettings
    gt: GroundTruth
    predictor: WodePredictor | None = None


def nan_to_none(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with its NaN floats as None (JSON null)."""
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


@dataclass(frozen=True)
class TrialResult:
    """The outcome of one trial.

    Attributes:
        trial: index (0: undisturbed); disturbance: (6,) metres / radians.
        wode, delta: the trial's label and its un-normalised WODE (radians).
        e_epi: median ``e_epi`` over the evaluation frames, pixels (NaN: matching failed);
        e_epi_matches: median SIFT match count behind it.
        predicted_wode: CalQNet's median prediction over the same frames (NaN: no checkpoint).
        tracked: ORB-SLAM3 tracked from the first to the last frame without losing track.
        tracked_fraction: fraction of frames in state OK.
        first_lost: index of the first lost frame (number of frames if none).
        ate_rmse, rpe: metres, over the poses before the first loss (NaN: too few poses).
        path_length: metres, of the ground truth over the whole sequence.
        status: ``"ok"``, or ``"crashed"`` / ``"timeout"`` when ORB-SLAM3's process died.
        slam_seconds: wall time of the ORB-SLAM3 run.
        misalignment_px, depth_error: the harm labels of the trial's calibration and
            disturbance (method section 10; pixels, fraction), in the trials' own geometry
            (paper: rectified with the believed calibration); NaN in results written before
            they existed (the evaluation recomputes them).
    """

    trial: int
    disturbance: tuple[float, ...]
    wode: float
    delta: float
    e_epi: float
    e_epi_matches: float
    predicted_wode: float
    tracked: bool
    tracked_fraction: float
    first_lost: int
    ate_rmse: float
    rpe: float
    path_length: float
    status: str
    slam_seconds: float
    misalignment_px: float = math.nan
    depth_error: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["disturbance"] = list(self.disturbance)
        return nan_to_none(d)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrialResult:
        names = {f.name for f in fields(cls)}
        values: dict[str, Any] = {
            k: (float("nan") if v is None else v) for k, v in d.items() if k in names
        }
        values["disturbance"] = tuple(float(v) for v in d["disturbance"])
        values["tracked"] = bool(d["tracked"])
        return cls(**values)

    def works(self, ate_limit_m: float) -> bool:
        """Odometry still works: tracked to the end with ATE RMSE under the limit."""
        return bool(self.tracked and math.isfinite(self.ate_rmse) and self.ate_rmse < ate_limit_m)

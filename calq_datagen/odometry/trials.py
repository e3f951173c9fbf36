"""Odometry-coupled evaluation (method section 8): does WODE predict when stereo odometry breaks?

One *trial* rectifies every frame of a sequence with one calibration (the undisturbed one for
trial 0, a random disturbance for trials 1..N, drawn as in training: trial ``k`` from
``default_rng([seed, k])``), runs stereo ORB-SLAM3 on the full rectified images with the
rectified intrinsics and baseline of that calibration (what a rig that believes it would do),
and compares the trajectory with ground truth (evo). It also records the trial's WODE, its
``e_epi`` (median over a few frames) and, with a CalQNet checkpoint, the predicted WODE.

The estimated poses are of the rectified left camera of the believed calibration; the rig maps
them back to its raw left camera with its believed ``R1``: ``T_world_raw = T_world_rect @
[R1 | 0]``, the camera of the ground truth.

Output folder::

    OUT/
      run.json                  the settings shared by all trials (frames, calibration, ...)
      ground_truth.npz          the ground-truth poses and the frames' times
      trials/trial-NNNN.json    one result per trial, written atomically when it finishes
      trials/trial-NNNN.npz     per-frame tracking states and estimated poses
      trials/trial-NNNN.log     ORB-SLAM3's own output
      trials.csv                one row per trial, the undisturbed one first
      summary.json              Spearman correlations, the 2 sigma rule's accuracy, precision
      ate_vs_wode.png, ate_vs_e_epi.png, success_by_wode.png

Each trial runs in a fresh process (``python -m calq_datagen.odometry.worker``), scheduled by
joblib: one ORB-SLAM3 per process, its output in the trial's log, and a crash (ORB-SLAM3 can
abort on a badly disturbed calibration) recorded as a failed run instead of ending the whole
evaluation. Re-running the same command resumes: finished trials are kept, and more trials
can be added with a larger ``--trials``.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import signal
import subprocess
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_write_bytes
from calq_common.errors import CalqError, ConfigError, SourceError
from calq_datagen import __version__
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.disturbance import DOF_NAMES
from calq_datagen.odometry.groundtruth import GroundTruth, load_ground_truth
from calq_datagen.odometry.slam import OrbParams, StereoRig
from calq_datagen.odometry.vocabulary import check_vocabulary

RESULT_VERSION = 1
RUN_FILE = "run.json"
GT_FILE = "ground_truth.npz"
TRIALS_DIR = "trials"
CSV_NAME = "trials.csv"
SUMMARY_NAME = "summary.json"
DEFAULT_E_EPI_FRAMES = 5
DEFAULT_ATE_LIMIT_FRACTION = 0.01
PAPER_SIGMA_KITTI = 0.130
"""Standard deviation of CalQNet's WODE error on new KITTI scenes reported by the paper."""
_WORKER = "calq_datagen.odometry.worker"
_CRASH_RETRIES = 1
_STOPPED = (-signal.SIGINT, -signal.SIGTERM, -signal.SIGKILL, 128 + signal.SIGINT)


class OdometryError(CalqError):
    """The odometry evaluation cannot run (no SLAM, a failed trial, a foreign output folder)."""


# -- settings ---------------------------------------------------------------------------------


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
        checkpoint: a CalQNet checkpoint for ``predicted_wode`` (None: none).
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


def trial_disturbance(settings: OdometrySettings, trial: int) -> np.ndarray:
    """(6,) disturbance of ``trial``: zero for trial 0, else drawn as in training."""
    if trial == 0:
        return np.zeros(6)
    from calq_datagen.run.generate import disturbance_for

    return disturbance_for(settings.seed, trial, settings.d_thr, settings.range_factor)


# -- results ----------------------------------------------------------------------------------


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

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["disturbance"] = list(self.disturbance)
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrialResult:
        names = {f.name for f in fields(cls)}
        values = {k: (float("nan") if v is None else v) for k, v in d.items() if k in names}
        values["disturbance"] = tuple(float(v) for v in d["disturbance"])
        values["tracked"] = bool(d["tracked"])
        return cls(**values)

    def works(self, ate_limit_m: float) -> bool:
        """Odometry still works: tracked to the end with ATE RMSE under the limit."""
        return bool(self.tracked and math.isfinite(self.ate_rmse) and self.ate_rmse < ate_limit_m)


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically; an OS error becomes an :class:`OdometryError`."""
    try:
        atomic_write_bytes(path, data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:
        raise OdometryError(f"{path}: cannot write ({exc.strerror})") from exc


def trial_path(out: Path, trial: int, suffix: str) -> Path:
    return Path(out) / TRIALS_DIR / f"trial-{trial:04d}{suffix}"


# -- one trial (runs in the worker process) -------------------------------------------------


def _read_pair(ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
    from calq_common.images import read_image

    return read_image(ref.left), read_image(ref.right)


def load_predictor(checkpoint: str | Path):
    """CalQNet's :class:`calq_train.check.Predictor` (imported lazily: torch is heavy)."""
    try:
        from calq_train.check import Predictor
    except ImportError as exc:
        raise OdometryError(f"--checkpoint needs calq_train ({exc})") from exc
    return Predictor.load(checkpoint)


def prediction_scale(predictor: Any, delta_thr: float) -> float:
    """The factor from a checkpoint's WODE to that of a run normalised by ``delta_thr``: WODE is
    ``delta / delta_thr``, and a network trained with another ``d_thr`` predicts in its own
    units; ``delta`` itself does not depend on ``d_thr``. 1 when the checkpoint does not store
    its ``delta_thr``."""
    if predictor.delta_thr is None:
        return 1.0
    scale = predictor.delta_thr / delta_thr
    return 1.0 if math.isclose(scale, 1.0, rel_tol=1e-9) else scale


def trial_labels(settings: OdometrySettings, d: np.ndarray) -> dict[str, float]:
    """WODE, ``e_epi`` (median over the evaluation frames) and CalQNet's median prediction,
    converted to this run's ``d_thr`` (:func:`prediction_scale`).

    ``e_epi`` is measured on the full-size training-style sample (rectified with the believed
    calibration, validity crop, resized to the raw size); CalQNet sees the pair prepared as in
    ``calq-train check`` (its checkpoint's output size, alpha and method).
    """
    from calq_datagen.geometry.disturbance import apply_disturbance
    from calq_datagen.geometry.epipolar import epipolar_error
    from calq_datagen.geometry.rectify import RectificationSpec
    from calq_datagen.geometry.sample import make_sample

    calib = settings.calib
    d_thr = np.asarray(settings.d_thr)
    predictor = load_predictor(settings.checkpoint) if settings.checkpoint else None
    believed = apply_disturbance(calib, d)
    e, matches, preds = [], [], []
    label = None
    for i in settings.e_epi_indices():
        left, right = _read_pair(settings.frames[i])
        spec = RectificationSpec(alpha=settings.alpha, method=settings.method)
        sample = make_sample(left, right, calib, d, d_thr, spec)
        label = sample.label
        ee = epipolar_error(sample.left, sample.right)
        e.append(ee.e_epi)
        matches.append(ee.matches)
        if predictor is not None:
            x_l, x_r = predictor.prepare(left, right, predictor.resolve_calibration(believed))
            preds.append(float(predictor.predict([x_l], [x_r])[0]))
    finite = [v for v in e if math.isfinite(v)]
    predicted = float("nan")
    if preds:  # in this run's units: the label's delta_thr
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
        import cv2

        from calq_datagen.geometry.maps import undistort_rectify_map
        from calq_datagen.geometry.transforms import stereo_rectify

        rect = stereo_rectify(calib, alpha)
        size = calib.image_size
        ml = undistort_rectify_map(calib, "left", rect.R1, rect.P1, size, cv2.CV_16SC2)
        mr = undistort_rectify_map(calib, "right", rect.R2, rect.P2, size, cv2.CV_16SC2)
        T = np.eye(4)
        T[:3, :3] = rect.R1
        return cls(StereoRig.from_projections(rect.P1, rect.P2, size, fps), T, ml, mr)

    def __call__(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grey rectified images (H, W) uint8 of a raw pair."""
        import cv2

        from calq_common.pixels import to_gray

        out = []
        for img, (m1, m2) in ((left, self.maps_left), (right, self.maps_right)):
            out.append(cv2.remap(to_gray(img), m1, m2, cv2.INTER_LINEAR))
        return out[0], out[1]


def run_trial(settings: OdometrySettings, gt: GroundTruth, trial: int, out: Path) -> TrialResult:
    """Run one trial in this process: labels, the rectified sequence through ORB-SLAM3, errors.

    Writes ``trials/trial-NNNN.labels.json`` first (so a crash of ORB-SLAM3 keeps the labels),
    ``trial-NNNN.npz`` (states, poses) and the result ``trial-NNNN.json``, all atomically;
    ORB-SLAM3's output goes to ``trial-NNNN.log``.
    """
    from calq_datagen.geometry.disturbance import apply_disturbance
    from calq_datagen.odometry.metrics import trajectory_errors
    from calq_datagen.odometry.slam import run_stereo_slam

    d = trial_disturbance(settings, trial)
    labels = trial_labels(settings, d)
    write_atomic(trial_path(out, trial, ".labels.json"), json.dumps(_nan_none(labels)))
    believed = apply_disturbance(settings.calib, d)
    rectify = FullRectifier.build(believed, settings.alpha, settings.fps)

    def pairs():
        for ref in settings.frames:
            left, right = rectify(*_read_pair(ref))
            yield left, right, ref.time

    work = trial_path(out, trial, ".work")
    work.mkdir(parents=True, exist_ok=True)
    run = run_stereo_slam(
        pairs(),
        rectify.rig,
        settings.vocabulary,
        work,
        settings.orb,
        log_path=trial_path(out, trial, ".log"),
    )
    T_world_raw = run.T_world_rect @ rectify.T_rect_raw
    T_world_raw[run.first_lost :] = np.nan  # a new ORB-SLAM3 map lives in another frame
    times = np.asarray([f.time for f in settings.frames])
    err = trajectory_errors(times, T_world_raw, gt, settings.rpe_delta)
    buf = io.BytesIO()
    np.savez_compressed(buf, times=times, states=run.states, T_world_cam=T_world_raw)
    write_atomic(trial_path(out, trial, ".npz"), buf.getvalue())
    result = TrialResult(
        trial=trial,
        disturbance=tuple(float(v) for v in d),
        wode=labels["wode"],
        delta=labels["delta"],
        e_epi=labels["e_epi"],
        e_epi_matches=labels["e_epi_matches"],
        predicted_wode=labels["predicted_wode"],
        tracked=run.tracked_to_end,
        tracked_fraction=run.tracked_fraction,
        first_lost=run.first_lost,
        ate_rmse=err.ate_rmse,
        rpe=err.rpe,
        path_length=sequence_path_length(gt),
        status="ok",
        slam_seconds=run.seconds,
    )
    write_result(out, result, settings.key())
    for p in work.iterdir():
        p.unlink()
    work.rmdir()
    return result


def _nan_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in d.items()}


def write_result(out: Path, result: TrialResult, key: str) -> None:
    record = {"settings_key": key, "calq_version": __version__, **result.to_dict()}
    write_atomic(trial_path(out, result.trial, ".json"), json.dumps(record, indent=1))


def read_result(out: Path, trial: int, key: str) -> TrialResult | None:
    """The finished result of ``trial`` for settings ``key``, or None (missing, stale, bad)."""
    p = trial_path(out, trial, ".json")
    try:
        record = json.loads(p.read_text())
        if record.get("settings_key") != key:
            return None
        return TrialResult.from_dict(record)
    except (OSError, ValueError, KeyError, TypeError):
        return None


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


# -- the parallel run -------------------------------------------------------------------------


def _worker_env() -> dict[str, str]:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def _crashed(out: Path, trial: int, settings: OdometrySettings, gt: GroundTruth, status: str):
    """The result of a trial whose ORB-SLAM3 process died: a failed run, labels kept."""
    try:
        labels = json.loads(trial_path(out, trial, ".labels.json").read_text())
    except (OSError, ValueError):
        labels = trial_labels(settings, trial_disturbance(settings, trial))
    labels = {k: (float("nan") if v is None else float(v)) for k, v in labels.items()}
    return TrialResult(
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
        path_length=sequence_path_length(gt),
        status=status,
        slam_seconds=float("nan"),
    )


def _run_in_process(
    out: Path, trial: int, settings: OdometrySettings, gt: GroundTruth, timeout_s: float
) -> TrialResult:
    """Run ``trial`` in a fresh Python process; a dead ORB-SLAM3 becomes a failed run.

    A process that dies by a fault (segmentation fault, abort, ORB-SLAM3's own ``exit``) is
    tried once more (ORB-SLAM3 is multi-threaded and not deterministic), then recorded as
    ``"crashed"``; one past the time limit as ``"timeout"``. A process stopped from outside
    (SIGINT, SIGTERM, SIGKILL) is not recorded, so a resumed run tries it again.
    """
    key = settings.key()
    log = trial_path(out, trial, ".log")
    err_file = trial_path(out, trial, ".error.json")
    status = "crashed"
    for _ in range(1 + _CRASH_RETRIES):
        err_file.unlink(missing_ok=True)
        with open(log, "ab") as f:
            try:
                rc = subprocess.run(
                    [sys.executable, "-m", _WORKER, str(out), str(trial)],
                    stdout=f,
                    stderr=subprocess.STDOUT,
                    env=_worker_env(),
                    timeout=timeout_s,
                    check=False,
                ).returncode
            except subprocess.TimeoutExpired:
                rc, status = None, "timeout"
        result = read_result(out, trial, key)
        if result is not None:
            return result
        if err_file.is_file():
            message = json.loads(err_file.read_text()).get("message", "unknown error")
            raise OdometryError(f"trial {trial}: {message} (log: {log})")
        if rc in _STOPPED:
            raise OdometryError(f"trial {trial}: stopped (exit status {rc}); re-run to resume")
        if status == "timeout":
            break
    result = _crashed(out, trial, settings, gt, status)
    write_result(out, result, key)
    return result


def _check_run_folder(out: Path, settings: OdometrySettings) -> None:
    run_file = out / RUN_FILE
    if run_file.is_file():
        try:
            old = json.loads(run_file.read_text()).get("settings_key")
        except ValueError:
            old = None
        if old != settings.key():
            raise OdometryError(
                f"{out}: holds an odometry run with other settings ({RUN_FILE}); "
                "use another --out or remove that folder"
            )


def run_trials(
    settings: OdometrySettings,
    gt: GroundTruth,
    out: str | Path,
    trials: int,
    workers: int = 1,
    progress: bool = True,
    timeout_s: float | None = None,
) -> list[TrialResult]:
    """Run (or resume) trials ``0..trials`` of ``settings`` in ``out``, in parallel processes.

    Args:
        settings: the shared settings; gt: the ground truth of its frames.
        out: the run folder (created).
        trials: number of disturbed trials (trial 0, undisturbed, always runs as well).
        workers: trials at once, each in its own process with its own ORB-SLAM3.
        timeout_s: wall limit of one trial (default: 120 s + 5 s per frame).

    Returns the results of trials ``0..trials`` in order.
    """
    from joblib import Parallel, delayed
    from tqdm import tqdm

    out = Path(out)
    (out / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    _check_run_folder(out, settings)
    key = settings.key()
    record = {"settings_key": key, "calq_version": __version__, "settings": settings.to_dict()}
    write_atomic(out / RUN_FILE, json.dumps(record, indent=1))
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        times=gt.times,
        T_world_cam=gt.T_world_cam,
        frame_times=gt.frame_times,
        kind=np.asarray(gt.kind),
        path=np.asarray(str(gt.path)),
        max_diff=np.asarray(gt.max_diff),
    )
    write_atomic(out / GT_FILE, buf.getvalue())
    limit = timeout_s if timeout_s is not None else 120.0 + 5.0 * len(settings.frames)
    done = {t: r for t in range(trials + 1) if (r := read_result(out, t, key)) is not None}
    pending = [t for t in range(trials + 1) if t not in done]
    bar = tqdm(
        total=trials + 1,
        initial=len(done),
        unit="trial",
        desc="odometry",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    with bar:
        if pending:
            jobs = (delayed(_run_in_process)(out, t, settings, gt, limit) for t in pending)
            parallel = Parallel(
                n_jobs=min(int(workers), len(pending)),
                backend="threading",
                return_as="generator_unordered",
            )
            for r in parallel(jobs):
                done[r.trial] = r
                bar.set_postfix(tracked=sum(v.tracked for v in done.values()))
                bar.update(1)
    return [done[t] for t in range(trials + 1)]


def load_run(out: str | Path) -> tuple[OdometrySettings, GroundTruth]:
    """The settings and ground truth a run folder was started with (for the worker)."""
    out = Path(out)
    settings = OdometrySettings.from_dict(json.loads((out / RUN_FILE).read_text())["settings"])
    with np.load(out / GT_FILE) as z:
        gt = GroundTruth(
            times=z["times"],
            T_world_cam=z["T_world_cam"],
            frame_times=z["frame_times"],
            kind=str(z["kind"]),
            path=Path(str(z["path"])),
            max_diff=float(z["max_diff"]),
        )
    return settings, gt


# -- from a pipeline to a run ----------------------------------------------------------------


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
    from calq_datagen.odometry.groundtruth import _euroc_mav0, _kitti_drive

    first = Path(frames[0].left_path)
    drive = _kitti_drive(first)
    if drive is not None:
        return drive
    mav0 = _euroc_mav0(first)
    return mav0.parent if mav0 is not None else first.parent


def _frame_rate(times: np.ndarray) -> float:
    dt = np.diff(times)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else 10.0


def prepare_settings(
    frames: Sequence[Any],
    *,
    d_thr: float | Sequence[float],
    range_factor: float,
    seed: int,
    alpha: float,
    method: str,
    out: Path,
    vocabulary: str | Path | None = None,
    checkpoint: str | Path | None = None,
    e_epi_frames: int = DEFAULT_E_EPI_FRAMES,
    progress: bool = True,
) -> tuple[OdometrySettings, GroundTruth]:
    """Ground truth, vocabulary and settings for the frames of one sequence.

    Raises :class:`SourceError` when the sequence has no ground truth or several calibrations,
    :class:`VocabularyError` for a file that is not a DBoW2 vocabulary.
    """
    from calq_datagen.geometry.disturbance import d_thr_vector
    from calq_datagen.odometry.vocabulary import ensure_vocabulary
    from calq_datagen.sources.base import single_calibration

    if not frames:
        raise SourceError("no frames to evaluate")
    calib = single_calibration(frames)
    gt = load_ground_truth(frames)
    if checkpoint is not None:
        if not Path(checkpoint).is_file():
            raise OdometryError(f"{checkpoint}: checkpoint file not found")
        load_predictor(checkpoint)  # a file that is not a usable checkpoint fails here, once
    if vocabulary is not None:
        voc = check_vocabulary(vocabulary)
    else:
        full = FullRectifier.build(calib, alpha, 10.0)
        voc = ensure_vocabulary(
            frames,
            lambda f: full(*f.load()),
            key=f"{calib.to_json(include_source=False)} alpha={alpha}",
            folders=(sequence_folder(frames), out),
            progress=progress,
        )
    refs = tuple(
        FrameRef(f.frame_id, str(f.left_path), str(f.right_path), float(t))
        for f, t in zip(frames, gt.frame_times, strict=True)
    )
    settings = OdometrySettings(
        calibration=calib.to_json(include_source=False),
        d_thr=tuple(float(v) for v in d_thr_vector(d_thr)),
        range_factor=float(range_factor),
        seed=int(seed),
        alpha=float(alpha),
        method=method,
        frames=refs,
        vocabulary=str(Path(voc).resolve()),
        e_epi_frames=int(e_epi_frames),
        fps=_frame_rate(gt.frame_times),
        checkpoint=None if checkpoint is None else str(Path(checkpoint).resolve()),
    )
    return settings, gt


# -- summary ----------------------------------------------------------------------------------


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_MIN_N = 8  # below this, most resamples are degenerate: no interval


def _rank_corr(*arrays: np.ndarray, axis: int = -1) -> np.ndarray:
    """Spearman's r of each array with the last one along ``axis`` (vectorised for the
    bootstrap); with three arrays, the difference r(a, c) - r(b, c). NaN where undefined."""
    from scipy.stats import rankdata

    ranks = [rankdata(a, axis=axis) for a in arrays]
    ranks = [r - r.mean(axis=axis, keepdims=True) for r in ranks]
    target = ranks[-1]

    def corr(r: np.ndarray) -> np.ndarray:
        den = np.sqrt((r * r).sum(axis=axis) * (target * target).sum(axis=axis))
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(den > 0, (r * target).sum(axis=axis) / den, np.nan)

    values = [corr(r) for r in ranks[:-1]]
    return values[0] if len(values) == 1 else values[0] - values[1]


def bootstrap_interval(*arrays: np.ndarray, seed: int = 0) -> list[float] | None:
    """95 % percentile bootstrap interval (``scipy.stats.bootstrap``, the rows resampled as
    pairs) of Spearman's r of the first array with the last, or, given three arrays, of the
    difference ``r(a, c) - r(b, c)``; None below ``BOOTSTRAP_MIN_N`` rows. Resamples on which r
    is undefined (a constant column) are left out. Seeded, so a summary is reproducible."""
    from scipy.stats import DegenerateDataWarning, bootstrap

    if len(arrays[0]) < BOOTSTRAP_MIN_N:
        return None
    with warnings.catch_warnings():
        # scipy's own interval is NaN when some resamples are degenerate; the percentiles
        # below leave those out instead
        warnings.simplefilter("ignore", DegenerateDataWarning)
        res = bootstrap(
            arrays,
            _rank_corr,
            paired=True,
            vectorized=True,
            n_resamples=BOOTSTRAP_RESAMPLES,
            method="percentile",
            rng=np.random.default_rng(seed),
        )
    dist = res.bootstrap_distribution
    dist = dist[np.isfinite(dist)]
    if dist.size < BOOTSTRAP_RESAMPLES // 2:
        return None
    lo, hi = np.percentile(dist, [2.5, 97.5])
    return [float(lo), float(hi)]


def _spearman(x: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """Spearman's r, its p-value (``scipy.stats.spearmanr``), n and a 95 % bootstrap interval
    of r over the rows where both are defined (``y`` may hold +inf: a failed run ranked worst)."""
    from scipy.stats import spearmanr

    keep = np.isfinite(x) & ~np.isnan(y)
    n = int(keep.sum())
    if n < 3 or np.ptp(x[keep]) == 0 or np.ptp(y[keep]) == 0:
        return {"r": None, "p": None, "n": n, "ci95": None}
    res = spearmanr(x[keep], y[keep])
    ci = bootstrap_interval(x[keep], y[keep])
    return {"r": float(res.statistic), "p": float(res.pvalue), "n": n, "ci95": ci}


def _compare(a: np.ndarray, b: np.ndarray, y: np.ndarray) -> dict[str, Any]:
    """How much better ``a`` ranks ``y`` than ``b`` does: r(a, y) - r(b, y) over the rows where
    all three are defined, with its paired 95 % bootstrap interval (0 outside it: a real
    difference at that level)."""
    keep = np.isfinite(a) & np.isfinite(b) & ~np.isnan(y)
    n = int(keep.sum())
    if n < 3:
        return {"r_difference": None, "n": n, "ci95": None}
    diff = float(_rank_corr(a[keep], b[keep], y[keep]))
    ci = bootstrap_interval(a[keep], b[keep], y[keep])
    return {"r_difference": None if math.isnan(diff) else diff, "n": n, "ci95": ci}


def ate_limit_for(results: Sequence[TrialResult], ate_limit_m: float | None) -> tuple[float, str]:
    """The ATE limit (m) of "odometry still works" and where it comes from."""
    if ate_limit_m is not None:
        if not ate_limit_m > 0:
            raise ConfigError(
                f"--ate-limit: expected a positive number of metres, got {ate_limit_m}"
            )
        return float(ate_limit_m), "--ate-limit"
    length = results[0].path_length
    return DEFAULT_ATE_LIMIT_FRACTION * length, f"1 % of the path length ({length:.1f} m)"


def summarize(
    results: Sequence[TrialResult],
    ate_limit_m: float | None = None,
    sigma: float | None = None,
    sigma_source: str | None = None,
) -> dict[str, Any]:
    """Spearman correlations and the 2 sigma rule over the trials (method section 8).

    - ``spearman``: rank correlation (r, p, n) of ATE RMSE with WODE, ``e_epi`` and (when
      present) the predicted WODE, over the successful runs (tracked to the end, finite ATE);
      ``spearman_all_runs`` ranks the failed runs above every ATE; each has a 95 % bootstrap
      interval of r (``ci95``); ``wode_vs_e_epi`` is r(WODE) - r(e_epi) on the same runs,
      with its paired bootstrap interval; ``spearman_by_dof``
      relates ATE to each degree of freedom's disturbance size ``|d_i|`` (successful runs),
      which shows the DoF the odometry is most sensitive to, for choosing a per-DoF ``d_thr``
      (``spearman_by_dof_all_runs``: the same with a failed run ranked worst, which shows the
      DoF that breaks tracking).
    - ``rule``: "calibration still valid" when the score (the predicted WODE with a checkpoint,
      else the true WODE) is within ``2 sigma`` of zero, against "odometry still works"
      (tracked to the end with ATE RMSE under the limit); accuracy and precision (of "valid").
    """
    ate_limit, limit_source = ate_limit_for(results, ate_limit_m)
    ate = np.array([r.ate_rmse for r in results])
    tracked = np.array([r.tracked for r in results])
    ok = tracked & np.isfinite(ate)
    ate_all = np.where(ok, ate, np.inf)
    metrics = {
        "wode": np.array([r.wode for r in results]),
        "e_epi": np.array([r.e_epi for r in results]),
    }
    predicted = np.array([r.predicted_wode for r in results])
    has_pred = bool(np.isfinite(predicted).any())
    if has_pred:
        metrics["predicted_wode"] = predicted
    spearman = {name: _spearman(v[ok], ate[ok]) for name, v in metrics.items()}
    spearman_all = {name: _spearman(v, ate_all) for name, v in metrics.items()}
    compare = {
        "successful_runs": _compare(metrics["wode"][ok], metrics["e_epi"][ok], ate[ok]),
        "all_runs": _compare(metrics["wode"], metrics["e_epi"], ate_all),
    }
    # which degree of freedom the odometry is sensitive to: the diagnostic for choosing a
    # per-DoF d_thr (the threshold of each DoF is where odometry stops working)
    size = np.abs(np.array([r.disturbance for r in results], dtype=np.float64).reshape(-1, 6))
    by_dof = {name: _spearman(size[ok, i], ate[ok]) for i, name in enumerate(DOF_NAMES)}
    by_dof_all = {name: _spearman(size[:, i], ate_all) for i, name in enumerate(DOF_NAMES)}
    works = np.array([r.works(ate_limit) for r in results])
    if sigma is None:
        sigma, sigma_source = PAPER_SIGMA_KITTI, "the paper's KITTI new-scene value (method §8)"
    score_name = "predicted_wode" if has_pred else "wode"
    score = predicted if has_pred else metrics["wode"]
    valid = np.abs(score) <= 2.0 * sigma
    tp = int(np.sum(valid & works))
    fp = int(np.sum(valid & ~works))
    tn = int(np.sum(~valid & ~works))
    fn = int(np.sum(~valid & works))
    n = len(results)
    return {
        "trials": n,
        "tracked_to_end": int(tracked.sum()),
        "works": int(works.sum()),
        "ate_limit_m": ate_limit,
        "ate_limit_source": limit_source,
        "path_length_m": results[0].path_length,
        "undisturbed": results[0].to_dict(),
        "spearman": spearman,
        "spearman_all_runs": spearman_all,
        "spearman_by_dof": by_dof,
        "spearman_by_dof_all_runs": by_dof_all,
        "wode_vs_e_epi": compare,
        "rule": {
            "score": score_name,
            "sigma": float(sigma),
            "sigma_source": sigma_source,
            "threshold": 2.0 * float(sigma),
            "accuracy": (tp + tn) / n if n else None,
            "precision": tp / (tp + fp) if tp + fp else None,
            "tp": tp,
            "fp": fp,
            "tn": tn,
            "fn": fn,
        },
    }


CSV_COLUMNS = (
    "trial",
    "wode",
    "e_epi",
    "tracked",
    "tracked_fraction",
    "ate_rmse",
    "rpe",
    "path_length",
    "works",
    "e_epi_matches",
    "delta",
    "first_lost",
    "x",
    "y",
    "z",
    "alpha",
    "beta",
    "gamma",
    "status",
    "slam_seconds",
)


def csv_text(results: Sequence[TrialResult], ate_limit_m: float) -> str:
    """``trials.csv``: one row per trial in trial order (undisturbed first); NaN as empty."""
    with_pred = any(math.isfinite(r.predicted_wode) for r in results)
    cols = list(CSV_COLUMNS)
    if with_pred:
        cols.insert(3, "predicted_wode")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in results:
        row = {**asdict(r), "tracked": int(r.tracked), "works": int(r.works(ate_limit_m))}
        row.update(zip(("x", "y", "z", "alpha", "beta", "gamma"), r.disturbance, strict=True))
        out = []
        for c in cols:
            v = row[c]
            out.append(
                ""
                if isinstance(v, float) and math.isnan(v)
                else (f"{v:.6g}" if isinstance(v, float) else v)
            )
        w.writerow(out)
    return buf.getvalue()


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
    from calq_datagen.odometry.plots import plot_trials

    csv_path = out / CSV_NAME
    write_atomic(csv_path, csv_text(results, summary["ate_limit_m"]))
    summary_path = out / SUMMARY_NAME
    write_atomic(summary_path, json.dumps(summary, indent=2, sort_keys=True, allow_nan=False))
    plots = plot_trials(results, summary["ate_limit_m"], out)
    return (csv_path, summary_path, *plots)


def evaluate_odometry(
    frames: Sequence[Any],
    out: str | Path,
    *,
    trials: int,
    d_thr: float | Sequence[float],
    range_factor: float = 1.5,
    seed: int = 0,
    alpha: float = 0.0,
    method: str = "fast",
    vocabulary: str | Path | None = None,
    checkpoint: str | Path | None = None,
    workers: int = 1,
    ate_limit_m: float | None = None,
    sigma: float | None = None,
    e_epi_frames: int = DEFAULT_E_EPI_FRAMES,
    progress: bool = True,
) -> OdometryResult:
    """The whole evaluation of one sequence's ``frames``: trials, then the table and summary.

    Raises :class:`OdometryError` when ``pyorbslam3`` cannot be imported.
    """
    from calq_datagen.odometry.slam import slam_available

    t0 = time.perf_counter()
    if int(trials) < 0:
        raise ConfigError(f"--trials: expected an integer >= 0, got {trials}")
    load_ground_truth(frames)  # input errors first: no ground truth,
    if vocabulary is not None:  # a file that is not a vocabulary,
        check_vocabulary(vocabulary)
    ok, why = slam_available()  # then the optional dependency
    if not ok:
        raise OdometryError(why)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings, gt = prepare_settings(
        frames,
        d_thr=d_thr,
        range_factor=range_factor,
        seed=seed,
        alpha=alpha,
        method=method,
        out=out,
        vocabulary=vocabulary,
        checkpoint=checkpoint,
        e_epi_frames=e_epi_frames,
        progress=progress,
    )
    results = run_trials(settings, gt, out, int(trials), workers=workers, progress=progress)
    sigma_source = None
    if sigma is not None:
        sigma_source = "--sigma"
    elif checkpoint is not None:
        sigma, sigma_source = _checkpoint_sigma(settings)
    summary = summarize(results, ate_limit_m, sigma, sigma_source)
    summary["seconds"] = time.perf_counter() - t0
    summary["frames"] = len(settings.frames)
    summary["vocabulary"] = settings.vocabulary
    files = write_outputs(out, results, summary)
    return OdometryResult(tuple(results), summary, files, summary["seconds"])


def _checkpoint_sigma(settings: OdometrySettings) -> tuple[float, str]:
    """The decision sigma stored with the checkpoint (by ``calq-train eval``), in this run's
    WODE units."""
    from calq_datagen.geometry.wode import wode_threshold

    predictor = load_predictor(settings.checkpoint)
    delta_thr, _ = wode_threshold(settings.calib, np.asarray(settings.d_thr))
    scale = prediction_scale(predictor, delta_thr)
    source = f"the checkpoint ({settings.checkpoint})"
    if scale != 1.0:
        source += f", times {scale:.4g} from its d_thr to this run's"
    return scale * float(predictor.sigma), source

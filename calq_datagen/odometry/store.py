"""The files of an odometry run folder: the shared run, each trial's result, all atomic.

Layout (see :mod:`calq_datagen.odometry.evaluate` for the whole folder)::

    OUT/run.json                 the settings and their key
    OUT/ground_truth.npz         the ground-truth poses and the frames' times
    OUT/predictor.pickle         the predictor, when the settings name a checkpoint
    OUT/trials/trial-NNNN.json   one result per trial, with the settings key it belongs to
"""

from __future__ import annotations

import io
import json
import pickle
from pathlib import Path

import numpy as np

from calq_common.atomic import atomic_write_bytes
from calq_datagen import __version__
from calq_datagen.odometry.groundtruth import GroundTruth
from calq_datagen.odometry.settings import (
    OdometryError,
    OdometryRun,
    OdometrySettings,
    TrialResult,
)

RUN_FILE = "run.json"
GT_FILE = "ground_truth.npz"
PREDICTOR_FILE = "predictor.pickle"
TRIALS_DIR = "trials"


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``data`` to ``path`` atomically; an OS error becomes an :class:`OdometryError`."""
    try:
        atomic_write_bytes(path, data.encode("utf-8") if isinstance(data, str) else data)
    except OSError as exc:
        raise OdometryError(f"{path}: cannot write ({exc.strerror})") from exc


def trial_path(out: Path, trial: int, suffix: str) -> Path:
    return Path(out) / TRIALS_DIR / f"trial-{trial:04d}{suffix}"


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


def check_run_folder(out: Path, settings: OdometrySettings) -> None:
    """OdometryError when ``out`` holds a run with other settings."""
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


def save_run(out: Path, run: OdometryRun) -> None:
    """``run.json``, ``ground_truth.npz`` and (with a predictor) ``predictor.pickle``."""
    settings, gt = run.settings, run.gt
    record = {
        "settings_key": settings.key(),
        "calq_version": __version__,
        "settings": settings.to_dict(),
    }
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
    if run.predictor is not None:
        write_atomic(out / PREDICTOR_FILE, pickle.dumps(run.predictor))


def load_run(out: str | Path) -> OdometryRun:
    """The run a folder was started with (for the worker); the predictor is unpickled only
    when the settings name a checkpoint."""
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
    predictor = None
    if settings.checkpoint is not None:  # the run folder is the user's own: trusted
        predictor = pickle.loads((out / PREDICTOR_FILE).read_bytes())
    return OdometryRun(settings, gt, predictor)

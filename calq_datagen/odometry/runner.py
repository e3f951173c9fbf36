"""The trials of a run, each in a fresh process, in parallel, with resume.

Each trial runs in ``python -m calq_datagen.odometry.worker OUT TRIAL``, scheduled by joblib
(threads that wait on the processes): one ORB-SLAM3 per process, its output in the trial's log,
and a crash (ORB-SLAM3 can abort on a badly disturbed calibration) recorded as a failed run
instead of ending the whole evaluation. Finished trials are kept: re-running resumes, and a
larger trial count adds trials.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from calq_common.progress import Progress
from calq_datagen.odometry.settings import OdometryError, OdometryRun, TrialResult
from calq_datagen.odometry.store import (
    TRIALS_DIR,
    check_run_folder,
    read_result,
    save_run,
    trial_path,
    write_result,
)
from calq_datagen.odometry.trial import crashed_result

_WORKER = "calq_datagen.odometry.worker"
_CRASH_RETRIES = 1
_STOPPED = (-signal.SIGINT, -signal.SIGTERM, -signal.SIGKILL, 128 + signal.SIGINT)


def _worker_env() -> dict[str, str]:
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    return env


def run_in_process(run: OdometryRun, out: Path, trial: int, timeout_s: float) -> TrialResult:
    """Run ``trial`` in a fresh Python process; a dead ORB-SLAM3 becomes a failed run.

    A process that dies by a fault (segmentation fault, abort, ORB-SLAM3's own ``exit``) is
    tried once more (ORB-SLAM3 is multi-threaded and not deterministic), then recorded as
    ``"crashed"``; one past the time limit as ``"timeout"``. A process stopped from outside
    (SIGINT, SIGTERM, SIGKILL) is not recorded, so a resumed run tries it again.
    """
    key = run.settings.key()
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
    result = crashed_result(run, trial, out, status)
    write_result(out, result, key)
    return result


def run_trials(
    run: OdometryRun,
    out: str | Path,
    trials: int,
    workers: int = 1,
    progress: Progress | None = None,
    timeout_s: float | None = None,
) -> list[TrialResult]:
    """Run (or resume) trials ``0..trials`` of ``run`` in ``out``, in parallel processes.

    Args:
        run: the shared settings, ground truth and predictor (saved to ``out`` for the
            trials' processes).
        out: the run folder (created).
        trials: number of disturbed trials (trial 0, undisturbed, always runs as well).
        workers: trials at once, each in its own process with its own ORB-SLAM3.
        progress: called with the number of trials finished (first with those kept).
        timeout_s: wall limit of one trial (default: 120 s + 5 s per frame).

    Returns the results of trials ``0..trials`` in order.
    """
    out = Path(out)
    (out / TRIALS_DIR).mkdir(parents=True, exist_ok=True)
    check_run_folder(out, run.settings)
    save_run(out, run)
    key = run.settings.key()
    limit = timeout_s if timeout_s is not None else 120.0 + 5.0 * len(run.settings.frames)
    done = {t: r for t in range(trials + 1) if (r := read_result(out, t, key)) is not None}
    pending = [t for t in range(trials + 1) if t not in done]
    if progress is not None:
        progress(len(done))
    if pending:
        from joblib import Parallel, delayed  # not at CLI start-up (0.1 s)

        jobs = (delayed(run_in_process)(run, out, t, limit) for t in pending)
        parallel = Parallel(
            n_jobs=min(int(workers), len(pending)),
            backend="threading",
            return_as="generator_unordered",
        )
        for r in parallel(jobs):
            done[r.trial] = r
            if progress is not None:
                progress(1)
    return [done[t] for t in range(trials + 1)]

"""Entry point of one odometry trial in a process of its own (``python -m`` this module).

``python -m calq_datagen.odometry.worker OUT TRIAL`` reads ``OUT/run.json``,
``OUT/ground_truth.npz`` (and ``OUT/predictor.pickle`` with a checkpoint), runs trial ``TRIAL``
(:func:`calq_datagen.odometry.trial.run_trial`) and writes its result. A Python error is
recorded in ``trials/trial-NNNN.error.json`` (exit 3) for the parent to report; ORB-SLAM3's
output goes to the trial's log.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import cv2

from calq_common.errors import CalqError
from calq_datagen.odometry.store import load_run, trial_path, write_atomic
from calq_datagen.odometry.trial import run_trial


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or not args[1].isdigit():
        print("usage: python -m calq_datagen.odometry.worker OUT TRIAL", file=sys.stderr)
        return 2
    out, trial = Path(args[0]), int(args[1])
    try:
        cv2.setNumThreads(1)
        run_trial(load_run(out), trial, out)
    except Exception as exc:  # reported by the parent as one line, with the log's path
        traceback.print_exc()
        message = " ".join(str(exc).split()) or type(exc).__name__
        if not isinstance(exc, CalqError):
            message = f"{type(exc).__name__}: {message}"
        write_atomic(trial_path(out, trial, ".error.json"), json.dumps({"message": message}))
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The geometric estimator at frame rate (issue 27 section 3): before and after, alternating.

``python -m bench.estimator_speed [--base /tmp/calq-base] [--repeats 3] [--load N]
[--out bench/estimator_speed_results.json]``

- **One core**: per frame of both KITTI odometry excerpts, the whole estimate -- decoding the
  pair, the row matches (:func:`calq_check.matching.match_rows_widening`) and the estimator on
  that frame (:func:`calq_check.estimate.estimate`) -- in a child pinned to one CPU with
  ``cv2.setNumThreads(1)`` and ``OPENBLAS_NUM_THREADS=1``; also the refit over all 51 frames of
  sequence 2 (what a window that never decides costs at frame 50). Median ms per frame.
- **Monitor, 2 cores**: the whole ``calq-check monitor --method geometric --rectified
  --continuous`` process over the 51 pairs of sequence 2 (a folder whose ``left/`` and ``right/``
  link to ``image_l/`` and ``image_r/``, ``--calib calib.txt``: the base has no ``--kind
  kitti_odometry``), frames / wall seconds, in the user's environment (no BLAS variable set),
  and the base again with ``OPENBLAS_NUM_THREADS=1``.
- **Accuracy**: each frame's estimate (drift, sigma, labels, verdict) of the base and of the
  working tree on the same frames, the largest difference.

The base is a checkout of the commit before the change (``git worktree add /tmp/calq-base
<commit>``), imported through ``PYTHONPATH`` with the same venv; each child prints the file
its ``calq_check`` was imported from, which is checked. ``--load N`` runs N busy processes
during the measurements (a loaded machine). Variants alternate within each repeat.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
EXCERPTS = ROOT.parent / "shared" / "data" / "kitti_odometry"
SEQUENCES = ("KITTI_sequence_1", "KITTI_sequence_2")
MONITOR_SEQ = "KITTI_sequence_2"


# -- the children -------------------------------------------------------------------------------


def _child_one_core(seq: str) -> dict[str, Any]:
    """In a child: per-frame ms of the whole estimate on one core, and each frame's estimate."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import cv2

    cv2.setNumThreads(1)
    import calq_check
    from calq_check.estimate import estimate
    from calq_check.reference import RowReader
    from calq_common.images import read_image
    from calq_datagen.formats.kitti_odometry import read_kitti_odometry

    d = EXCERPTS / seq
    calib = read_kitti_odometry(d / "calib.txt")
    reader = RowReader(calib, rectified=True)
    ms, docs, rows = [], [], []
    for name in sorted(p.name for p in (d / "image_l").iterdir()):
        t0 = time.perf_counter()
        left, right = read_image(d / "image_l" / name), read_image(d / "image_r" / name)
        data = reader.rows_and_band(left, right)[0]
        est = estimate([data], calib, reader.rig)
        ms.append(1000 * (time.perf_counter() - t0))
        docs.append(est.to_dict())
        rows.append(data)
    t0 = time.perf_counter()
    whole = estimate(rows, calib, reader.rig)
    refit = 1000 * (time.perf_counter() - t0)
    return {
        "module": calq_check.__file__,
        "ms": ms,
        "estimates": docs,
        "refit_all_ms": refit,
        "refit_all": whole.to_dict(),
    }


# -- the parent ---------------------------------------------------------------------------------


def _env(pythonpath: Path, blas: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "PYTHONPATH")}
    env["PYTHONPATH"] = str(pythonpath)
    if blas is not None:
        env["OPENBLAS_NUM_THREADS"] = blas
    return env


def _one_core(tree: Path, seq: str) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", seq],
        env=_env(tree, "1"),
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    doc: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    if not Path(doc["module"]).is_relative_to(tree):
        raise SystemExit(f"{tree}: the child imported calq_check from {doc['module']}")
    return doc


def _folder(tmp: Path) -> Path:
    """The sequence as a folder of pairs (``left/``, ``right/`` linking to its image folders)."""
    seq = EXCERPTS / MONITOR_SEQ
    out = tmp / "pairs"
    out.mkdir(exist_ok=True)
    for side, name in (("left", "image_l"), ("right", "image_r")):
        if not (out / side).exists():
            (out / side).symlink_to(seq / name)
    return out


def _monitor(tree: Path, pairs: Path, blas: str | None) -> dict[str, Any]:
    calib = EXCERPTS / MONITOR_SEQ / "calib.txt"
    check = "import calq_check, sys; sys.stderr.write('MODULE ' + calq_check.__file__ + '\\n')"
    code = f"{check}; from calq_check.cli import main; main()"
    args = ["monitor", str(pairs), "--calib", str(calib), "--rectified", "--continuous"]
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", code, *args],
        env=_env(tree, blas),
        capture_output=True,
        text=True,
        cwd=tempfile.gettempdir(),
    )
    wall = time.perf_counter() - t0
    module = [line for line in done.stderr.splitlines() if line.startswith("MODULE ")]
    if done.returncode != 0 or not module or not Path(module[0][7:]).is_relative_to(tree):
        raise SystemExit(f"monitor with {tree} failed: {done.stderr[-2000:]}")
    frames = sum(line.startswith("decided ") for line in done.stdout.splitlines())
    return {"wall_s": wall, "frames": frames, "fps": frames / wall}


def _busy(n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _largest_difference(a: Any, b: Any) -> float:
    """The largest absolute difference of the numbers of two documents (inf where they differ
    otherwise: a verdict, a missing value)."""
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return float("inf")
        return max((_largest_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return float("inf")
        return max((_largest_difference(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, int | float) and isinstance(b, int | float):
        return abs(float(a) - float(b))
    return 0.0 if a == b else float("inf")


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def measure(base: Path, repeats: int) -> dict[str, Any]:
    """The one-core and monitor measurements, base and working tree alternating."""
    trees = {"before": base, "after": ROOT}
    one: dict[str, dict[str, list[float]]] = {k: {s: [] for s in SEQUENCES} for k in trees}
    refit: dict[str, list[float]] = {k: [] for k in trees}
    last: dict[str, dict[str, Any]] = {k: {} for k in trees}
    variants = {"before": (base, None), "before, BLAS 1": (base, "1"), "after": (ROOT, None)}
    mon: dict[str, list[float]] = {k: [] for k in variants}
    with tempfile.TemporaryDirectory() as tmp:
        pairs = _folder(Path(tmp))
        for _ in range(repeats):
            for key, tree in trees.items():
                for seq in SEQUENCES:
                    doc = _one_core(tree, seq)
                    one[key][seq].append(_median(doc["ms"]))
                    last[key][seq] = doc
                refit[key].append(last[key][MONITOR_SEQ]["refit_all_ms"])
            for key, (tree, blas) in variants.items():
                mon[key].append(_monitor(tree, pairs, blas)["fps"])
    diff = {
        seq: _largest_difference(last["before"][seq]["estimates"], last["after"][seq]["estimates"])
        for seq in SEQUENCES
    }
    verdicts = {
        k: [e["verdict"] for s in SEQUENCES for e in last[k][s]["estimates"]] for k in trees
    }
    return {
        "ms_per_frame_one_core": {k: {s: _median(v) for s, v in d.items()} for k, d in one.items()},
        "ms_per_frame_runs": one,
        "refit_51_frames_ms": {k: _median(v) for k, v in refit.items()},
        "monitor_fps_2_cores": {k: _median(v) for k, v in mon.items()},
        "monitor_fps_runs": mon,
        "largest_estimate_difference": diff,
        "same_verdicts": verdicts["before"] == verdicts["after"],
        "refit_difference": _largest_difference(
            last["before"][MONITOR_SEQ]["refit_all"], last["after"][MONITOR_SEQ]["refit_all"]
        ),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.estimator_speed", description=__doc__)
    ap.add_argument("--base", type=Path, default=Path("/tmp/calq-base"))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--load", type=int, default=0, help="busy processes during the runs")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "estimator_speed_results.json")
    ap.add_argument("--child", help=argparse.SUPPRESS)  # one sequence, in the child process
    a = ap.parse_args(argv)
    if a.child:
        print(json.dumps(_child_one_core(a.child)))
        return
    if not (a.base / "calq_check").is_dir():
        raise SystemExit(f"{a.base}: no checkout (git worktree add {a.base} <commit>)")
    busy = _busy(a.load)
    try:
        result = measure(a.base.resolve(), a.repeats)
    finally:
        for p in busy:
            p.kill()
    result |= {"load": a.load, "repeats": a.repeats, "base": str(a.base), "cpus": os.cpu_count()}
    result["loadavg_after"] = os.getloadavg()
    text = json.dumps(result, indent=1)
    a.out.write_text(text + "\n")
    print(json.dumps({k: v for k, v in result.items() if not k.endswith("_runs")}, indent=1))


if __name__ == "__main__":
    main()

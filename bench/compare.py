"""Generation CPU time of an earlier commit against the working tree, run alternately.

``python -m bench.compare REV [--reps 3]`` checks ``REV`` out into a temporary git worktree and
times ``calq-datagen generate pipelines/kitti_0926.yaml`` (the shared KITTI excerpt, one worker,
64 samples per frame, 320 samples) with each tree's code in turn, ``reps`` times each,
alternating so that both see the same machine. It reports user + system CPU seconds (less
sensitive than wall time to the other load of a shared machine) and stores the run in
``bench/compare_results.json`` (``make bench`` renders it into BENCHMARKS.md, section 6).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench.common import COMPARE_RESULTS, KITTI_ROOT, REPO

PIPELINE = ["pipelines/kitti_0926.yaml", "--workers", "1", "--samples-per-frame", "64"]


def _now() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _store(name: str, record: dict[str, Any]) -> None:
    """Add or replace the run ``name`` in ``bench/compare_results.json``."""
    stored = json.loads(COMPARE_RESULTS.read_text()) if COMPARE_RESULTS.is_file() else {}
    stored[name] = record
    tmp = COMPARE_RESULTS.with_name(COMPARE_RESULTS.name + ".tmp")
    tmp.write_text(json.dumps(stored, indent=1) + "\n")
    tmp.replace(COMPARE_RESULTS)


def _cpu_seconds(tree: Path, out: Path) -> float:
    """User + system CPU seconds of one generation with ``tree``'s code (its workers included:
    they are waited for by the command, and it by us)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    args = ["generate", *PIPELINE, "--data-root", str(KITTI_ROOT), "--out", str(out)]
    code = "import sys; from calq_datagen.cli import main; main(sys.argv[1:])"
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(
        [sys.executable, "-c", code, *args, "--no-progress"],
        cwd=tree,
        env=env,
        check=True,
        capture_output=True,
    )
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def compare(rev: str, reps: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="calq-compare-") as tmp:
        old = Path(tmp) / "old"
        subprocess.run(
            ["git", "worktree", "add", "-q", "--detach", str(old), rev], cwd=REPO, check=True
        )
        try:
            times: dict[str, list[float]] = {rev: [], "working tree": []}
            for k in range(reps):
                for name, tree in ((rev, old), ("working tree", REPO)):
                    seconds = _cpu_seconds(
                        tree, Path(tmp) / f"out-{k}-{len(times[name])}-{name[:3]}"
                    )
                    times[name].append(seconds)
                    print(f"  {name}: {seconds:.2f} s CPU", file=sys.stderr)
        finally:
            subprocess.run(
                ["git", "worktree", "remove", "--force", str(old)], cwd=REPO, check=False
            )
    return {"date": _now(), "rev": rev, "reps": reps, "cpu_s": times}


def markdown(r: dict[str, Any]) -> list[str]:
    old, new = r["cpu_s"][r["rev"]], r["cpu_s"]["working tree"]
    lines = [f"### Generation CPU time, `{r['rev']}` against the working tree ({r['date']})", ""]
    lines += [
        f"`python -m bench.compare {r['rev']} --reps {r['reps']}`: `calq-datagen generate "
        "pipelines/kitti_0926.yaml` on the shared excerpt, 1 worker, 320 samples, "
        "alternating; user + system CPU seconds.",
        "",
    ]
    lines += ["| code | runs (s CPU) | best | median |", "|---|---|---:|---:|"]
    for name, v in ((r["rev"], old), ("working tree", new)):
        s = sorted(v)
        lines.append(
            f"| {name} | {', '.join(f'{x:.2f}' for x in v)} | {s[0]:.2f} | {s[len(s) // 2]:.2f} |"
        )
    return [
        *lines,
        "",
        f"Best-of ratio (working tree / {r['rev']}): {min(new) / min(old):.3f}.",
        "",
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.compare", description=__doc__)
    ap.add_argument("rev")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args(argv)
    if not KITTI_ROOT.is_dir():
        print(f"{KITTI_ROOT}: the shared KITTI excerpt is needed", file=sys.stderr)
        return 2
    record = compare(args.rev, args.reps)
    record["table_markdown"] = markdown(record)
    _store(f"compare_{args.rev}", record)
    print("\n".join(record["table_markdown"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

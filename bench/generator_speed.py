"""Section 1b (issue 27): the generator as a user runs it, a whole ``calq-datagen generate``
process, against an earlier commit and against the plain OpenCV loop, on the same frames.

``python -m bench.generator_speed [--rev dcd46f0] [--reps 3] [--quick]`` (or ``python -m
bench.run --only generator``) measures, on the shared KITTI excerpt (``pipelines/kitti_0926.yaml``,
its 5 frames, 150 samples per frame: 758 samples, paper geometry, WODE only):

1. the working tree against ``REV`` in a temporary git worktree, the same command run
   alternately ``reps`` times each at 696x256 with one worker: wall, user and system seconds of
   the whole process; then once each under ``strace -c -f`` (when strace is there) for the
   kernel time per ``pwrite64`` call;
2. the working tree's whole process (1 and 2 workers) against the plain loop of
   :func:`bench.generation.naive_reference` (full-resolution maps and remap, crop, resize, WODE;
   frames decoded beforehand, no I/O) at half and full size, alternating, best of ``reps``.

The results go to ``bench/generator_speed_results.json``; the section is spliced into
BENCHMARKS.md after section 1 (:func:`with_section`, which ``bench.run`` applies too, so that
``make bench`` keeps it).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import KITTI_ROOT, REPO

RESULTS = REPO / "bench" / "generator_speed_results.json"
REV = "dcd46f0"
HALF, FULL = (696, 256), (1392, 512)
TITLE = "## 1b. The generator as a user runs it (issue 27)"
_CODE = "import sys; from calq_datagen.cli import main; main(sys.argv[1:])"


def _command(tree: Path, out: Path, size: tuple[int, int], workers: int, spf: int) -> list[str]:
    args = ["generate", "pipelines/kitti_0926.yaml", "--data-root", str(KITTI_ROOT)]
    args += ["--workers", str(workers), "--samples-per-frame", str(spf)]
    args += ["--output-size", f"{size[0]}x{size[1]}", "--out", str(out), "--no-progress"]
    return [sys.executable, "-c", _CODE, *args]


def _samples(stdout: str) -> int:
    m = re.search(r"made (\d+) samples", stdout)
    if m is None:
        raise RuntimeError(f"no sample count in the generator's output: {stdout[-300:]}")
    return int(m.group(1))


def run_process(
    tree: Path, out: Path, size: tuple[int, int], workers: int, spf: int
) -> dict[str, float]:
    """One whole ``generate`` process with ``tree``'s code: wall, user and system seconds (its
    workers included) and samples per second of wall time."""
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(
        _command(tree, out, size, workers, spf),
        cwd=tree,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    shutil.rmtree(out, ignore_errors=True)
    n = _samples(done.stdout + done.stderr)
    return {
        "wall_s": wall,
        "user_s": after.ru_utime - before.ru_utime,
        "sys_s": after.ru_stime - before.ru_stime,
        "samples": n,
        "sps": n / wall,
    }


def pwrite_per_call(tree: Path, out: Path, spf: int) -> dict[str, float] | None:
    """Kernel time of ``pwrite64`` in one process under ``strace -c -f`` (half size, 1 worker):
    seconds, calls, microseconds per call; None without strace."""
    strace = shutil.which("strace")
    if strace is None:
        return None
    shutil.rmtree(out, ignore_errors=True)
    with tempfile.NamedTemporaryFile("r", suffix=".strace") as log:
        cmd = [strace, "-c", "-f", "-e", "trace=pwrite64", "-o", log.name]
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run(
            [*cmd, *_command(tree, out, HALF, 1, spf)],
            cwd=tree,
            env=env,
            check=True,
            capture_output=True,
        )
        text = Path(log.name).read_text()
    shutil.rmtree(out, ignore_errors=True)
    for line in text.splitlines():
        f = line.split()
        if f and f[-1] == "pwrite64" and len(f) >= 5:
            seconds, calls = float(f[1]), int(f[3])
            return {"seconds": seconds, "calls": calls, "us_per_call": 1e6 * seconds / calls}
    return None


def _worktree(rev: str, where: Path) -> Path:
    subprocess.run(
        ["git", "worktree", "add", "-q", "--detach", str(where), rev], cwd=REPO, check=True
    )
    return where


def compare_trees(rev: str, reps: int, spf: int, tmp: Path) -> dict[str, Any]:
    """The working tree against ``rev``, alternating (half size, 1 worker)."""
    old = _worktree(rev, tmp / "old-tree")
    try:
        trees = {rev: old, "working tree": REPO}
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
        for _ in range(reps):
            for name, tree in trees.items():
                runs[name].append(run_process(tree, tmp / "out-compare", HALF, 1, spf))
                print(f"  generator {name}: {runs[name][-1]}", file=sys.stderr)
        pwrite = {
            name: pwrite_per_call(tree, tmp / "out-strace", spf) for name, tree in trees.items()
        }
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(old)], cwd=REPO, check=False)
    return {"rev": rev, "runs": runs, "pwrite": pwrite}


def against_naive(reps: int, spf: int, tmp: Path) -> list[dict[str, Any]]:
    """The working tree's whole process (1 and 2 workers) against the plain loop on the same
    frames, at half and full size, alternating; best of ``reps`` each."""
    from bench.common import pipeline_config
    from bench.generation import naive_reference
    from calq_datagen.run.frames import open_frames

    base = pipeline_config("kitti_0926", KITTI_ROOT, samples_per_frame=spf)
    frames = list(open_frames(base).frames)
    rows = []
    for name, size in (("half", HALF), ("full", FULL)):
        cfg = base.replace(output_size=list(size))
        naive, one, two = [], [], []
        for _ in range(reps):
            naive.append(naive_reference(frames, frames[0].calibration, cfg, min(spf, 150)))
            one.append(run_process(REPO, tmp / "out-naive", size, 1, spf))
            two.append(run_process(REPO, tmp / "out-naive", size, 2, spf))
            print(
                f"  generator {name}: naive {naive[-1]:.1f}, {one[-1]}, {two[-1]}", file=sys.stderr
            )
        g1, g2 = max(r["sps"] for r in one), max(r["sps"] for r in two)
        rows.append(
            {
                "size": f"{name} {size[0]}x{size[1]}",
                "samples": one[0]["samples"],
                "naive_sps": max(naive),
                "gen1_sps": g1,
                "gen2_sps": g2,
                "gen1_vs_naive": g1 / max(naive),
                "gen2_vs_naive": g2 / max(naive),
                "gen2_vs_gen1": g2 / g1,
            }
        )
    return rows


def bench_generator_speed(quick: bool, tmp: Path, rev: str = REV, reps: int = 3) -> dict[str, Any]:
    """Both measurements (a section of ``bench.run``); stored in :data:`RESULTS`."""
    if not KITTI_ROOT.is_dir():
        return {"skipped": f"{KITTI_ROOT} not found"}
    spf = 32 if quick else 150
    reps = 1 if quick else reps
    result = {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "samples_per_frame": spf,
        "compare": compare_trees(rev, reps, spf, tmp),
        "naive": against_naive(reps, spf, tmp),
    }
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    return result


def _best(runs: list[dict[str, float]], key: str) -> float:
    return min(r[key] for r in runs)


def _compare_lines(c: dict[str, Any]) -> list[str]:
    rev, runs = c["rev"], c["runs"]
    lines = [
        f"The working tree against `{rev}` (a git worktree), the same command alternately, "
        "half size, 1 worker; seconds of the whole process (its workers included), best of the "
        "runs; `pwrite64`: kernel time per call under `strace -c -f` (one run each).",
        "",
        "| code | wall (s) | user (s) | system (s) | samples/s | pwrite64 calls | us/call |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name in (rev, "working tree"):
        r, p = runs[name], c["pwrite"].get(name) or {}
        calls = f"{p['calls']}" if p else "-"
        per = f"{p['us_per_call']:.0f}" if p else "-"
        lines.append(
            f"| {name} | {_best(r, 'wall_s'):.2f} | {_best(r, 'user_s'):.2f} | "
            f"{_best(r, 'sys_s'):.2f} | {max(x['sps'] for x in r):.1f} | {calls} | {per} |"
        )
    ratio = _best(runs[rev], "wall_s") / _best(runs["working tree"], "wall_s")
    walls = ", ".join(
        f"{name} " + " / ".join(f"{x['wall_s']:.2f}" for x in runs[name]) for name in runs
    )
    return [*lines, "", f"Wall time {rev} / working tree: {ratio:.2f}x (every run: {walls}).", ""]


def markdown(r: dict[str, Any] | None) -> list[str]:
    """Section 1b from the stored results (empty when there are none)."""
    if not r or "compare" not in r:
        return []
    lines = [
        TITLE,
        "",
        f"`python -m bench.generator_speed` on {r['date']}: `calq-datagen generate "
        "pipelines/kitti_0926.yaml --data-root ../shared/data/kitti --samples-per-frame "
        f"{r['samples_per_frame']} --output-size WxH --workers N`, a whole process each "
        "(interpreter start-up included), on the shared excerpt's 5 frames.",
        "",
        *_compare_lines(r["compare"]),
        "Against the plain loop (`naive` of section 1, frames decoded beforehand, no I/O, one "
        "frame's worth of samples), the same frames, alternating, best of the runs; targets: "
        "calq 1 >= 4x naive at half size (goal 5x), >= 1.1x at full size; calq 2 >= 1.9x calq 1.",
        "",
        "| output size | samples | naive | calq 1 | calq 2 | calq 1 / naive | calq 2 / calq 1 |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in r["naive"]:
        lines.append(
            f"| {row['size']} | {row['samples']} | {row['naive_sps']:.1f} | {row['gen1_sps']:.1f} "
            f"| {row['gen2_sps']:.1f} | {row['gen1_vs_naive']:.2f} | {row['gen2_vs_gen1']:.2f} |"
        )
    return [*lines, "", *r.get("notes", []), ""]


def stored() -> dict[str, Any] | None:
    return json.loads(RESULTS.read_text()) if RESULTS.is_file() else None


def with_section(text: str, result: dict[str, Any] | None = None) -> str:
    """``text`` (BENCHMARKS.md) with section 1b replaced, or inserted before section 2, from
    ``result`` (else the stored results); unchanged when there are none."""
    lines = markdown(result if result and "compare" in result else stored())
    if not lines:
        return text
    block = "\n".join(lines) + "\n"
    start = text.find(TITLE)
    if start < 0:
        start = end = text.find("\n## 2.") + 1
    else:
        nxt = text.find("\n## ", start + len(TITLE))
        end = nxt + 1 if nxt >= 0 else len(text)
    return text[:start] + block + text[end:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.generator_speed", description=__doc__)
    ap.add_argument("--rev", default=REV)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="32 samples per frame, one run each")
    ap.add_argument("--render", action="store_true", help="measure nothing: splice the stored")
    args = ap.parse_args(argv)
    if not args.render:
        with tempfile.TemporaryDirectory(prefix="calq-genspeed-") as tmp:
            res = bench_generator_speed(args.quick, Path(tmp), args.rev, args.reps)
        if "skipped" in res:
            print(res["skipped"], file=sys.stderr)
            return 2
    bench = REPO / "BENCHMARKS.md"
    bench.write_text(with_section(bench.read_text()))
    print("\n".join(markdown(stored())))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Long documented runs (not CI): CalQNet trained to convergence on CPU, and the ORB-SLAM3 trials.

Each subcommand runs calq's own command-line verbs, times them, and stores what they wrote in
``experiments/long_results.json`` with their markdown (``docs/experiments/calqnet_cpu.md`` and
``docs/experiments/odometry.md`` hold the write-ups).

- ``python -m experiments.long train [--pipeline P] [--samples-per-frame K]``: generate a larger
  synthetic dataset (default ``pipelines/synthetic_paper.yaml``, the paper geometry on WODE,
  with more samples per frame), fit CalQNet with ``pipelines/train_long.yaml`` and evaluate it
  on the new-scene (``test``) and seen-scene (``seen``) splits: sigma, Spearman, the 2 sigma rule.
- ``python -m experiments.long odometry``: ``calq-datagen odometry
  pipelines/synthetic_odometry.yaml`` with N trials (default 100) on the 300-frame synthetic
  drive, optionally with the trained checkpoint: the Spearman table of ATE RMSE against WODE
  and ``e_epi`` (method section 8).
- ``python -m experiments.long relabel``: recompute the harm labels ``misalignment_px`` and
  ``depth_error`` (method section 10) of the stored odometry runs from their stored
  disturbances (they are functions of the calibration and ``d`` only: no ORB-SLAM3), their rows
  of ``trials.csv`` and their Spearman with ATE, then rewrite the markdown.
- ``python -m experiments.long report``: rewrite the markdown from the stored results.

The output folders (``data/``, ``runs/``) are ignored by git; the commands are printed and
stored so that anyone can rerun them.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import math
import re
import shlex
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from calq_datagen.analysis.correlation import correlate
from calq_datagen.geometry.tolerance import labels_for
from calq_datagen.odometry.settings import TrialResult
from calq_datagen.odometry.summary import csv_text, spearman
from calq_datagen.odometry.trial import TRIAL_GEOMETRY
from calq_datagen.run.config import load_config
from calq_datagen.shards.schema import HARM_LABELS
from calq_datagen.synthetic import default_calibration

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "experiments" / "long_results.json"
BIN = REPO / ".venv" / "bin"
DOF_ORDER = ("x", "y", "z", "alpha", "beta", "gamma")
FIRST_TRIALS = 30  # the trials the method's table needs at least
METRIC_ORDER = {"wode": 0, "predicted_wode": 1, "e_epi": 2, "misalignment_px": 3, "depth_error": 4}
HARM_METRICS = ("wode", "e_epi", *HARM_LABELS)  # the report order
ODOMETRY_PIPELINE = "pipelines/synthetic_odometry.yaml"  # the documented runs' sequence


def _now() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _run(argv: list[str], log: list[dict[str, Any]]) -> float:
    """Run one calq command from the repository root; store it with its wall time."""
    shown = " ".join(shlex.quote(a) for a in argv)
    print(f"$ {shown}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=REPO, check=True)
    seconds = time.perf_counter() - t0
    log.append({"command": shown, "seconds": round(seconds, 1)})
    return seconds


def _tool(name: str) -> str:
    path = BIN / name
    return str(path) if path.exists() else name


def _load() -> dict[str, Any]:
    return json.loads(RESULTS.read_text()) if RESULTS.is_file() else {"runs": {}}


def _store(name: str | None = None, record: dict[str, Any] | None = None) -> None:
    """Add or replace run ``name`` (none: keep the runs) and rewrite the markdown."""
    results = _load()
    if name is not None:
        results["runs"][name] = record
    results["markdown"] = markdown(results["runs"])
    tmp = RESULTS.with_name(RESULTS.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(RESULTS)


# -- training -------------------------------------------------------------------------------


def run_train(args: argparse.Namespace) -> dict[str, Any]:
    shards = f"data/shards/{args.name}"
    run_dir = f"runs/{args.name}"
    log: list[dict[str, Any]] = []
    gen = [_tool("calq-datagen"), "generate", args.pipeline, "--out", shards]
    gen += ["--workers", str(args.workers), "--samples-per-frame", str(args.samples_per_frame)]
    if args.frames:
        gen += ["--max-frames", str(args.frames)]
    _run(gen, log)
    fit = [_tool("calq-train"), "fit", "--shards", shards, "--config", args.config]
    fit += ["--out", run_dir, "--no-progress"]
    if args.epochs:
        fit += ["--epochs", str(args.epochs)]
    if (REPO / run_dir / "last.pt").exists():
        fit.append("--resume")
    _run(fit, log)
    evals = {}
    for split in ("test", "seen"):
        out = f"{run_dir}/eval_{split}"
        ev = [_tool("calq-train"), "eval", "--checkpoint", f"{run_dir}/best.pt"]
        ev += ["--shards", shards, "--split", split, "--out", out]
        _run(ev, log)
        evals[split] = json.loads((REPO / out / "metrics.json").read_text())
    manifest = json.loads((REPO / shards / "manifest.json").read_text())
    metrics_csv = (REPO / run_dir / "metrics.csv").read_text().splitlines()
    return {
        "date": _now(),
        "commands": log,
        "pipeline": args.pipeline,
        "samples": manifest.get("totals", {}),
        "epochs_csv": metrics_csv,
        "eval": {
            split: {
                k: m.get(k)
                for k in ("n", "sigma", "spearman", "mae", "bias", "decision", "checkpoint_epoch")
            }
            for split, m in evals.items()
        },
    }


# -- odometry -------------------------------------------------------------------------------


def run_odometry(args: argparse.Namespace) -> dict[str, Any]:
    out = f"runs/{args.name}"
    log: list[dict[str, Any]] = []
    cmd = [_tool("calq-datagen"), "odometry", args.pipeline, "--trials", str(args.trials)]
    cmd += ["--d-thr", args.d_thr, "--workers", str(args.workers), "--out", out, "--no-progress"]
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    previous = _load()["runs"].get(args.name)
    seconds = _run(cmd, log)
    summary = json.loads((REPO / out / "summary.json").read_text())
    if previous and previous.get("d_thr") == args.d_thr and "trials_wall_s" in previous:
        # more trials added to a stored run: its wall time plus this command's
        trials_wall = previous["trials_wall_s"] + seconds
        log = previous["commands"] + log
    else:
        # the trials' own wall time, from the first result to the last (a re-run resumes and
        # takes only seconds, so the command's time alone would hide it)
        results = [p.stat().st_mtime for p in (REPO / out / "trials").glob("trial-????.json")]
        trials_wall = max(results) - min(results)
    return {
        "date": _now(),
        "commands": log,
        "trials_wall_s": round(trials_wall, 1),
        "workers": args.workers,
        "d_thr": args.d_thr,
        "summary": summary,
        "trials_csv": (REPO / out / "trials.csv").read_text().splitlines(),
    }


# -- harm labels of stored runs --------------------------------------------------------------


def _number(text: str) -> float:
    return float(text) if text else math.nan


def results_from_csv(lines: list[str]) -> list[TrialResult]:
    """The trial results of a stored ``trials.csv`` (its numbers at 6 significant digits)."""
    rows = list(csv.DictReader(io.StringIO("\n".join(lines))))
    return [
        TrialResult(
            trial=int(r["trial"]),
            disturbance=tuple(_number(r[k]) for k in DOF_ORDER),
            wode=_number(r["wode"]),
            delta=_number(r["delta"]),
            e_epi=_number(r["e_epi"]),
            e_epi_matches=_number(r["e_epi_matches"]),
            predicted_wode=_number(r.get("predicted_wode", "")),
            tracked=r["tracked"] == "1",
            tracked_fraction=_number(r["tracked_fraction"]),
            first_lost=int(r["first_lost"]),
            ate_rmse=_number(r["ate_rmse"]),
            rpe=_number(r["rpe"]),
            path_length=_number(r["path_length"]),
            status=r["status"],
            slam_seconds=_number(r["slam_seconds"]),
        )
        for r in rows
    ]


def relabel(record: dict[str, Any], pipeline: str = ODOMETRY_PIPELINE) -> dict[str, Any]:
    """An odometry run's record with the harm labels of its trials recomputed: the rows of
    ``trials.csv`` and the Spearman entries of the summary (the other entries stay as the run
    wrote them). The trials are those of ``pipeline`` (the synthetic drive, rendered through the
    synthetic source's calibration), rectified in the paper geometry at its ``alpha``."""
    calib, alpha = default_calibration(), load_config(str(REPO / pipeline)).alpha
    results = []
    for r in results_from_csv(record["trials_csv"]):
        labels = labels_for(calib, np.asarray(r.disturbance), TRIAL_GEOMETRY, alpha=alpha)
        results.append(
            replace(r, misalignment_px=labels.misalignment_px, depth_error=labels.depth_error)
        )
    s = record["summary"]
    ate = np.array([r.ate_rmse for r in results])
    ok = np.array([r.tracked for r in results]) & np.isfinite(ate)
    ate_all = np.where(ok, ate, np.inf)
    for name in HARM_LABELS:
        v = np.array([getattr(r, name) for r in results])
        s["spearman"][name] = spearman(v[ok], ate[ok])
        s["spearman_all_runs"][name] = spearman(v, ate_all)
    return {**record, "trials_csv": csv_text(results, s["ate_limit_m"]).splitlines()}


# -- report ---------------------------------------------------------------------------------


def _f(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def _p(v: Any) -> str:
    return "n/a" if v is None else f"{v:.2g}"


def _ci(ci: list[float] | None) -> str:
    return "n/a" if ci is None else f"{ci[0]:.2f} to {ci[1]:.2f}"


def _first_trials(record: dict[str, Any]) -> str:
    """The Spearman of the first ``FIRST_TRIALS`` disturbances alone (successful runs), so that
    a run extended with more trials still shows what its first 30 said."""
    header, *rows = record["trials_csv"]
    tracked = header.split(",").index("tracked")
    first = [r for r in rows[: FIRST_TRIALS + 1] if r.split(",")[tracked] == "1"]
    table = "\n".join([header, *first])
    parts = []
    for metric in ("wode", "e_epi"):
        c = correlate(io.StringIO(table), metric, "ate_rmse")
        parts.append(f"{metric} r = {c.rho:.3f}, p = {c.p_value:.2g}")
    return (
        f"The first {FIRST_TRIALS} disturbances alone (trials 0 to {FIRST_TRIALS}, "
        f"{len(first)} tracked to the end): " + "; ".join(parts) + "."
    )


def _median_slam(record: dict[str, Any]) -> float:
    rows = [line.split(",") for line in record["trials_csv"]]
    col = rows[0].index("slam_seconds")
    values = sorted(float(r[col]) for r in rows[1:] if r[col])
    return values[len(values) // 2] if values else float("nan")


def shown_command(command: str) -> str:
    """``command`` as the pages print it: the tools relative to the checkout they ran in
    (``.venv/bin/...``, whatever folder that was), other paths relative to this one."""
    return re.sub(r"(?<!\S)\S*/(\.venv/bin/)", r"\1", command).replace(f"{REPO}/", "")


def _commands(record: dict[str, Any], timed: bool = True) -> list[str]:
    """The commands of a run, with their wall times; untimed: each distinct command once, in
    order (a resumed odometry run repeats its command, and its time is in ``trials_wall_s``)."""
    lines = ["```"]
    for c in record["commands"]:
        shown = shown_command(c["command"])
        if timed:
            lines.append(f"{shown}    # {c['seconds']:.0f} s")
        elif shown not in lines:
            lines.append(shown)
    return [*lines, "```", ""]


def _train_markdown(name: str, r: dict[str, Any]) -> list[str]:
    """The section of a training run: commands, the per-split table, the epochs."""
    pipeline = r.get("pipeline", "pipelines/synthetic.yaml")
    lines = [f"### CalQNet on CPU, `{pipeline}` (`{name}`, {r['date']})", ""]
    lines += _commands(r)
    total = sum(c["seconds"] for c in r["commands"])
    lines += [f"Samples: {r['samples']}. Total wall time {total / 60:.1f} min.", ""]
    lines += ["| split | scenes | n | sigma | Spearman | MAE | rule accuracy | "]
    lines[-1] += "precision | recall |"
    lines += ["|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for split, m in r["eval"].items():
        d = m.get("decision") or {}
        scene = "new" if split == "test" else "seen"
        lines.append(
            f"| {split} | {scene} | {m['n']} | {_f(m['sigma'])} | {_f(m['spearman'])} "
            f"| {_f(m['mae'])} | {_f(d.get('accuracy'))} | {_f(d.get('precision'))} "
            f"| {_f(d.get('recall'))} |"
        )
    return [*lines, "", "Per epoch (`metrics.csv`):", "", "```", *r["epochs_csv"], "```", ""]


def _odometry_intro(r: dict[str, Any]) -> list[str]:
    """The counts of an odometry run and its Spearman table against each metric."""
    s = r["summary"]
    u = s["undisturbed"]
    lines = [
        f"{s['trials']} trials (the undisturbed one and {s['trials'] - 1} disturbances, "
        f"`d_thr` {r['d_thr']}, range 1.5), {s['frames']} frames, path "
        f"{s['path_length_m']:.1f} m; {r.get('trials_wall_s', math.nan) / 60:.1f} min "
        f"wall for the trials on {r.get('workers', 2)} workers "
        f"(each ORB-SLAM3 run about {_median_slam(r):.0f} s). Undisturbed: tracked "
        f"to the end {bool(u['tracked'])}, tracked fraction {u['tracked_fraction']:.3f}, "
        f"ATE RMSE {_f(u['ate_rmse'])} m "
        f"({100 * u['ate_rmse'] / s['path_length_m']:.2f} % of the path). "
        f"Tracked to the end: {s['tracked_to_end']} of {s['trials']}; odometry works "
        f"(ATE under {s['ate_limit_m']:.3g} m): {s['works']}.",
        "",
        "Spearman rank correlation of ATE RMSE with each metric (runs tracked to the end;"
        " and all runs with a failed run ranked worst):",
        "",
        "| metric | r | 95 % CI of r | p | n | r (all runs) | p (all runs) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for metric, v in sorted(s["spearman"].items(), key=lambda kv: METRIC_ORDER[kv[0]]):
        a = s["spearman_all_runs"][metric]
        lines.append(
            f"| {metric} | {_f(v['r'])} | {_ci(v.get('ci95'))} | {_p(v['p'])} | {v['n']} "
            f"| {_f(a['r'])} | {_p(a['p'])} |"
        )
    compare = s.get("wode_vs_e_epi")
    if compare:
        ok, every = compare["successful_runs"], compare["all_runs"]
        lines += [
            "",
            f"r(WODE) - r(e_epi), paired bootstrap: {_f(ok['r_difference'])} "
            f"(95 % CI {_ci(ok['ci95'])}) on the successful runs, "
            f"{_f(every['r_difference'])} (95 % CI {_ci(every['ci95'])}) on all runs.",
        ]
    if s["trials"] > FIRST_TRIALS + 1:
        lines += ["", _first_trials(r)]
    return lines


def _dof_markdown(s: dict[str, Any]) -> list[str]:
    """The per-DoF Spearman table of a summary (none when it has none)."""
    by_dof = s.get("spearman_by_dof")
    if not by_dof:
        return []
    by_dof = {k: by_dof[k] for k in DOF_ORDER if k in by_dof}
    lines = [
        "",
        "Spearman of ATE RMSE with each degree of freedom's disturbance size "
        "`|d_i|` (runs tracked to the end): which DoF this odometry is sensitive to.",
        "",
        "| DoF | " + " | ".join(by_dof) + " |",
        "|---|" + "---:|" * len(by_dof),
        "| r | " + " | ".join(_f(v["r"]) for v in by_dof.values()) + " |",
        "| p | " + " | ".join(_p(v["p"]) for v in by_dof.values()) + " |",
    ]
    every = s.get("spearman_by_dof_all_runs")
    if every and s["tracked_to_end"] < s["trials"]:
        lines += [
            "| r (all runs) | " + " | ".join(_f(every[k]["r"]) for k in by_dof) + " |",
            "| p (all runs) | " + " | ".join(_p(every[k]["p"]) for k in by_dof) + " |",
        ]
    ranked = [(k, v) for k, v in by_dof.items() if v["r"] is not None]
    if ranked:
        top, v = max(ranked, key=lambda kv: abs(kv[1]["r"]))
        w = s["spearman"]["wode"]
        lines += [
            "",
            f"ATE follows `|{top}|` most closely (r = {v['r']:.2f}); WODE's "
            f"r = {_f(w['r'], '.2f')} (p = {_p(w['p'])}).",
        ]
    return lines


def _odometry_markdown(name: str, r: dict[str, Any]) -> list[str]:
    """The section of an odometry run: commands, Spearman tables, the rule, ``trials.csv``."""
    rule = r["summary"]["rule"]
    return [
        f"### ORB-SLAM3 trials (`{name}`, {r['date']})",
        "",
        *_commands(r, timed=False),
        *_odometry_intro(r),
        *_dof_markdown(r["summary"]),
        "",
        f"2 sigma rule on `{rule['score']}` (sigma {rule['sigma']:.3g}, "
        f"{rule['sigma_source']}): accuracy {_f(rule['accuracy'])}, precision "
        f"{_f(rule['precision'])} (tp {rule['tp']}, fp {rule['fp']}, tn {rule['tn']}, "
        f"fn {rule['fn']}).",
        "",
        "`trials.csv`:",
        "",
        "```",
        *r["trials_csv"],
        "```",
        "",
    ]


def harm_table(runs: dict[str, Any]) -> list[str]:
    """One table of the odometry runs that have the harm labels: Spearman of ATE RMSE with
    wode, e_epi, misalignment_px and depth_error per run (runs tracked to the end; r over all
    runs, a failed run ranked worst, where some failed)."""
    named = [
        (name, r["summary"])
        for name, r in runs.items()
        if "summary" in r and "depth_error" in r["summary"]["spearman"]
    ]
    if not named:
        return []
    lines = [
        "### Harm labels against ORB-SLAM3's ATE, the documented runs",
        "",
        "Spearman of ATE RMSE with each metric over the runs tracked to the end (`r`, its 95 %"
        " bootstrap interval, `p`, `n`); `r all` ranks a failed run worst (all trials). "
        "`misalignment_px` and `depth_error` (method section 10) are recomputed from each "
        "trial's calibration and disturbance alone (paper geometry, as the trials are "
        "rectified; `python -m experiments.long relabel`).",
        "",
        "| run | `d_thr` | metric | r | 95 % CI | p | n | r all | n all |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, s in named:
        d_thr = runs[name]["d_thr"]
        for metric in HARM_METRICS:
            v, a = s["spearman"][metric], s["spearman_all_runs"][metric]
            lines.append(
                f"| `{name}` | {d_thr} | {metric} | {_f(v['r'])} | {_ci(v.get('ci95'))} "
                f"| {_p(v['p'])} | {v['n']} | {_f(a['r'])} | {a['n']} |"
            )
    return [*lines, ""]


def markdown(runs: dict[str, Any]) -> list[str]:
    """The markdown of the stored runs, in their order (training and odometry sections), and
    the harm labels' table of the odometry runs."""
    lines: list[str] = []
    for name, r in runs.items():
        if "table_markdown" in r:  # a comparison of experiments.comparisons, rendered when it ran
            lines += r["table_markdown"]
        elif "eval" in r:
            lines += _train_markdown(name, r)
        elif "summary" in r:
            lines += _odometry_markdown(name, r)
    return lines + harm_table(runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    t = sub.add_parser("train", help="generate, fit and evaluate on the synthetic default")
    t.add_argument("--name", default="synthetic_long")
    t.add_argument("--pipeline", default="pipelines/synthetic_paper.yaml")
    t.add_argument("--samples-per-frame", type=int, default=24)
    t.add_argument("--frames", type=int, default=None, help="--max-frames for generate")
    t.add_argument("--config", default="pipelines/train_long.yaml")
    t.add_argument("--epochs", type=int, default=None)
    t.add_argument("--workers", type=int, default=2)
    o = sub.add_parser("odometry", help="ORB-SLAM3 trials on the 300-frame synthetic drive")
    o.add_argument("--name", default="odometry_synthetic")
    o.add_argument("--pipeline", default="pipelines/synthetic_odometry.yaml")
    o.add_argument("--trials", type=int, default=100)
    o.add_argument("--d-thr", default="0.002")
    o.add_argument("--workers", type=int, default=2)
    o.add_argument("--checkpoint", default=None)
    sub.add_parser("relabel", help="recompute the stored odometry runs' harm labels")
    sub.add_parser("report", help="rewrite the markdown from the stored results")
    args = ap.parse_args(argv)
    if args.what == "train":
        _store(args.name, run_train(args))
    elif args.what == "odometry":
        _store(args.name, run_odometry(args))
    elif args.what == "relabel":
        for name, record in _load()["runs"].items():
            if "summary" in record:
                _store(name, relabel(record))
    else:
        _store()
    print("\n".join(_load().get("markdown", [])))
    return 0


if __name__ == "__main__":
    sys.exit(main())

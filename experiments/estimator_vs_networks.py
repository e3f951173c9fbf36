"""Issue [2/7]'s comparison rows (not CI): the geometric estimator against the networks.

Decided before any of it ran (this docstring was committed before the first command):

- **Data.** the datasets of ``docs/experiments/networks.md``, made by :mod:`experiments.archs`'s
  own code (``_pipeline``, ``_shards``): the synthetic default's frames
  (``pipelines/synthetic.yaml``: 80 frames, seed 0, 696x256 shards) in the drift geometry,
  labels ``[wode, misalignment_px, depth_error]``, 8 samples per frame for ``train`` / ``test``
  (504 / 136), a ``drift`` split of 16 truly drifted renders per test frame (272), uniform
  sampling; at the paper's ``d_thr`` 0.05 (``a16_paper_uniform``) and at the tolerance-derived
  per-DoF ``d_thr`` (``a16_tolerance_uniform``, 1 px rows, 2 % depth).
- **Networks.** CalQNet and correlation-centred, each trained on ``misalignment_px`` alone at
  both scales with that page's budget (``experiments.archs._config(label="misalignment_px")``:
  ``pipelines/train_small.yaml``, 8 epochs, 348x128 input, batch 16, lr 3e-4, seed 0, loader
  workers 0) by ``experiments.archs._fit`` (its run folders and keys), ``best.pt``
  evaluated on the ``drift`` split by ``calq-train eval`` (``experiments.archs._eval``) at its
  default tolerance of 1 px, with the decision sigma of its own ``test`` split (stored by fit).
- **Estimator.** ``calq-check eval`` on the same ``drift`` split of the same shards, at the
  shards' 696x256, LK matcher, no reference (the synthetic rig has no static row field),
  tolerance 1 px. Rows prior: the default 8 px at the tolerance scale; at the paper scale
  100 px, a bound of what that scale's drifts can do to rows (``|alpha|, |gamma| <= 0.075``
  rad: up to 73 px of rows from alpha and 33 px from gamma at the crop's edge, plus about 9 px
  of ``t_y`` parallax, full size, i.e. about 92 px at 696x256), and for reference also the
  default 8 px there.
- **Numbers**, per row, on the 272 ``drift`` samples, ``misalignment_px`` in full-size
  rectified pixels: sigma (std of prediction - truth) and Spearman; the estimator's over the
  samples it could estimate (enough matches), its count stated, and each network's also over
  those same samples; the tolerance rule at 1 px over all 272 (a sample the estimator could not
  estimate is *uncertain*): decided share, accuracy of the decided, and the right share
  (decided and right, over all 272).
- **What decides.** At each scale, the estimator *judges better* than a network when its right
  share is higher; it *measures better* when its sigma over the samples it estimated is below
  the network's sigma over the same samples. The headline is the tolerance scale's right
  share, estimator against the better of the two networks. Reported whatever it says.
- **Order and budget.** Tolerance scale first (the regime that matters), then paper; per scale
  the estimator, then CalQNet, then correlation-centred. Whatever does not fit about 60 minutes
  of wall time on the shared 2-core machine is not run, and the table says so.

``python -m experiments.estimator_vs_networks run [--scales tolerance paper] [--archs ...]``
generates, trains and evaluates what is missing (resumable: the networks experiment's fits are
reused where present), then writes ``experiments/estimator_vs_networks_results.json`` and prints
the table; ``... table`` makes the table of what is on disk, running nothing (what is missing is
listed as not run).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from experiments.archs import VISIBLE, _config, _eval, _fit, _load_state, _predictions, _shards
from experiments.comparisons import _f
from experiments.long import REPO, _commands, _now, _run

EXP = "runs/exp_estimator"
RESULTS = REPO / "experiments" / "estimator_vs_networks_results.json"
SCALES = ("tolerance", "paper")
ARCHS = ("calqnet", "correlation-centred")
TOLERANCE_PX = 1.0
# rows prior of the estimator per scale, pixels of the 696x256 shards (the docstring)
BANDS: dict[str, tuple[float, ...]] = {"tolerance": (8.0,), "paper": (100.0, 8.0)}
ESTIMATOR_CODE = ("calq_check/estimate.py", "calq_check/geometric.py", "calq_check/matching.py")


def _network_key(scale: str, arch: str) -> str:
    return f"{scale}-uniform-{arch}-{VISIBLE}"  # experiments.archs._row_key's form


def _estimator_dir(scale: str, band: float) -> str:
    return f"{EXP}/{scale}-lk-band{band:g}/eval_drift"


def run_estimator(shards: str, scale: str, band: float, log: list[dict[str, Any]]) -> str:
    """``calq-check eval`` on the drift split (resumable); its output folder."""
    out = _estimator_dir(scale, band)
    if not (REPO / out / "predictions.csv").is_file():
        argv = [sys.executable, "-m", "calq_check.cli_eval", "eval", "--shards", shards]
        argv += ["--split", "drift", "--out", out, "--matcher", "lk", "--band-px", f"{band:g}"]
        argv += ["--max-misalignment-px", f"{TOLERANCE_PX:g}", "--no-progress"]
        _run(argv, log)
    return out


def run_network(shards: str, scale: str, arch: str, state: dict[str, Any]) -> str:
    """Section 6's fit and the drift split's ``calq-train eval`` (both resumable); the eval's
    output folder."""
    key = _network_key(scale, arch)
    _fit(state, key, shards, arch, _config(label=VISIBLE))
    state = _load_state()  # _fit saved it merged with what is on disk
    row = state["rows"][key]
    out = f"{row['run']}/eval_drift"
    if not (REPO / out / "predictions.csv").is_file():
        _eval(state, key, "drift")
    return out


# -- numbers ------------------------------------------------------------------------------------


def _sigma_spearman(true: np.ndarray, pred: np.ndarray) -> tuple[float, float]:
    if true.size < 2:
        return math.nan, math.nan
    rho = float(stats.spearmanr(pred, true).statistic) if np.ptp(pred) > 0 else math.nan
    return float(np.std(pred - true)), rho


def row_numbers(out: str, estimated: np.ndarray | None) -> dict[str, Any]:
    """The numbers of one evaluation folder (``metrics.json``, ``predictions.csv``):
    ``estimated`` (n,) bool marks the samples the estimator estimated (None: this is it)."""
    metrics = json.loads((REPO / out / "metrics.json").read_text())
    true, pred = _predictions(REPO / out / "predictions.csv", VISIBLE)
    rule = metrics["tolerance_rule"]["labels"][VISIBLE]
    ok = np.isfinite(pred) if estimated is None else estimated
    sigma, rho = _sigma_spearman(true[ok], pred[ok])
    right = rule["accuracy"] * rule["decided"] if rule["decided"] else 0
    numbers = {
        "n": int(true.size),
        "spread": float(np.std(true)),
        "sigma": metrics["labels"][VISIBLE]["sigma"],
        "spearman": metrics["labels"][VISIBLE]["spearman"],
        "n_estimated": int(np.sum(ok)),
        "sigma_on_estimated": sigma,
        "spearman_on_estimated": rho,
        "decided_share": rule["decided_share"],
        "accuracy": rule["accuracy"],
        "right_share": right / true.size if true.size else math.nan,
        "tolerance": rule["tolerance"],
    }
    for key in ("matches", "ms_per_sample", "method", "samples", "not_estimated"):
        if key in metrics:
            numbers[key] = metrics[key]
    return numbers


def _same_samples(a: str, b: str) -> None:
    """Refuse two evaluations unless they list the same frames with the same true labels (to
    float32: the network's loader carries the label as float32)."""
    ta, _ = _predictions(REPO / a / "predictions.csv", VISIBLE)
    tb, _ = _predictions(REPO / b / "predictions.csv", VISIBLE)
    fa, fb = (_frames(REPO / p / "predictions.csv") for p in (a, b))
    if fa != fb or not np.allclose(ta, tb, rtol=1e-6, atol=0.0):
        raise SystemExit(f"{a} and {b} are not the same samples (frames or true labels differ)")


def _frames(path: Path) -> list[str]:
    with path.open() as fh:
        return [row["frame_id"] for row in csv.DictReader(fh)]


def decide(rows: dict[str, dict[str, Any]], scale: str) -> dict[str, Any]:
    """The docstring's rule at ``scale``: per network, whether the primary estimator row judges
    better (right share) and measures better (sigma on the samples it estimated)."""
    est = rows.get(f"{scale}/estimator band {BANDS[scale][0]:g}")
    out: dict[str, Any] = {}
    if est is None:
        return out
    for arch in ARCHS:
        net = rows.get(f"{scale}/{arch}")
        if net is None:
            continue
        out[arch] = {
            "judges_better": est["right_share"] > net["right_share"],
            "measures_better": est["sigma_on_estimated"] < net["sigma_on_estimated"],
        }
    return out


# -- the run ------------------------------------------------------------------------------------


def _machine() -> dict[str, Any]:
    model = platform.processor() or "unknown"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [ln.split(":", 1)[1].strip() for ln in cpuinfo.read_text().splitlines()
                 if ln.startswith("model name")]  # fmt: skip
        model = names[0] if names else model
    return {"cpu": model, "cores": os.cpu_count(), "load_avg": list(os.getloadavg())}


def _code_state() -> dict[str, Any]:
    """The commit and the estimator's files as run (their sha256, and whether they differ from
    the commit: others edit them in the same working tree)."""
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=False
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "diff", "--name-only", "HEAD", "--", *ESTIMATOR_CODE],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    ).stdout.split()
    files = {p: hashlib.sha256((REPO / p).read_bytes()).hexdigest()[:12] for p in ESTIMATOR_CODE}
    return {"commit": head, "estimator_files": files, "differ_from_commit": dirty}


def _scale_rows(scale: str, args: argparse.Namespace, record: dict[str, Any]) -> None:
    """The rows of one scale into ``record``; with ``args.what == "table"`` only from what is
    on disk (what is missing is listed as not run)."""
    fresh = args.what == "run"
    shards = f"data/shards/a16_{scale}_uniform"  # experiments.archs._shards's folder
    if fresh:
        shards = _shards(scale, "uniform", record["commands"])
    elif not (REPO / shards / "manifest.json").is_file():
        record["not_run"].append(f"{scale}: every row")
        return
    primary = None
    for band in BANDS[scale]:
        out = _estimator_dir(scale, band)
        if fresh:
            run_estimator(shards, scale, band, record["commands"])
        elif not (REPO / out / "predictions.csv").is_file():
            record["not_run"].append(f"{scale}: the estimator at {band:g} px")
            continue
        record["rows"][f"{scale}/estimator band {band:g}"] = row_numbers(out, None)
        primary = primary or out
    if primary is None:
        return
    _, est_pred = _predictions(REPO / primary / "predictions.csv", VISIBLE)
    for arch in ARCHS:
        out = f"runs/exp_archs/{_network_key(scale, arch)}/eval_drift"  # _fit's run folder
        if fresh and arch in args.archs:
            out = run_network(shards, scale, arch, _load_state())
        if not (REPO / out / "predictions.csv").is_file():
            record["not_run"].append(f"{scale}: {arch}")
            continue
        _same_samples(primary, out)
        record["rows"][f"{scale}/{arch}"] = row_numbers(out, np.isfinite(est_pred))
    record.setdefault("decisions", {})[scale] = decide(record["rows"], scale)


def run(args: argparse.Namespace) -> None:
    """``run``: generate, train and evaluate what is missing, then the table; ``table``: the
    table of what is on disk. The commands of earlier runs (this file's, and experiments.archs's
    state for the fits) are kept."""
    record: dict[str, Any] = {"date": _now(), "machine": _machine(), "code": _code_state()}
    old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    if args.what == "table" and "machine" in old:
        record["machine"] = old["machine"]  # where the rows ran, not where the table is made
    record["commands"], record["rows"], record["not_run"] = old.get("commands", []), {}, []
    for scale in SCALES:
        if scale not in args.scales:
            record["not_run"] += [f"{scale}: every row"]
            continue
        _scale_rows(scale, args, record)
        arch_commands = _load_state()["commands"]
        record["commands"] += [c for c in arch_commands if c not in record["commands"]]
        _write(record)
    print("\n".join(markdown(record)))


def _write(record: dict[str, Any]) -> None:
    record["markdown"] = markdown(record)
    RESULTS.write_text(json.dumps(record, indent=1) + "\n")


# -- the table ----------------------------------------------------------------------------------


def _row_line(key: str, r: dict[str, Any]) -> str:
    scale, method = key.split("/", 1)
    matches = r.get("matches", {}).get("median")
    ms = r.get("ms_per_sample")
    return (
        f"| {scale} | {method} | {r['n_estimated']}/{r['n']} | {_f(r['spread'])} | "
        f"{_f(r['sigma'])} | {_f(r['spearman'])} | {_f(r['sigma_on_estimated'])} | "
        f"{_f(r['spearman_on_estimated'])} | {_f(r['decided_share'], '.2f')} | "
        f"{_f(r['accuracy'])} | {_f(r['right_share'])} | "
        f"{'' if matches is None else f'{matches:.0f}'} | {'' if ms is None else f'{ms:.0f}'} |"
    )


def markdown(r: dict[str, Any]) -> list[str]:
    lines = [
        "| d_thr | method | estimated / samples | spread | sigma | Spearman | sigma on the "
        "estimator's samples | Spearman there | decided share | accuracy of decided | right "
        "share | matches (median) | ms/sample |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [_row_line(k, v) for k, v in r["rows"].items()]
    lines += [""]
    for scale, d in r.get("decisions", {}).items():
        for arch, v in d.items():
            judges = "judges" if v["judges_better"] else "does not judge"
            measures = "measures" if v["measures_better"] else "does not measure"
            lines.append(f"- {scale}: the estimator {judges} better than {arch}; it {measures} "
                         "better.")  # fmt: skip
    if r.get("not_run"):
        lines += ["", "Not run: " + "; ".join(r["not_run"]) + "."]
    m = r["machine"]
    lines += ["", f"Machine: {m['cpu']}, {m['cores']} cores, load {m['load_avg']}."]
    lines += ["", *_commands(r)]
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.estimator_vs_networks", description=__doc__
    )
    ap.add_argument("what", choices=("run", "table"))
    ap.add_argument("--scales", nargs="+", default=list(SCALES), choices=SCALES)
    ap.add_argument("--archs", nargs="+", default=list(ARCHS), choices=ARCHS)
    args = ap.parse_args(argv)
    run(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Issue [3/7] section 3 (not CI): networks and the estimator on real drifted frames.

The protocol, decided before the first command, is ``docs/experiments/real_frames.md``'s
first section; this module runs it and writes its result section.

``python -m experiments.real_frames run [--scales tolerance paper]`` generates, trains and
evaluates what is missing in the protocol's order (resumable), stopping at the time box;
``... table`` rebuilds the result of what is on disk, running nothing (what is missing is
listed as not run).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from experiments.archs import _epochs_done, _predictions
from experiments.comparisons import TOLERANCE_D_THR, _f, _write_yaml
from experiments.estimator_vs_networks import _frames, _machine, row_numbers
from experiments.long import REPO, _now, _run, _tool, shown_command

EXP = "runs/exp_real"
RESULTS = REPO / "experiments" / "real_frames_results.json"
DOC = REPO / "docs" / "experiments" / "real_frames.md"
RESULT_HEADING = "## Result"
SIZE = [348, 128]
EPOCHS = 6  # with 256 samples per epoch: the 1536 of the protocol
LABEL = "misalignment_px"
SCALES = ("tolerance", "paper")
ARCHS = ("calqnet", "correlation-centred", "left-only")
TRAIN_SETS: dict[str, tuple[str, ...]] = {"S": ("syn",), "K": ("k1",), "S+K": ("syn", "k1")}
TESTS = (("syn", "drift"), ("k2", "test"), ("eu", "test"))
BANDS = {"tolerance": 8.0, "paper": 50.0}  # rows prior, px of the 348x128 shards
DEADLINE = dt.datetime(2026, 12, 22, 15, 42, tzinfo=dt.UTC)  # the second run's time box
SHARED = REPO.parent / "shared" / "data"
# name: (pipeline, data root or None, the paper's d_thr); the tolerance d_thr is the
# pipeline's own (synthetic: its comment's, TOLERANCE_D_THR)
DATASETS: dict[str, tuple[str, Path | None, float]] = {
    "syn": ("synthetic", None, 0.05),
    "k1": ("kitti_odometry_1", SHARED / "kitti_odometry", 0.05),
    "k2": ("kitti_odometry_2", SHARED / "kitti_odometry", 0.05),
    "eu": ("euroc_v101_stream", SHARED / "euroc_stream", 0.025),
}
BOOTSTRAP = 1000


def _pipeline(name: str, scale: str) -> str:
    recipe, root, paper = DATASETS[name]
    data = yaml.safe_load((REPO / "pipelines" / f"{recipe}.yaml").read_text())
    if root is not None:
        data["source"]["root"] = str(root)
    if scale == "paper":
        data["d_thr"] = paper
    elif name == "syn":
        data["d_thr"] = list(TOLERANCE_D_THR)
    data.update(name=f"real_{name}_{scale}", output_size=SIZE, samples_per_frame=8)
    data["labels"] = ["wode", "misalignment_px", "depth_error"]
    if name == "syn":
        data["drift_split"] = {"samples_per_frame": 8}
    return _write_yaml(REPO / EXP / f"pipeline_{name}_{scale}.yaml", data)


def _shards(name: str, scale: str, log: list[dict[str, Any]]) -> str:
    out = f"data/shards/real_{name}_{scale}"
    if not (REPO / out / "manifest.json").is_file():
        argv = [_tool("calq-datagen"), "generate", _pipeline(name, scale), "--out", out]
        _run([*argv, "--no-progress", "--workers", "2", "--overwrite"], log)
    return out


def _config(union: bool) -> str:
    data = yaml.safe_load((REPO / "pipelines" / "train_small.yaml").read_text())
    data.update(labels=[LABEL], input_size=SIZE, epochs=EPOCHS, workers=0, grayscale=True)
    data["max_train_samples"] = 128 if union else 256
    return _write_yaml(REPO / EXP / f"train_{'union' if union else 'single'}.yaml", data)


def _fitted(run_dir: str) -> bool:
    return (REPO / run_dir / "best.pt").is_file() and _epochs_done(run_dir) >= EPOCHS


def _fit(scale: str, arch: str, train: str, log: list[dict[str, Any]]) -> str:
    run_dir = f"{EXP}/{scale}-{arch}-{train}"
    if not _fitted(run_dir):
        argv = [_tool("calq-train"), "fit"]
        for name in TRAIN_SETS[train]:
            argv += ["--shards", f"data/shards/real_{name}_{scale}"]
        argv += ["--config", _config(len(TRAIN_SETS[train]) > 1), "--arch", arch]
        argv += ["--out", run_dir, "--no-progress"]
        argv.append("--resume" if (REPO / run_dir / "last.pt").is_file() else "--overwrite")
        _run(argv, log)
    return run_dir


def _eval_dir(owner: str, test: str) -> str:
    return f"{owner}/eval_{test}"


def _evaluate(owner: str, scale: str, test: str, split: str, log: list[dict[str, Any]]) -> str:
    """``calq-train eval`` of a run folder, or the estimator when ``owner`` is its folder."""
    out, shards = _eval_dir(owner, test), f"data/shards/real_{test}_{scale}"
    if (REPO / out / "predictions.csv").is_file():
        return out
    if owner.endswith("estimator"):
        argv = [_tool("calq-check"), "eval", "--shards", shards, "--split", split, "--out", out]
        argv += ["--matcher", "lk", "--band-px", f"{BANDS[scale]:g}", "--no-progress"]
    else:
        argv = [_tool("calq-train"), "eval", "--checkpoint", f"{owner}/best.pt"]
        argv += ["--shards", shards, "--split", split, "--out", out]
    _run(argv, log)
    return out


# -- numbers ------------------------------------------------------------------------------------


def _errors(out: str) -> tuple[list[str], np.ndarray, np.ndarray]:
    true, pred = _predictions(REPO / out / "predictions.csv", LABEL)
    return _frames(REPO / out / "predictions.csv"), true, pred


def sigma_difference_se(err_a: np.ndarray, err_b: np.ndarray, n: int = BOOTSTRAP) -> float:
    """Bootstrap standard error of ``std(err_b) - std(err_a)`` over the same samples (the
    samples where both are finite), resampled together (seed 0)."""
    ok = np.isfinite(err_a) & np.isfinite(err_b)
    a, b = err_a[ok], err_b[ok]
    if a.size < 3:
        return math.nan
    rng = np.random.default_rng(0)
    idx = rng.integers(0, a.size, (n, a.size))
    return float(np.std(np.std(b[idx], axis=1) - np.std(a[idx], axis=1)))


def compare(out_a: str, out_b: str) -> dict[str, Any]:
    """Sigma of ``b`` minus sigma of ``a`` on the samples both estimated, its bootstrap SE, and
    whether it exceeds twice that (the protocol's noise rule)."""
    fa, ta, pa = _errors(out_a)
    fb, tb, pb = _errors(out_b)
    if fa != fb or not np.allclose(ta, tb, rtol=1e-5, atol=1e-6):
        raise SystemExit(f"{out_a} and {out_b} are not the same samples")
    ea, eb = pa - ta, pb - tb
    ok = np.isfinite(ea) & np.isfinite(eb)
    diff = float(np.std(eb[ok]) - np.std(ea[ok])) if ok.sum() >= 2 else math.nan
    se = sigma_difference_se(ea, eb)
    return {"diff": diff, "se": se, "beyond_noise": bool(abs(diff) > 2 * se), "n": int(ok.sum())}


# -- the run ------------------------------------------------------------------------------------


def _steps(scale: str) -> list[tuple[str, Any]]:
    """The protocol's order at one scale: (kind, argument) pairs."""
    steps: list[tuple[str, Any]] = [("shards", name) for name in DATASETS]
    steps += [("estimator", None)]
    steps += [("network", (arch, train)) for arch in ARCHS for train in TRAIN_SETS]
    return steps


def _do(kind: str, arg: Any, scale: str, record: dict[str, Any]) -> None:
    log = record["commands"]
    if kind == "shards":
        _shards(arg, scale, log)
        return
    owner = f"{EXP}/{scale}-estimator"
    if kind == "network":
        arch, train = arg
        owner = _fit(scale, arch, train, log)
    for test, split in TESTS:
        _evaluate(owner, scale, test, split, log)


def run(args: argparse.Namespace) -> None:
    record = _load()
    for scale in args.scales:
        for kind, arg in _steps(scale):
            if args.what == "run" and dt.datetime.now(dt.UTC) < DEADLINE:
                _do(kind, arg, scale, record)
                _save(record)
    _tabulate(record)
    _save(record)
    _write_doc(record)
    print("\n".join(record["markdown"]))


def _load() -> dict[str, Any]:
    old = json.loads(RESULTS.read_text()) if RESULTS.is_file() else {}
    return {"commands": old.get("commands", []), "machine": old.get("machine", _machine())}


def _save(record: dict[str, Any]) -> None:
    record["date"] = _now()
    RESULTS.write_text(json.dumps(record, indent=1) + "\n")


def _tabulate(record: dict[str, Any]) -> None:
    """Every row on disk, the comparisons of the protocol, and what did not run."""
    rows: dict[str, Any] = {}
    not_run: list[str] = []
    comparisons: dict[str, Any] = {}
    for scale in SCALES:
        est = f"{EXP}/{scale}-estimator"
        for test, _ in TESTS:
            owners = {"estimator": est} | {
                f"{arch} {train}": f"{EXP}/{scale}-{arch}-{train}"
                for arch in ARCHS
                for train in TRAIN_SETS
            }
            for method, owner in owners.items():
                out = _eval_dir(owner, test)
                key = f"{scale}/{test}/{method}"
                if not (REPO / out / "predictions.csv").is_file():
                    not_run.append(key)
                    continue
                rows[key] = row_numbers(out, None)
                if method != "estimator" and f"{scale}/{test}/estimator" in rows:
                    comparisons[f"{key} - estimator"] = compare(_eval_dir(est, test), out)
                arch, _, train = method.partition(" ")
                base = f"{scale}/{test}/{arch} S"
                if train in ("K", "S+K") and base in rows:
                    s_out = _eval_dir(f"{EXP}/{scale}-{arch}-S", test)
                    comparisons[f"{key} - {arch} S"] = compare(s_out, out)
    record.update(rows=rows, comparisons=comparisons, not_run=not_run)
    record["markdown"] = markdown(record)


# -- the table ----------------------------------------------------------------------------------


def _row_line(key: str, r: dict[str, Any], comparisons: dict[str, Any]) -> str:
    scale, test, method = key.split("/", 2)
    c = comparisons.get(f"{key} - estimator")
    against = ""
    if c is not None:
        against = f"{c['diff']:+.3f} ± {c['se']:.3f}" + (" *" if c["beyond_noise"] else "")
    return (
        f"| {scale} | {test} | {method} | {r['n_estimated']}/{r['n']} | {_f(r['spread'])} | "
        f"{_f(r['sigma_on_estimated'])} | {_f(r['spearman_on_estimated'])} | "
        f"{_f(r['decided_share'], '.2f')} | {_f(r['accuracy'])} | {_f(r['right_share'])} | "
        f"{against} |"
    )


def markdown(record: dict[str, Any]) -> list[str]:
    lines = [
        "| d_thr | test set | method (training set) | estimated / samples | spread | sigma | "
        "Spearman | decided share | accuracy of decided | right share | sigma - estimator's "
        "(± bootstrap SE; * beyond 2 SE) |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    comps = record.get("comparisons", {})
    lines += [_row_line(k, v, comps) for k, v in record.get("rows", {}).items()]
    real = {k: v for k, v in comps.items() if not k.endswith("- estimator")}
    if real:
        lines += ["", "Real frames in training against the synthetic set alone (sigma difference):"]
        for key, c in real.items():
            mark = "beyond its noise" if c["beyond_noise"] else "within its noise"
            lines.append(f"- {key}: {c['diff']:+.3f} ± {c['se']:.3f} px, {mark}")
    if record.get("not_run"):
        lines += ["", f"Not run ({len(record['not_run'])}): " + "; ".join(record["not_run"]) + "."]
    m = record["machine"]
    lines += ["", f"Machine: {m['cpu']}, {m['cores']} cores, load {m['load_avg']}.", "", "```"]
    lines += [
        f"{shown_command(c['command'])}    # {c['seconds']:.0f} s" for c in record["commands"]
    ]
    return [*lines, "```"]


def _write_doc(record: dict[str, Any]) -> None:
    """Replace the result section of the protocol's page (the protocol above it stays)."""
    text = DOC.read_text()
    head = text.split(f"\n{RESULT_HEADING}", 1)[0].rstrip("\n")
    body = [f"{RESULT_HEADING} ({record['date']}, `python -m experiments.real_frames table`)", ""]
    DOC.write_text(head + "\n\n" + "\n".join([*body, *record["markdown"]]) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.real_frames", description=__doc__)
    ap.add_argument("what", choices=("run", "table"))
    ap.add_argument("--scales", nargs="+", default=list(SCALES), choices=SCALES)
    run(ap.parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

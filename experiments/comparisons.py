"""Comparison experiments (not CI), decided before they are run and reported whatever they say.

Each subcommand builds its datasets and runs with calq's own verbs, the same data and the same
budget for every row, times the commands, and stores the table in
``experiments/long_results.json``; the write-ups are ``docs/experiments/training_geometry.md`` and
``docs/experiments/three_labels.md``.

- ``python -m experiments.comparisons geometry``: issue 14's table. The synthetic default's frames
  (``pipelines/synthetic.yaml``: 80 frames, 8 samples per frame, seed 0) made twice, in the
  paper's re-rectification geometry and in the drift geometry, each with its own ``test``
  split and the same ``drift`` split (the test frames rendered with the right camera truly
  drifted, rectified with the stored calibration). On each, CalQNet (Siamese) and the
  left-only network, trained with ``pipelines/train_small.yaml`` (8 epochs, 348x128 input,
  seed 0); every model evaluated on its own geometry's ``test`` split and on the ``drift``
  split. Decided in advance: the number that decides is the WODE sigma on the ``drift`` split
  of the two Siamese models; the drift geometry becomes the shipped default if its sigma there
  is not larger than the paper geometry's. Plus ``calq-datagen audit`` of both datasets.
- ``python -m experiments.comparisons labels``: issue 15's run. CalQNet with the three labels
  ``[wode, misalignment_px, depth_error]`` (one output each, threshold-normalised, weights 1),
  same budget, on a drift-geometry dataset of the same frames whose ``d_thr`` is the per-DoF
  vector that ``calq-datagen threshold`` derives for the synthetic rig from the default
  tolerances (1 px vertical misalignment, 2 % depth error; ``TOLERANCE_D_THR``). At the paper's
  ``d_thr`` 0.05 the harm labels saturate (a median depth error of infinity at ``d = d_thr``:
  the disparities change sign), so they cannot be normalised by their threshold value there.
  Reported: sigma per label on ``test`` and ``drift``, and the three-way rule's accuracy at the
  default tolerances.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from calq_datagen.shards.schema import GEOMETRIES, TRAINABLE_LABELS
from experiments.long import REPO, _commands, _load, _now, _run, _store, _tool

EXP = "runs/experiments"
ARCHS = ("calqnet", "left-only")
LABELS = TRAINABLE_LABELS  # wode, misalignment_px, depth_error
# calq-datagen threshold --calib data/synthetic/2011_09_26/calib_cam_to_cam.txt
#   --max-misalignment-px 1.0 --max-depth-error 0.02   (drift geometry)
TOLERANCE_D_THR = [0.01045, 0.01444, 0.02975, 0.001001, 0.0003701, 0.002495]


def _write_yaml(path: Path, data: dict[str, Any]) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return str(path.relative_to(REPO))


def _pipeline(name: str, geometry: str, samples_per_frame: int, d_thr: Any = None) -> str:
    """The synthetic default with ``geometry``, the three labels and a drift split."""
    data = yaml.safe_load((REPO / "pipelines" / "synthetic.yaml").read_text())
    data["name"] = name
    data["geometry"] = geometry
    if d_thr is not None:
        data["d_thr"] = d_thr
    data["labels"] = list(LABELS)
    data["samples_per_frame"] = samples_per_frame
    data["drift_split"] = {"samples_per_frame": samples_per_frame}
    return _write_yaml(REPO / EXP / f"pipeline_{name}.yaml", data)


def _train_config(labels: tuple[str, ...], epochs: int | None) -> str:
    data = yaml.safe_load((REPO / "pipelines" / "train_small.yaml").read_text())
    data["labels"] = list(labels)
    if epochs:
        data["epochs"] = epochs
    return _write_yaml(REPO / EXP / f"train_{len(labels)}labels.yaml", data)


def _dataset(
    geometry: str, args: argparse.Namespace, log: list[dict[str, Any]], d_thr: Any = None
) -> str:
    name = f"exp_{geometry}" if d_thr is None else f"exp_{geometry}_tolerance"
    shards = f"data/shards/{name}"
    pipeline = _pipeline(name, geometry, args.samples_per_frame, d_thr)
    cmd = [_tool("calq-datagen"), "generate", pipeline]
    _run([*cmd, "--out", shards, "--workers", str(args.workers), "--no-progress"], log)
    return shards


def _fit_eval(
    shards: str, arch: str, config: str, name: str, log: list[dict[str, Any]]
) -> dict[str, Any]:
    run_dir = f"{EXP}/{name}"
    fit = [_tool("calq-train"), "fit", "--shards", shards, "--config", config, "--arch", arch]
    fit += ["--out", run_dir, "--no-progress"]
    if (REPO / run_dir / "last.pt").exists():
        fit.append("--resume")
    _run(fit, log)
    out = {}
    for split in ("test", "drift"):
        ev_dir = f"{run_dir}/eval_{split}"
        ev = [_tool("calq-train"), "eval", "--checkpoint", f"{run_dir}/best.pt"]
        _run([*ev, "--shards", shards, "--split", split, "--out", ev_dir], log)
        out[split] = json.loads((REPO / ev_dir / "metrics.json").read_text())
    return out


def _audit(shards: str, log: list[dict[str, Any]]) -> dict[str, Any]:
    """``calq-datagen audit`` of the ``test`` split (its JSON and its plot kept beside the runs)."""
    name = Path(shards).name
    argv = [_tool("calq-datagen"), "audit", "--shards", shards, "--split", "test", "--json"]
    argv += ["--plot", f"{EXP}/audit_{name}.png"]
    shown = " ".join(shlex.quote(a) for a in argv)
    print(f"$ {shown}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(argv, cwd=REPO, check=True, capture_output=True, text=True)
    log.append({"command": shown, "seconds": round(time.perf_counter() - t0, 1)})
    (REPO / EXP / f"audit_{name}.json").write_text(done.stdout)
    return dict(json.loads(done.stdout))


def _label_metrics(m: dict[str, Any], label: str) -> dict[str, Any]:
    per = m.get("labels", {})
    return per.get(label, m if label == "wode" else {})


def _f(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None else format(v, spec)


def geometry_markdown(r: dict[str, Any]) -> list[str]:
    lines = [f"### Training geometry: paper against drift (`geometry`, {r['date']})", ""]
    lines += _commands(r)
    lines += [
        "| training geometry | arch | sigma own test | sigma drift split | Spearman drift split |",
        "|---|---|---:|---:|---:|",
    ]
    for row in r["rows"]:
        t, d = _label_metrics(row["test"], "wode"), _label_metrics(row["drift"], "wode")
        lines.append(
            f"| {row['geometry']} | {row['arch']} | {_f(t.get('sigma'))} | "
            f"{_f(d.get('sigma'))} | {_f(d.get('spearman'))} |"
        )
    return [*lines, "", *_decision(r["rows"]), "", *audit_markdown(r["audit"])]


def _decision(rows: list[dict[str, Any]]) -> list[str]:
    """The rule decided before the run: drift becomes the default if its Siamese network's WODE
    sigma on the drift split is not larger than the paper-trained one's."""
    sigma = {
        row["geometry"]: _label_metrics(row["drift"], "wode").get("sigma")
        for row in rows
        if row["arch"] == "calqnet"
    }
    paper, drift = sigma.get("paper"), sigma.get("drift")
    if paper is None or drift is None:
        return []
    verdict = "becomes" if drift <= paper else "does not become"
    return [
        f"Decided before the run: the drift geometry becomes the shipped default if the "
        f"drift-trained Siamese network's sigma on the drift split is not larger than the "
        f"paper-trained one's. Drift {drift:.3f}, paper {paper:.3f}: the drift geometry "
        f"{verdict} the default."
    ]


def audit_markdown(audits: dict[str, Any]) -> list[str]:
    """`calq-datagen audit` of each dataset's ``test`` split: per nuisance its range and
    Spearman with each label; per label the nuisance-only sigma beside the spread."""
    lines = ["`calq-datagen audit` of each dataset's `test` split:", ""]
    for geometry, a in audits.items():
        labels = a["labels"]
        lines += [f"{geometry} geometry ({a['n']} samples):", ""]
        lines += ["| nuisance | unit | min | median | max | " + " | ".join(labels) + " |"]
        lines += ["|---|---|---:|---:|---:|" + "---:|" * len(labels)]
        for name, n in a["nuisances"].items():
            rs = [(n["spearman"].get(k) or {}).get("r") for k in labels]
            lines.append(
                f"| {name} | {n['unit']} | {_f(n['min'], '.4g')} | {_f(n['median'], '.4g')} | "
                f"{_f(n['max'], '.4g')} | " + " | ".join(_f(v, "+.2f") for v in rs) + " |"
            )
        lines += ["", "| label | spread | sigma from nuisances | regressor | verdict |"]
        lines += ["|---|---:|---:|---|---|"]
        for k, f in a["fits"].items():
            lines.append(
                f"| {k} | {_f(f['spread'], '.4g')} | {_f(f['sigma'], '.4g')} | {f['best']} | "
                f"{f['verdict']} |"
            )
        lines.append("")
    return lines


def run_geometry(args: argparse.Namespace) -> dict[str, Any]:
    log: list[dict[str, Any]] = []
    config = _train_config(("wode",), args.epochs)
    rows, audits = [], {}
    for geometry in GEOMETRIES:
        shards = _dataset(geometry, args, log)
        audits[geometry] = _audit(shards, log)
        for arch in ARCHS:
            ev = _fit_eval(shards, arch, config, f"{geometry}-{arch}", log)
            rows.append({"geometry": geometry, "arch": arch, **ev})
    record = {"date": _now(), "commands": log, "rows": rows, "audit": audits}
    record["table_markdown"] = geometry_markdown(record)
    return record


def labels_markdown(r: dict[str, Any]) -> list[str]:
    lines = [f"### Three labels on the drift geometry (`labels`, {r['date']})", ""]
    lines += [f"`d_thr` {TOLERANCE_D_THR} (from `calq-datagen threshold` at 1 px, 2 %).", ""]
    lines += _commands(r)
    lines += ["| label | sigma test | Spearman test | sigma drift | Spearman drift |"]
    lines += ["|---|---:|---:|---:|---:|"]
    for label in LABELS:
        t = _label_metrics(r["eval"]["test"], label)
        d = _label_metrics(r["eval"]["drift"], label)
        lines.append(
            f"| {label} | {_f(t.get('sigma'), '.4g')} | {_f(t.get('spearman'))} | "
            f"{_f(d.get('sigma'), '.4g')} | {_f(d.get('spearman'))} |"
        )
    lines += ["", "The three-way rule at the default tolerances (positive = recalibrate):", ""]
    lines += ["| split | label | tolerance | decided share | accuracy | precision | recall |"]
    lines += ["|---|---|---:|---:|---:|---:|---:|"]
    for split in ("test", "drift"):
        rule = r["eval"][split].get("tolerance_rule") or {}
        rows = {**rule.get("labels", {}), "overall": rule.get("overall", {})}
        for label, m in rows.items():
            lines.append(
                f"| {split} | {label} | {_f(m.get('tolerance'), '.3g')} | "
                f"{_f(m.get('decided_share'), '.2f')} | {_f(m.get('accuracy'))} | "
                f"{_f(m.get('precision'))} | {_f(m.get('recall'))} |"
            )
    return [*lines, ""]


def run_labels(args: argparse.Namespace) -> dict[str, Any]:
    log: list[dict[str, Any]] = []
    shards = _dataset("drift", args, log, TOLERANCE_D_THR)
    config = _train_config(LABELS, args.epochs)
    ev = _fit_eval(shards, "calqnet", config, "drift-calqnet-3labels", log)
    record = {"date": _now(), "commands": log, "eval": ev}
    record["table_markdown"] = labels_markdown(record)
    return record


def rerender() -> None:
    """Rewrite the stored experiments' tables with the current markdown functions."""
    results = _load()
    for name, render in (
        ("experiment_geometry", geometry_markdown),
        ("experiment_labels", labels_markdown),
    ):
        if name in results["runs"]:
            results["runs"][name]["table_markdown"] = render(results["runs"][name])
            _store(name, results["runs"][name])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.comparisons", description=__doc__)
    ap.add_argument("experiment", choices=("geometry", "labels", "report"))
    ap.add_argument("--samples-per-frame", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=None, help="override train_small's 8")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    if args.experiment == "report":
        rerender()
        print("\n".join(_load()["markdown"]))
        return 0
    run = {"geometry": run_geometry, "labels": run_labels}[args.experiment]
    _store(f"experiment_{args.experiment}", run(args))
    print("\n".join(_load()["markdown"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

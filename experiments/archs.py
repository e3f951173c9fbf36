"""Issue 16's comparison (not CI): networks, label sampling and many-frame decisions.

Decided before any of it ran (this docstring was committed before the first fit):

- **Data.** The synthetic default's frames (``pipelines/synthetic.yaml``: 80 frames, seed 0,
  696x256 shards) in the drift geometry, labels ``[wode, misalignment_px, depth_error]``, 8
  samples per frame for ``train`` / ``test``, a ``drift`` split of 16 truly drifted renders per
  test frame. Two scales: the paper's ``d_thr`` 0.05 and the tolerance-derived per-DoF
  ``d_thr`` (``TOLERANCE_D_THR``: 1 px vertical misalignment, 2 % depth error). Two samplings:
  ``uniform`` (the paper's) and ``balanced`` (``sampling: balanced``, which draws the
  ``train`` / ``seen`` disturbances only, so that ``test``, ``drift`` and ``sequence`` are the
  same samples in both datasets of a scale).
- **Budget.** ``pipelines/train_small.yaml`` for every row: 8 epochs, 348x128 input, batch 16,
  lr 3e-4, seed 0, the label ``wode`` alone, loader workers 0 (no process competes with the
  two cores). ``best.pt`` (lowest test loss) is evaluated.
- **Rows.** calqnet, correlation and early-fusion on ``uniform`` at both scales; then, at each
  scale, the architecture with the lowest WODE sigma on the ``drift`` split trained on
  ``balanced``.
- **What decides.**
  (a) The correlation network meets the goal at a scale when its ``drift`` sigma is at most
  0.75 times CalQNet's there, and the absolute goal when it is at most 0.10.
  (b) Balanced sampling helps when the ``drift`` split's high-bin RMSE (true wode >= 1, the
  "recalibrate" side) is lower than uniform's, and its low-bin RMSE (wode < 1) is not larger
  than uniform's by more than two bootstrap standard errors of that difference (1000
  resamples of the drift samples, seed 0). If it helps at the paper scale it becomes the
  recommended sampling in the README; ``uniform`` stays the pipelines' default (the paper's).
  (c) The k-frame table: the best paper-scale uniform model on a ``sequence`` split of the
  same frames (groups of 10 consecutive unseen frames, one drift each), ``eval --frames``
  for k = 1, 3, 5, 10.
  (d) Input size, at the tolerance scale: the correlation network trained again at the shards'
  696x256 (same epochs); a size "detects" the small regime when its ``drift`` Spearman is at
  least 0.5.
  (e) Added after the first two uniform rows (paper scale, calqnet and correlation) had shown
  no learning of ``wode`` and before any other result: a probe of those shards
  (phase correlation of the drift split's pairs) shows large vertical offsets (tens of pixels
  at 696x256, following the rotations), while ``wode`` is dominated by the translations across
  the baseline, which in the drift geometry move the right image only by parallax (about a
  pixel at 348x128 for 5 cm at 10 m). So, at the paper scale only, the three networks are
  also trained on ``misalignment_px`` alone (same budget), to tell whether they learn the
  signal the images do show; the number read is its ``drift`` sigma against its spread. The
  k-frame table (c) is also made for the best of these.

  (f) Added with (e), before it ran: what the images hold at each input size, without
  learning. On each scale's ``drift`` split, SIFT ``e_epi`` (method section 6) of every pair
  at 696x256 and area-downscaled to 348x128, in full-size pixels; its Spearman with the true
  ``misalignment_px``. A size holds a detectable signal for a classical matcher when that
  Spearman is at least 0.5.

  (g) Added after (e) had run (CalQNet learnt ``misalignment_px``, 5.1 px against a 21 px
  spread, while the correlation network and every ``wode`` row learnt nothing): (d) is not
  run, since a network that learns nothing at 348x128 on the paper scale's visible label
  cannot tell what input size the small regime needs. Instead CalQNet on ``misalignment_px``
  at the tolerance scale, 348x128, same budget; the small regime is detectable at that size
  when its ``drift`` Spearman is at least 0.5.

  (h) Exploratory, added after every row above had run and after a probe found the trained
  correlation volume peaking at ``dy = 0`` for all 128 probed drift pairs: the
  ``correlation-centred`` network, the same one with its matching features centred per
  channel over the image before the cosine (so that the similarity reads local structure,
  not each channel's image-wide offset). One run on ``misalignment_px`` at the paper scale,
  same budget; it meets the 25 % goal if its ``drift`` sigma is at most 0.75 times CalQNet's
  5.60 px, i.e. 4.20 px. Reported whatever it says.

``python -m experiments.archs fit`` trains what is missing (resumable), ``... eval`` evaluates
every trained row with the current ``calq-train eval`` and stores the table in
``experiments/long_results.json`` (written up in ``docs/experiments/networks.md``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from calq_datagen.shards.schema import SAMPLINGS
from experiments.comparisons import LABELS, TOLERANCE_D_THR, _f, _write_yaml
from experiments.long import REPO, _commands, _load, _now, _run, _store, _tool
from experiments.probes import detectability, label_structure

EXP = "runs/exp_archs"
STATE = REPO / EXP / "state.json"
SCALES = {"paper": 0.05, "tolerance": TOLERANCE_D_THR}
ARCHS = ("calqnet", "correlation", "early-fusion")
HIGH = 1.0  # wode at and above: the high bins
SEQUENCE = {"groups": 12, "frames": 10}
FRAMES = (1, 3, 5, 10)
VISIBLE = "misalignment_px"  # rule (e)


def _pipeline(scale: str, sampling: str, sequence: bool = False) -> str:
    data = yaml.safe_load((REPO / "pipelines" / "synthetic.yaml").read_text())
    name = f"a16_{scale}_{sampling}" + ("_seq" if sequence else "")
    data.update(name=name, geometry="drift", d_thr=SCALES[scale], labels=list(LABELS))
    data["samples_per_frame"] = 8
    data["drift_split"] = {"samples_per_frame": 16}
    if sampling != "uniform":
        data["sampling"] = sampling
    if sequence:
        data["sequence_split"] = dict(SEQUENCE)
    return _write_yaml(REPO / EXP / f"pipeline_{name}.yaml", data)


def _config(input_size: tuple[int, int] | None = None, label: str = "wode") -> str:
    data = yaml.safe_load((REPO / "pipelines" / "train_small.yaml").read_text())
    data.update(labels=[label], workers=0)
    name = "train" if label == "wode" else f"train_{label}"
    if input_size is not None:
        data["input_size"] = list(input_size)
        name += "_" + "x".join(map(str, input_size))
    return _write_yaml(REPO / EXP / f"{name}.yaml", data)


def _shards(scale: str, sampling: str, log: list[dict[str, Any]], sequence: bool = False) -> str:
    pipeline = _pipeline(scale, sampling, sequence)
    out = f"data/shards/{Path(pipeline).stem.removeprefix('pipeline_')}"
    if not (REPO / out / "manifest.json").is_file():
        argv = [_tool("calq-datagen"), "generate", pipeline, "--out", out, "--no-progress"]
        _run([*argv, "--workers", "2"], log)
    return out


def _load_state() -> dict[str, Any]:
    return json.loads(STATE.read_text()) if STATE.is_file() else {"rows": {}, "commands": []}


def _save_state(state: dict[str, Any]) -> None:
    """Write ``state`` merged into what is on disk (a fit and an eval may run side by side):
    rows are merged key by key, commands united in order, other keys replaced."""
    STATE.parent.mkdir(parents=True, exist_ok=True)
    disk = _load_state()
    for key, row in state["rows"].items():
        disk["rows"][key] = {**disk["rows"].get(key, {}), **row}
    state["rows"] = disk["rows"]
    seen = {json.dumps(c, sort_keys=True) for c in disk["commands"]}
    disk["commands"] += [c for c in state["commands"] if json.dumps(c, sort_keys=True) not in seen]
    state["commands"] = disk["commands"]
    disk.update({k: v for k, v in state.items() if k not in ("rows", "commands")})
    STATE.write_text(json.dumps(disk, indent=1))


def _epochs_done(run_dir: str) -> int:
    path = REPO / run_dir / "metrics.csv"
    return len(path.read_text().splitlines()) - 1 if path.is_file() else 0


def _fit(state: dict[str, Any], key: str, shards: str, arch: str, config: str) -> None:
    run_dir = f"{EXP}/{key}"
    epochs = int(yaml.safe_load((REPO / config).read_text())["epochs"])
    if _epochs_done(run_dir) < epochs:
        argv = [_tool("calq-train"), "fit", "--shards", shards, "--config", config]
        argv += ["--arch", arch, "--out", run_dir, "--no-progress"]
        if (REPO / run_dir / "last.pt").is_file():
            argv.append("--resume")
        _run(argv, state["commands"])
    label = yaml.safe_load((REPO / config).read_text())["labels"][0]
    row = {"shards": shards, "arch": arch, "config": config, "run": run_dir, "label": label}
    state["rows"][key] = row
    _save_state(state)


def _lowest_drift_sigma(state: dict[str, Any], keys: list[str], need_all: bool) -> str | None:
    """The row of ``keys`` with the lowest drift-split sigma; None before those rows are
    evaluated (every one of them when ``need_all``, else any)."""
    sigmas = {
        k: state["rows"][k]["eval"]["drift"]["sigma"]
        for k in keys
        if "drift" in state["rows"].get(k, {}).get("eval", {})
    }
    if not sigmas or (need_all and len(sigmas) < len(keys)):
        return None
    return min(sigmas, key=sigmas.__getitem__)


def _best_arch(state: dict[str, Any], scale: str) -> str | None:
    """The uniform arch with the lowest drift-split sigma at ``scale`` (None before eval)."""
    keys = {f"{scale}-uniform-{arch}": arch for arch in ARCHS}
    best = _lowest_drift_sigma(state, list(keys), need_all=True)
    return keys[best] if best else None


def _row_key(scale: str, arch: str, label: str, size: tuple[int, int] | None) -> str:
    key = f"{scale}-uniform-{arch}" + ("" if label == "wode" else f"-{label}")
    return key + (f"-{size[0]}x{size[1]}" if size else "")


# The uniform rows beyond (a)'s, by stage: (scale, arch, label, input size or the config's).
EXTRA_ROWS: dict[str, list[tuple[str, str, str, tuple[int, int] | None]]] = {
    "visible": [("paper", arch, VISIBLE, None) for arch in ARCHS],  # rule (e)
    "small": [("tolerance", "calqnet", VISIBLE, None)],  # rule (g)
    "centred": [("paper", "correlation-centred", VISIBLE, None)],  # rule (h)
    "size": [("tolerance", "correlation", "wode", (696, 256))],  # rule (d), not run
}


def run_fit(args: argparse.Namespace) -> None:
    state = _load_state()
    config = _config()
    for scale in SCALES:
        if "uniform" in args.stages:
            shards = _shards(scale, "uniform", state["commands"])
            for arch in ARCHS:
                _fit(state, f"{scale}-uniform-{arch}", shards, arch, config)
        if "balanced" in args.stages:
            best = _best_arch(state, scale)
            if best is None:
                raise SystemExit(f"{scale}: evaluate the uniform rows first (... eval)")
            shards = _shards(scale, "balanced", state["commands"])
            _fit(state, f"{scale}-balanced-{best}", shards, best, config)
    for stage, rows in EXTRA_ROWS.items():
        if stage not in args.stages:
            continue
        for scale, arch, label, size in rows:
            shards = _shards(scale, "uniform", state["commands"])
            row_config = _config(size, label=label)
            _fit(state, _row_key(scale, arch, label, size), shards, arch, row_config)


def _predictions(path: Path, label: str = "wode") -> tuple[np.ndarray, np.ndarray]:
    """(true, predicted) ``label`` of an eval's ``predictions.csv``."""
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    return (
        np.array([float(r[f"true_{label}"]) for r in rows]),
        np.array([float(r[f"pred_{label}"]) for r in rows]),
    )


def _rmse(true: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> float:
    return float(np.sqrt(np.mean((pred[mask] - true[mask]) ** 2))) if mask.any() else math.nan


def bin_errors(true: np.ndarray, pred: np.ndarray) -> dict[str, float]:
    """High-bin (wode >= 1) and low-bin RMSE of one evaluation."""
    return {
        "high_rmse": _rmse(true, pred, true >= HIGH),
        "low_rmse": _rmse(true, pred, true < HIGH),
        "n_high": int(np.sum(true >= HIGH)),
    }


def low_bin_se(true: np.ndarray, a: np.ndarray, b: np.ndarray, n: int = 1000) -> float:
    """Bootstrap standard error of ``low_rmse(b) - low_rmse(a)`` over the same samples."""
    rng = np.random.default_rng(0)
    diffs = []
    for _ in range(n):
        i = rng.integers(0, true.size, true.size)
        low = true[i] < HIGH
        diffs.append(_rmse(true[i], b[i], low) - _rmse(true[i], a[i], low))
    return float(np.nanstd(diffs))


def _eval(state: dict[str, Any], key: str, split: str, extra: list[str] | None = None) -> None:
    row = state["rows"][key]
    out = f"{row['run']}/eval_{split}"
    argv = [_tool("calq-train"), "eval", "--checkpoint", f"{row['run']}/best.pt"]
    argv += ["--shards", row["shards"], "--split", split, "--out", out, *(extra or [])]
    _run(argv, state["commands"])
    metrics = json.loads((REPO / out / "metrics.json").read_text())
    label = row.get("label", "wode")
    true, pred = _predictions(REPO / out / "predictions.csv", label)
    errors = bin_errors(true, pred) if label == "wode" else {"spread": float(np.std(true))}
    row.setdefault("eval", {})[split] = {**_summary(metrics, label), **errors}
    _save_state(state)


def _summary(m: dict[str, Any], label: str) -> dict[str, Any]:
    per = m.get("labels", {}).get(label, m)
    return {"n": m["n"], "sigma": per.get("sigma"), "spearman": per.get("spearman")}


def _throughput(row: dict[str, Any]) -> float:
    with (REPO / row["run"] / "metrics.csv").open() as fh:
        rates = [float(r["train_samples_per_s"]) for r in csv.DictReader(fh)]
    return float(np.median(rates))


def run_eval(args: argparse.Namespace) -> None:
    from calq_train.checkpoint import load_checkpoint, model_from_checkpoint
    from calq_train.model import parameter_count

    state = _load_state()
    for key in list(state["rows"]):
        run = state["rows"][key]["run"]
        if not (REPO / run / "best.pt").is_file() or _epochs_done(run) < 8:
            continue
        if not {"test", "drift"} <= set(state["rows"][key].get("eval", {})):
            for split in ("test", "drift"):
                _eval(state, key, split)
        row = state["rows"][key]  # _save_state replaces the rows with merged copies
        ckpt = load_checkpoint(REPO / run / "best.pt")
        row["params"] = parameter_count(model_from_checkpoint(ckpt))
        row["train_samples_per_s"] = _throughput(row)
        _save_state(state)
    _decide_balanced(state)
    if DETECT.is_file():
        state["detect"] = json.loads(DETECT.read_text())
    state["structure"] = {s: label_structure(f"data/shards/a16_{s}_uniform") for s in SCALES}
    if "frames" in args.stages:
        _frames(state)
    _save_state(state)
    record = {"date": _now(), **state}
    record["table_markdown"] = markdown(record)
    _store("experiment_archs", record)


def _decide_balanced(state: dict[str, Any]) -> None:
    for scale in SCALES:
        arch = _best_arch(state, scale)
        uni = state["rows"].get(f"{scale}-uniform-{arch}")
        bal = state["rows"].get(f"{scale}-balanced-{arch}")
        if not uni or not bal or "eval" not in bal:
            continue
        true, a = _predictions(REPO / uni["run"] / "eval_drift" / "predictions.csv")
        true_b, b = _predictions(REPO / bal["run"] / "eval_drift" / "predictions.csv")
        if not np.array_equal(true, true_b):
            raise SystemExit(f"{scale}: the balanced drift split is not the uniform one")
        se = low_bin_se(true, a, b)
        ue, be = uni["eval"]["drift"], bal["eval"]["drift"]
        helps = be["high_rmse"] < ue["high_rmse"] and be["low_rmse"] - ue["low_rmse"] <= 2 * se
        state.setdefault("balanced", {})[scale] = {"arch": arch, "low_se": se, "helps": helps}


DETECT = REPO / EXP / "detect.json"  # its own file: a running fit rewrites the state


def run_detect(args: argparse.Namespace) -> None:
    detect = {
        scale: detectability(f"data/shards/a16_{scale}_uniform", ((696, 256), (348, 128)))
        for scale in SCALES
    }
    DETECT.write_text(json.dumps(detect, indent=1))
    print(json.dumps(detect, indent=1))


def _best_visible(state: dict[str, Any]) -> str | None:
    """The rule (e) row with the lowest drift-split sigma (None before eval)."""
    keys = [_row_key(*row) for row in EXTRA_ROWS["visible"]]
    return _lowest_drift_sigma(state, keys, need_all=False)


def _frames(state: dict[str, Any]) -> None:
    """Rule (c): the best paper-scale uniform wode model and the best rule (e) model on the
    sequence split of the same recipe."""
    shards = _shards("paper", "uniform", state["commands"], sequence=True)
    best = _best_arch(state, "paper")
    keys = [k for k in (f"paper-uniform-{best}" if best else None, _best_visible(state)) if k]
    frames = [a for k in FRAMES for a in ("--window", str(k))]
    state["frames"] = {}
    for key in keys:
        row = state["rows"][key]
        out = f"{row['run']}/eval_sequence"
        argv = [_tool("calq-train"), "eval", "--checkpoint", f"{row['run']}/best.pt"]
        argv += ["--shards", shards, "--split", "sequence", "--out", out, *frames]
        _run(argv, state["commands"])
        metrics = json.loads((REPO / out / "metrics.json").read_text())
        state["frames"][key] = {"label": row.get("label", "wode"), "table": metrics["frames"]}
        _save_state(state)


def _row_line(key: str, row: dict[str, Any]) -> str:
    t, d = row["eval"]["test"], row["eval"]["drift"]
    scale, sampling = key.split("-")[:2]
    size = "696x256" if key.endswith("696x256") else "348x128"
    label = row.get("label", "wode")
    if label == "wode":
        high = f"{_f(d['high_rmse'])} ({d['n_high']}) | {_f(d['low_rmse'])}"
    else:
        high = f"spread {_f(d['spread'])} | n/a"
    return (
        f"| {scale} | {row['arch']} | {label} | {sampling} | {size} | {row['params']:,} | "
        f"{row['train_samples_per_s']:.1f} | {_f(t['sigma'])} | {_f(d['sigma'])} | "
        f"{_f(d['spearman'])} | {high} |"
    )


def markdown(r: dict[str, Any]) -> list[str]:
    lines = [f"### Networks, label sampling, many frames (`exp_archs`, {r['date']})", ""]
    lines += [__doc__.split("\n\n", 1)[1].split("``python -m")[0].strip(), ""]
    lines += _commands(r)
    lines += [
        "| d_thr | arch | label | sampling | input | params | samples/s (CPU fit) | sigma test | "
        "sigma drift | Spearman drift | high-bin RMSE (n) | low-bin RMSE |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [_row_line(k, v) for k, v in r["rows"].items() if "drift" in v.get("eval", {})]
    lines += [
        "",
        "The fits shared the two cores with other work (tests, generation), so their "
        "samples/s vary with the load; the quiet per-arch rates are in section 4. Rule (d) "
        "was not run (rule (g)). No GPU was lent: no full-size rows.",
        "",
    ]
    for scale, b in r.get("balanced", {}).items():
        verdict = "helps" if b["helps"] else "does not help"
        lines.append(
            f"- {scale} scale, {b['arch']}: balanced sampling {verdict} by rule (b) "
            f"(bootstrap SE of the low-bin difference {b['low_se']:.3f})."
        )
        lines += ["", *_bin_table(r, scale, b["arch"])]
    if "detect" in r:
        lines += ["", "Rule (f), SIFT `e_epi` on the `drift` split (no learning):", ""]
        lines += ["| d_thr | input | pairs with matches | Spearman with misalignment_px | "]
        lines[-1] += "Spearman with wode |"
        lines += ["|---|---|---:|---:|---:|"]
        for scale, sizes in r["detect"].items():
            for size, v in sizes.items():
                lines.append(
                    f"| {scale} | {size} | {v['valid']}/{v['n']} | "
                    f"{_f(v['spearman_misalignment'])} | {_f(v['spearman_wode'])} |"
                )
    if "structure" in r:
        lines += ["", "What `wode` is made of on the `drift` split (its terms `|w_i d_i|`):", ""]
        lines += ["| d_thr | translation share, median | 10th percentile | Spearman with "]
        lines[-1] += "misalignment_px | Spearman with depth_error |"
        lines += ["|---|---:|---:|---:|---:|"]
        for scale, v in r["structure"].items():
            lines.append(
                f"| {scale} | {v['translation_share_median']:.2f} | "
                f"{v['translation_share_p10']:.2f} | {_f(v['spearman_misalignment'])} | "
                f"{_f(v['spearman_depth_error'])} |"
            )
    for key, fr in r.get("frames", {}).items():
        lines += ["", f"k-frame decisions of `{key}` ({fr['label']}, `sequence` split):", ""]
        lines += ["| k | windows | sigma of the median | sigma if independent | decided share "]
        lines[-1] += "| accuracy of decided |"
        lines += ["|---:|---:|---:|---:|---:|---:|"]
        for k in fr["table"]:
            lines.append(
                f"| {k['k']} | {k['n']} | {_f(k['sigma'])} | {_f(k.get('sigma_if_independent'))} "
                f"| {_f(k['decided_share'], '.2f')} | {_f(k['accuracy'])} |"
            )
    return [*lines, ""]


def _bin_table(r: dict[str, Any], scale: str, arch: str) -> list[str]:
    """RMSE per true-wode bin on the drift split, uniform against balanced training."""
    bins = {}
    for sampling in SAMPLINGS:
        row = r["rows"][f"{scale}-{sampling}-{arch}"]
        m = json.loads((REPO / row["run"] / "eval_drift" / "metrics.json").read_text())
        bins[sampling] = {(b["from"], b["to"]): b for b in m["by_bin"]}
    lines = ["| true wode bin | n | RMSE uniform | RMSE balanced |", "|---|---:|---:|---:|"]
    for key, u in bins["uniform"].items():
        b = bins["balanced"].get(key, {})
        lines.append(
            f"| {key[0]:.2f}-{key[1]:.2f} | {u['n']} | {_f(u['rmse'])} | {_f(b.get('rmse'))} |"
        )
    return [*lines, ""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.archs", description=__doc__)
    ap.add_argument("what", choices=("fit", "eval", "detect"))
    stages = ("uniform", "balanced", "visible", "small", "centred", "size", "frames")
    ap.add_argument("--stages", nargs="+", default=["uniform"], choices=stages)
    args = ap.parse_args(argv)
    {"fit": run_fit, "eval": run_eval, "detect": run_detect}[args.what](args)
    if args.what == "eval":
        print("\n".join(_load()["markdown"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

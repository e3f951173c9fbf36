"""``calq-train``: fit, eval, check, monitor and export CalQNet. Each verb loads, calls one library
function and reports; user errors are one line on stderr and exit code 2 (``run_cli``)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import click

from calq_common.cli import run_cli
from calq_common.errors import ConfigError
from calq_common.progress import Progress, progress_bar
from calq_train import __doc__ as _pkg_doc


class _Size(click.ParamType):
    """``WxH`` in pixels -> ``(w, h)``."""

    name = "WxH"

    def convert(self, value, param, ctx):  # type: ignore[override]
        from calq_train.config import parse_size

        if isinstance(value, tuple):
            return value
        try:
            return parse_size(value, "--input-size")
        except ConfigError as exc:
            self.fail(str(exc).split(": ", 1)[-1], param, ctx)


@contextmanager
def _batch_bar(enabled: bool) -> Iterator[Progress]:
    """A bar of training batches that appears with the first batch, so that an error found
    before training starts is the only line on stderr."""
    with ExitStack() as stack:
        bar: list[Progress] = []

        def advance(n: int) -> None:
            if not bar:
                opened = progress_bar(
                    total=None, desc="fit", unit="batch", enabled=enabled, leave=False
                )
                bar.append(stack.enter_context(opened))
            bar[0](n)

        yield advance


_PATH = click.Path(path_type=Path)
_DEVICE = click.Choice(["auto", "cpu", "cuda"])
_KINDS = click.Choice(["kitti", "euroc", "folder", "synthetic", "rosbag"])
_RULE = click.Choice(["tolerance", "paper"])
_RULE_HELP = "tolerance: each label against your tolerance; paper: WODE within 2 sigma of 0."


_TOLERANCES = {
    "max_misalignment_px": ("misalignment_px", "vertical misalignment, px (default 1.0)"),
    "max_depth_error": ("depth_error", "depth error, a fraction: 0.02 is 2 % (default 0.02)"),
    "max_wode": ("wode", "WODE (default 1.0: every DoF at its d_thr)"),
}


def _tolerance_options(f):
    """``--max-misalignment-px``, ``--max-depth-error``, ``--max-wode``: the user's tolerances
    (default: the checkpoint's, from the training config)."""
    for name, (_, what) in reversed(_TOLERANCES.items()):
        flag = "--" + name.replace("_", "-")
        f = click.option(flag, name, type=float, help=f"Tolerated {what}.")(f)
    return f


def _tolerances(values: dict) -> dict[str, float | None]:
    return {_TOLERANCES[k][0]: v for k, v in values.items()}


@click.group(name="calq-train", help=_pkg_doc)
@click.version_option(package_name="calq", prog_name="calq-train")
def cli() -> None:
    pass


@cli.command()
@click.option("--shards", required=True, type=_PATH, help="Dataset folder (manifest.json).")
@click.option("--config", "config_path", type=_PATH, help="Training config YAML.")
@click.option("--epochs", type=int, help="Epochs to train (default 60).")
@click.option("--batch-size", type=int, help="Samples per step and process (default 16).")
@click.option("--lr", type=float, help="Adam learning rate (default 1e-4).")
@click.option("--input-size", type=_Size(), help="Network input WxH (default: the shards').")
@click.option(
    "--arch",
    help="Network: calqnet (default), left-only, correlation, correlation-centred, early-fusion.",
)
@click.option("--workers", type=int, help="DataLoader worker processes (default 2).")
@click.option("--device", type=_DEVICE, help="auto (CUDA when available), cpu or cuda.")
@click.option("--out", type=_PATH, help="Run folder (default runs/<shards folder name>).")
@click.option("--resume", is_flag=True, help="Continue from RUN_DIR/last.pt.")
@click.option("--overwrite", is_flag=True, help="Replace an existing run in --out.")
@click.option("--no-verify", is_flag=True, help="Skip the shard checksum check.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def fit(
    shards,
    config_path,
    epochs,
    batch_size,
    lr,
    input_size,
    arch,
    workers,
    device,
    out,
    resume,
    overwrite,
    no_verify,
    no_progress,
) -> None:
    """Train CalQNet on the train split; test loss and sigma on the test split each epoch."""
    from calq_train.checkpoint import resume_config
    from calq_train.config import load_config
    from calq_train.fit import FitSafety
    from calq_train.fit import fit as fit_run

    out = out or Path("runs") / Path(shards).resolve().name
    overrides = {
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "input_size": input_size,
        "arch": arch,
        "workers": workers,
        "device": device,
    }
    if resume and (Path(out) / "last.pt").is_file():
        base = resume_config(out)
        if config_path is not None:
            base = load_config(config_path)
        config = base.replace(**overrides)
    else:
        config = load_config(config_path, overrides)
    main_rank = int(os.environ.get("RANK", "0")) == 0
    with _batch_bar(enabled=main_rank and not no_progress) as progress:
        safety = FitSafety(overwrite=overwrite, verify=not no_verify)
        result = fit_run(shards, out, config, resume=resume, progress=progress, safety=safety)
    if not main_rank:
        return
    sigmas = ", ".join(f"{k} {v:.4f}" for k, v in result.best_sigma.items())
    click.echo(
        f"best epoch {result.best_epoch}: test loss {result.best_test_loss:.4f}, "
        f"sigma {sigmas} -> {Path(out) / 'best.pt'}"
    )


@cli.command(name="eval")
@click.option("--checkpoint", required=True, type=_PATH, help="A checkpoint of fit.")
@click.option("--shards", required=True, type=_PATH, help="Dataset folder (manifest.json).")
@click.option(
    "--split",
    type=click.Choice(["test", "seen", "train", "drift", "sequence"]),
    default="test",
    show_default=True,
    help="test: new scenes; seen: training frames, new disturbances; drift: the test "
    "frames with the right camera truly drifted (synthetic); sequence: groups of frames "
    "sharing one true drift (for --frames).",
)
@click.option("--out", required=True, type=_PATH, help="Folder for metrics.json and scatter.png.")
@click.option(
    "--works-below",
    type=float,
    default=1.0,
    show_default=True,
    help="Ground truth 'still works': true WODE at most this.",
)
@click.option("--batch-size", type=int, default=64, show_default=True)
@click.option("--workers", type=int, default=2, show_default=True)
@click.option("--device", type=_DEVICE, default="auto", show_default=True)
@_tolerance_options
@click.option(
    "--frames",
    "frames",
    type=int,
    multiple=True,
    help="Decide over the median of K frames of one drift (repeatable; the sequence split).",
)
@click.option(
    "--store-sigma",
    is_flag=True,
    help="Store sigma in the checkpoint (its own test split; with --frames, the sequence "
    "split's sigma per K).",
)
@click.option("--no-verify", is_flag=True, help="Skip the shard checksum check.")
def eval_cmd(
    checkpoint,
    shards,
    split,
    out,
    works_below,
    batch_size,
    workers,
    device,
    frames,
    store_sigma,
    no_verify,
    **tolerances,
) -> None:
    """Evaluate a checkpoint on a split; --store-sigma makes a test sigma the decision sigma.
    predictions.csv holds every sample's truth and prediction."""
    from calq_train.evaluate import EvalOptions, evaluate

    if batch_size < 1 or workers < 0:
        raise ConfigError("--batch-size must be >= 1 and --workers >= 0")
    if any(k < 1 for k in frames):
        raise ConfigError(f"--frames: expected positive numbers of frames, got {min(frames)}")
    tol = _tolerances(tolerances)
    options = EvalOptions(
        split,
        works_below,
        batch_size,
        workers,
        device,
        store_sigma,
        verify=not no_verify,
        tolerances=tol,
        frames=tuple(frames),
    )
    r = evaluate(checkpoint, shards, out, options)
    click.echo(_format_eval(r.metrics, r.metrics_path))


def _ratio(v: float) -> str:  # precision has no value when nothing is judged positive
    return "n/a" if v != v else f"{v:.3f}"


def _rule_text(r: dict) -> str:
    return (
        f"decided {_ratio(r['decided_share'])} ({r['uncertain']} uncertain), accuracy "
        f"{_ratio(r['accuracy'])}, precision {_ratio(r['precision'])}, recall "
        f"{_ratio(r['recall'])}"
    )


def _format_eval(m: dict, path: Path) -> str:
    """Per label its errors and the tolerance rule's scores; the paper's rule for WODE."""
    rule = m["tolerance_rule"]
    lines = [f"{m['split']} ({m['scene']} scenes), n {m['n']}:"]
    for k, x in m["labels"].items():
        lines.append(
            f"  {k}: sigma {x['sigma']:.4f}, mae {x['mae']:.4f}, mse {x['mse']:.4g}, "
            f"spearman {x['spearman']:.3f}; tolerance {rule['labels'][k]['tolerance']:g}: "
            + _rule_text(rule["labels"][k])
        )
    lines.append(
        f"  overall tolerance rule ({rule['overall']['positive']}): " + _rule_text(rule["overall"])
    )
    if "decision" in m:
        d = m["decision"]
        lines.append(
            f"  paper's 2-sigma rule on wode ({d['positive']}): accuracy "
            f"{_ratio(d['accuracy'])}, precision {_ratio(d['precision'])}, recall "
            f"{_ratio(d['recall'])}"
        )
    lines += _frames_text(m.get("frames") or [], next(iter(m["labels"])))
    lines.append(f"-> {path}")
    return "\n".join(lines)


def _frames_text(rows: list, primary: str) -> list[str]:
    """The k-table of ``eval --frames``: the primary label's sigma, the overall rule."""
    if not rows:
        return []
    lines = [
        f"  median of k frames of one drift (sigma: {primary}; rule: overall, with sigma_k):",
        "    k  windows  sigma    if independent  decided  accuracy  precision  recall",
    ]
    for r in rows:
        lines.append(
            f"  {r['k']:>3}  {r['n']:>7}  {r['sigma']:.4f}   {r['sigma_if_independent']:.4f}"
            f"          {_ratio(r['decided_share']):>7}  {_ratio(r['accuracy']):>8}  "
            f"{_ratio(r['precision']):>9}  {_ratio(r['recall']):>6}"
        )
    return lines


def _format_check(result, as_json: bool) -> str:
    from calq_check.verdict import PREDICTION_NOTE, verdict_line

    if as_json:
        return json.dumps(result.to_dict(), indent=2)
    lines = []
    if result.steps:
        from calq_check.monitor import step_line

        lines += [step_line(s, result.labels) for s in result.steps]
        first, last = result.steps[0].name, result.steps[-1].name
        how = "decided" if result.steps[-1].decided else "not decided"
        n = len(result.steps)
        lines.append(f"median over {n} pair{'s' * (n > 1)} ({first} .. {last}), {how}:")
    elif len(result.frames) > 1:
        width = max(len(n) for n, _ in result.frames)
        for n, values in result.frames:
            cells = "  ".join(f"{k} {v:.4f}" for k, v in zip(result.labels, values, strict=True))
            lines.append(f"{n:<{width}}  {cells}")
        lines.append(f"median over {len(result.frames)} pairs:")
    for j in result.judgements:
        if j.tolerance is None:  # the paper's rule
            lines.append(
                f"WODE {j.median:.4f} +- {j.sigma:.4f} (paper's rule: valid below 2 sigma = "
                f"{2 * j.sigma:.4f}): {j.verdict}"
            )
        else:
            lines.append(verdict_line(j.label, j.median, j.sigma, j.tolerance, j.verdict))
    if result.sigma_basis:
        lines.append(f"({result.sigma_basis})")
    if result.rule == "tolerance":
        lines.append(f"({PREDICTION_NOTE})")
        more = " (look at more frames)" if result.verdict == "uncertain" else ""
        lines.append(f"overall: {result.verdict}{more}")
    return "\n".join(lines)


@cli.command()
@click.option("--checkpoint", required=True, type=_PATH, help="A checkpoint with sigma.")
@click.option(
    "--calib",
    type=_PATH,
    help="The rig's stored calibration (any calq format; default: the trained rig's).",
)
@click.option("--left", type=_PATH, help="Raw left image.")
@click.option("--right", type=_PATH, help="Raw right image.")
@click.option("--pairs", type=_PATH, help="Folder with left/ and right/ (or a source root).")
@click.option("--source", type=_KINDS, help="Read --pairs as a frame source of this kind.")
@click.option("--limit", type=int, help="Use the first N pairs of --pairs only.")
@click.option(
    "--all", "all_pairs", is_flag=True, help="Judge every pair of --pairs, not up to a decision."
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.option("--device", type=_DEVICE, default="cpu", show_default=True)
@click.option("--rule", type=_RULE, default="tolerance", show_default=True, help=_RULE_HELP)
@_tolerance_options
def check(
    checkpoint,
    calib,
    left,
    right,
    pairs,
    source,
    limit,
    all_pairs,
    as_json,
    device,
    rule,
    **tolerances,
) -> None:
    """Verdict (valid / recalibrate / uncertain) on a raw pair, or on the running median over
    many pairs, stopping at the first decision (unless --all): recalibrate when prediction -
    2 sigma exceeds the tolerance, valid when prediction + 2 sigma is below it."""
    from calq_check.aggregate import Rule, StreamOptions
    from calq_check.check import check_pair
    from calq_check.monitor import StreamSource, check_pairs

    single = left is not None or right is not None
    if single == (pairs is not None) or (single and (left is None or right is None)):
        raise ConfigError("check: give either --left and --right, or --pairs")
    if source is not None and pairs is None:
        raise ConfigError("check: --source needs --pairs")
    if limit is not None and limit < 1:
        raise ConfigError(f"--limit: expected a positive integer, got {limit}")
    if all_pairs and pairs is None:
        raise ConfigError("check: --all needs --pairs")
    cal = _calibration(calib)
    how = Rule(rule, _tolerances(tolerances))
    if single:
        result = check_pair(checkpoint, left, right, cal, device, how)
    else:
        options = StreamOptions(stop_at_decision=not all_pairs, max_frames=limit)
        result = check_pairs(checkpoint, StreamSource(pairs, source), cal, device, how, options)
    for line in result.warnings:
        click.echo(f"warning: {line}", err=True)
    click.echo(_format_check(result, as_json))


def _calibration(path: Path | None):
    if path is None:
        return None
    from calq_datagen.formats import load_calibration

    return load_calibration(path)


@cli.command()
@click.argument("source", type=_PATH)
@click.option("--checkpoint", required=True, type=_PATH, help="A checkpoint with sigma.")
@click.option(
    "--kind",
    type=_KINDS,
    help="SOURCE is a frame source of this kind (default: a folder with left/ and right/, "
    "or a ROS bag).",
)
@click.option(
    "--calib",
    type=_PATH,
    help="The rig's stored calibration (any calq format; default: the source's, else the "
    "trained rig's).",
)
@click.option("--max-frames", type=int, help="Read at most N frames.")
@click.option(
    "--continuous",
    is_flag=True,
    help="Go on after a decision, starting a new window (Ctrl-C ends with the summary).",
)
@click.option("--device", type=_DEVICE, default="cpu", show_default=True)
@click.option("--rule", type=_RULE, default="tolerance", show_default=True, help=_RULE_HELP)
@_tolerance_options
def monitor(
    source, checkpoint, kind, calib, max_frames, continuous, device, rule, **tolerances
) -> None:
    """Judge a stream of raw pairs frame by frame: one line per frame (its prediction, the
    running median +- 2 sigma, the verdict so far), stopping at the first decision unless
    --continuous, then a summary."""
    from calq_check.aggregate import Rule, StreamOptions
    from calq_check.check import Predictor
    from calq_check.monitor import (
        Stream,
        StreamLog,
        StreamSource,
        decision_line,
        step_line,
        summary_lines,
    )

    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"--max-frames: expected a positive integer, got {max_frames}")
    cal = _calibration(calib)
    p = Predictor.load(checkpoint, device)
    options = StreamOptions(continuous=continuous, max_frames=max_frames)
    stream = Stream(
        p, StreamSource(source, kind), cal, Rule(rule, _tolerances(tolerances)), options
    )
    log, interrupted = StreamLog(), False
    try:
        for step in stream:
            if not log.frames:
                for line in stream.warnings():
                    click.echo(f"warning: {line}", err=True)
            decision = log.add(step)
            click.echo(step_line(step, p.labels))
            if decision is not None and continuous:
                click.echo(decision_line(decision))
    except KeyboardInterrupt:
        interrupted = True
    for line in summary_lines(log, stream.sigma_basis, interrupted):
        click.echo(line)


@cli.command()
@click.option("--checkpoint", required=True, type=_PATH)
@click.option("--format", "fmt", required=True, type=click.Choice(["torchscript", "onnx"]))
@click.option("--out", required=True, type=_PATH, help="Output file.")
def export(checkpoint, fmt, out) -> None:
    """Export the model (normalisation included) and check it against PyTorch (1e-4)."""
    from calq_train.export import export_model

    r = export_model(checkpoint, fmt, out)
    click.echo(f"{r.format} -> {r.path} (max |diff| vs PyTorch {r.max_abs_diff:.2e})")


def main(args: list[str] | None = None) -> None:
    """The ``calq-train`` console script."""
    run_cli(cli, args)


if __name__ == "__main__":
    main()

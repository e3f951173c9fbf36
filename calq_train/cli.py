"""``calq-train``: fit, eval and export CalQNet. Each verb loads, calls one library function and
reports; user errors are one line on stderr and exit code 2 (``run_cli``). Judging a rig is
``calq-check``'s (:mod:`calq_check.cli`)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import click

from calq_check.cli import tolerance_options, tolerances_of
from calq_common.cli import json_ready, run_cli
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


class _Dataset(click.ParamType):
    """``PATH`` or ``PATH:WEIGHT`` -> :class:`~calq_train.config.DatasetSource`."""

    name = "PATH[:WEIGHT]"

    def convert(self, value, param, ctx):  # type: ignore[override]
        from calq_train.config import DatasetSource, parse_dataset

        if isinstance(value, DatasetSource):
            return value
        try:
            return parse_dataset(str(value))
        except ConfigError as exc:
            self.fail(str(exc).removeprefix("--shards: "), param, ctx)


_SHARDS_HELP = (
    "Dataset folder (manifest.json), PATH or PATH:WEIGHT; repeat it to train on the union of "
    "several (same output size, channels, geometry and labels, checked first). WEIGHT (default "
    "1) is a sampling weight of the train split: each sample of the dataset is drawn WEIGHT "
    "times as often as one of a weight-1 dataset (not a loss weight); the test split is every "
    "dataset's, unweighted. Replaces the config's datasets:. A folder named x:3 is x:3:1."
)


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


@click.group(name="calq-train", help=_pkg_doc)
@click.version_option(package_name="calq", prog_name="calq-train")
def cli() -> None:
    pass


@cli.command()
@click.option("--shards", "shards", type=_Dataset(), multiple=True, help=_SHARDS_HELP)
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
@click.option(
    "--out", type=_PATH, help="Run folder (default runs/<shards folder name>, names joined by +)."
)
@click.option(
    "--resume", is_flag=True, help="Continue from RUN_DIR/last.pt (its datasets by default)."
)
@click.option("--overwrite", is_flag=True, help="Replace an existing run in --out.")
@click.option("--no-verify", is_flag=True, help="Skip the shard checksum check.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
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
    as_json,
) -> None:
    """Train CalQNet on the train split; test loss and sigma on the test split each epoch.
    Several --shards (or the config's datasets:) train one network on their union."""
    from calq_train.checkpoint import resume_config
    from calq_train.config import load_config
    from calq_train.datasets import NO_DATA
    from calq_train.fit import FitSafety
    from calq_train.fit import fit as fit_run

    if out is None:
        named = shards or (load_config(config_path).datasets if config_path else ())
        if not named:
            raise ConfigError(NO_DATA)
        out = Path("runs") / "+".join(Path(s.shards).resolve().name for s in named)
    overrides = {
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "input_size": input_size,
        "arch": arch,
        "workers": workers,
        "device": device,
    }
    base = resume_config(out) if resume else None
    if base is not None:
        if config_path is not None:
            stored, base = base, load_config(config_path)
            base = base if base.datasets else base.replace(datasets=stored.datasets)
        config = base.replace(**overrides)
    else:
        config = load_config(config_path, overrides)
    main_rank = int(os.environ.get("RANK", "0")) == 0
    with _batch_bar(enabled=main_rank and not no_progress) as progress:
        safety = FitSafety(overwrite=overwrite, verify=not no_verify)
        sources = shards or None  # none on the command line: the config's (or the run's)
        result = fit_run(sources, out, config, resume=resume, progress=progress, safety=safety)
    if not main_rank:
        return
    if as_json:
        record = {
            "run": str(out),
            "best": str(Path(out) / "best.pt"),
            "epochs": result.epochs,
            "best_epoch": result.best_epoch,
            "best_test_loss": result.best_test_loss,
            "best_sigma": result.best_sigma,
            "parameters": result.parameters,
        }
        click.echo(json.dumps(json_ready(record), sort_keys=True))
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
    "sharing one true drift (for --window; a pipeline's sequence_split: makes it).",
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
@tolerance_options
@click.option(
    "--window",
    "frames",
    type=int,
    multiple=True,
    help="Decide over the median of a window of K frames of one drift (repeatable; the "
    "sequence split).",
)
@click.option(
    "--store-sigma",
    is_flag=True,
    help="Store sigma in the checkpoint (its own test split; with --window, the sequence "
    "split's sigma per K); the line 'sigma stored in ...' says what.",
)
@click.option("--no-verify", is_flag=True, help="Skip the shard checksum check.")
@click.option("--json", "as_json", is_flag=True, help="Print metrics.json's object.")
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
    as_json,
    **tolerances,
) -> None:
    """Evaluate a checkpoint on a split; --store-sigma makes a test sigma the decision sigma.
    predictions.csv holds every sample's truth and prediction."""
    from calq_train.evaluate import EvalOptions, evaluate

    if batch_size < 1 or workers < 0:
        raise ConfigError("--batch-size must be >= 1 and --workers >= 0")
    if any(k < 1 for k in frames):
        raise ConfigError(f"--window: expected positive numbers of frames, got {min(frames)}")
    tol = tolerances_of(tolerances)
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
    if as_json:
        click.echo(json.dumps(json_ready(r.metrics), sort_keys=True))
    else:
        click.echo(_format_eval(r.metrics, r.metrics_path))
    if store_sigma:
        click.echo(_stored_text(checkpoint, r.metrics), err=as_json)


def _stored_text(checkpoint: Path, m: dict) -> str:
    """What ``--store-sigma`` wrote into the checkpoint."""
    sigma = ", ".join(f"{k} {x['sigma']:.4f}" for k, x in m["labels"].items())
    what = "the decision sigma" if m["split"] == "test" else f"the {m['split']} split's sigma"
    windows = [int(r["k"]) for r in m.get("frames") or []]
    if windows:
        what += f" and the sigma of the median of k frames for k = {', '.join(map(str, windows))}"
    return f"sigma stored in {checkpoint}: {what} ({sigma})"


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
    """The k-table of ``eval --window``: the primary label's sigma, the overall rule."""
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


@cli.command()
@click.option("--checkpoint", required=True, type=_PATH, help="A checkpoint of fit.")
@click.option(
    "--to", "fmt", required=True, type=click.Choice(["torchscript", "onnx"]), help="Export format."
)
@click.option("--out", required=True, type=_PATH, help="Output file.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
def export(checkpoint, fmt, out, as_json) -> None:
    """Export the model (normalisation included) and check it against PyTorch (1e-4)."""
    from calq_train.export import export_model

    r = export_model(checkpoint, fmt, out)
    if as_json:
        record = {"format": r.format, "path": str(r.path), "max_abs_diff": r.max_abs_diff}
        click.echo(json.dumps(record, sort_keys=True))
        return
    click.echo(f"{r.format} -> {r.path} (max |diff| vs PyTorch {r.max_abs_diff:.2e})")


def main(args: list[str] | None = None) -> None:
    """The ``calq-train`` console script."""
    run_cli(cli, args)


if __name__ == "__main__":
    main()

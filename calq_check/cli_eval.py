"""``calq-check eval``: the geometric estimator on every sample of a shard split.

Loads nothing itself: it calls :func:`calq_check.shards_eval.evaluate_shards`, which writes
``metrics.json``, ``metrics.csv``, ``predictions.csv`` and ``scatter.png`` as ``calq-train
eval`` does, and prints a summary; user errors are one line, exit code 2. The verb adds itself
to :data:`calq_check.cli.cli` on import (named in :data:`calq_check.cli.VERB_MODULES`).
"""

from __future__ import annotations

import json
import math
from typing import Any

import click

from calq_check.cli import PATH, cli

_SPLITS = click.Choice(["test", "seen", "train", "drift", "sequence"])
_MATCHER = click.Choice(["lk", "sift"])


def _ratio(v: Any) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"


def summary_lines(metrics: dict[str, Any], out: str) -> list[str]:
    """The printed summary of an evaluation's metrics."""
    rule = metrics["tolerance_rule"]["labels"]["misalignment_px"]
    m = metrics["matches"]
    return [
        f"{metrics['method']} on {metrics['samples']} samples of split {metrics['split']} "
        f"({metrics['scene']} scenes), {metrics['ms_per_sample']:.0f} ms per sample",
        f"misalignment_px over the {metrics['n']} estimated: sigma {_ratio(metrics['sigma'])} "
        f"px, Spearman {_ratio(metrics['spearman'])}, bias {_ratio(metrics['bias'])} px "
        "(full-size rectified pixels)",
        f"matches: median {m['median']:.0f}, min {m['min']}; {m['too_few']} samples with "
        f"fewer than {m['needed']} (not estimated: uncertain); {m['wide_band']} matched in the "
        "wide band",
        f"tolerance {rule['tolerance']:g} px: decided {_ratio(rule['decided_share'])}, "
        f"accuracy of decided {_ratio(rule['accuracy'])}, precision "
        f"{_ratio(rule['precision'])}, recall {_ratio(rule['recall'])} "
        "(positive = recalibrate)",
        f"written to {out}/metrics.json and predictions.csv",
    ]


@cli.command(name="eval")
@click.option("--shards", required=True, type=PATH, help="Dataset folder (manifest.json).")
@click.option("--split", type=_SPLITS, default="drift", show_default=True, help="The split.")
@click.option("--out", required=True, type=PATH, help="Folder for metrics.json and the rest.")
@click.option("--matcher", type=_MATCHER, default="lk", show_default=True)
@click.option(
    "--band-px",
    type=float,
    default=8.0,
    show_default=True,
    help="Rows prior: |y_r - y_l| at most this, pixels of the shard's images (matched again "
    "in a wider band when it may have cut the rig's offsets).",
)
@click.option(
    "--max-misalignment-px",
    type=float,
    default=1.0,
    show_default=True,
    help="Tolerated vertical misalignment, full-size rectified px.",
)
@click.option(
    "--max-depth-error",
    type=float,
    default=0.02,
    show_default=True,
    help="Tolerated depth error (a fraction; without a reference it is not estimated).",
)
@click.option("--max-samples", type=int, help="The first N samples of the split only.")
@click.option("--no-verify", is_flag=True, help="Skip the shard checksum check.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@click.option("--json", "as_json", is_flag=True, help="Print metrics.json's object.")
def eval_cmd(
    shards,
    split,
    out,
    matcher,
    band_px,
    max_misalignment_px,
    max_depth_error,
    max_samples,
    no_verify,
    no_progress,
    as_json,
) -> None:
    """Run the geometric estimator on every sample of a split and write the same
    metrics.json / predictions.csv as calq-train eval, so that networks and the estimator are
    compared on identical samples."""
    from calq_check.shards_eval import ShardEvalOptions, evaluate_shards, read_split
    from calq_common.cli import json_ready
    from calq_common.errors import ConfigError
    from calq_common.progress import progress_bar

    if not (band_px > 0 and math.isfinite(band_px)):
        raise ConfigError(f"--band-px: expected a positive number, got {band_px}")
    tolerances = {"misalignment_px": max_misalignment_px, "depth_error": max_depth_error}
    limit = max_samples
    options = ShardEvalOptions(split, matcher, band_px, tolerances, limit, not no_verify)
    total = len(read_split(shards, split, limit).rows) if limit is None or limit > 0 else None
    with progress_bar(
        total=total, desc="estimate", unit="sample", enabled=not no_progress
    ) as progress:
        metrics = evaluate_shards(shards, out, options, progress)
    if as_json:
        click.echo(json.dumps(json_ready(metrics), sort_keys=True))
        return
    for line in summary_lines(metrics, str(out)):
        click.echo(line)


if __name__ == "__main__":  # ``python -m calq_check.cli_eval eval ...``, as ``calq-check eval``
    from calq_check.cli import main

    main()

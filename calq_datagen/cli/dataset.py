"""calq-datagen verbs (dataset): ``generate``, ``stats``, ``verify``, ``inspect``."""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import click

from calq_common.cli import json_ready
from calq_common.progress import Progress, progress_bar
from calq_datagen.analysis.sample_view import inspect_sample
from calq_datagen.analysis.stats import (
    dataset_stats,
    format_stats,
    format_summary,
    plot_stats,
)
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import SIZE, shards_option
from calq_datagen.recipes import sequence_recipe
from calq_datagen.run.config import PipelineConfig, load_config
from calq_datagen.shards import MANIFEST_NAME, SPLITS, verify_dataset

BACKENDS = ("loky", "dask")  # calq_datagen.run.backends.BACKENDS, without importing it at start-up


@contextlib.contextmanager
def rendering_progress(config: PipelineConfig, enabled: bool) -> Iterator[Progress | None]:
    """A :data:`Progress` for rendering ``config``'s synthetic sequence: its bar (unit pair) is
    drawn only once rendering starts, so an already rendered sequence shows none."""
    if not enabled or config.source.kind != "synthetic":
        yield None
        return
    with contextlib.ExitStack() as stack:
        bar: list[Progress] = []

        def rendered(n: int) -> None:
            if not bar:
                total = config.source.frames
                bar.append(
                    stack.enter_context(progress_bar(total=total, desc="rendering", unit="pair"))
                )
            bar[0](n)

        yield rendered


@cli.command(name="generate")
@click.argument("pipeline", metavar="PIPELINE")
@click.option(
    "--data-root",
    type=click.Path(path_type=Path),
    default=None,
    help="Substituted for ${DATA_ROOT} in the pipeline's paths (default: $DATA_ROOT).",
)
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Dataset folder.")
@click.option(
    "--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Processes."
)
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Disturbance seed.")
@click.option("--backend", type=click.Choice(BACKENDS), default="loky", show_default=True)
@click.option("--scheduler", default=None, help="Dask scheduler address (--backend dask).")
@click.option(
    "--max-frames", type=click.IntRange(min=1), default=None, help="Use the first N frames."
)
@click.option(
    "--sequence",
    default=None,
    help="EuRoC: the sequence of pipelines/euroc.yaml (MH_01_easy .. V2_03_difficult); "
    "generate euroc --sequence V1_02_medium is generate euroc_v102.",
)
@click.option(
    "--samples-per-frame", type=click.IntRange(min=1), default=None, help="Train/test samples."
)
@click.option(
    "--samples-per-shard", type=click.IntRange(min=1), default=None, help="Shard capacity."
)
@click.option("--output-size", type=SIZE, default=None, help="Output image size WxH.")
@click.option(
    "--geometry",
    type=click.Choice(["paper", "drift"]),
    default=None,
    help="paper: the paper's re-rectification; drift: the deployed rig (method section 9).",
)
@click.option("--allow-upscale", is_flag=True, help="Accept an output size above the input's.")
@click.option(
    "--overwrite",
    is_flag=True,
    help="Replace a dataset (of any config) in --out; only calq's files.",
)
@click.option("--skip-bad", is_flag=True, help="Skip and count frames with unreadable images.")
@click.option("--json", "as_json", is_flag=True, help="Print the run summary as JSON.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def generate_cmd(
    pipeline: str,
    data_root: Path | None,
    out: Path,
    workers: int,
    seed: int | None,
    backend: str,
    scheduler: str | None,
    max_frames: int | None,
    sequence: str | None,
    samples_per_frame: int | None,
    samples_per_shard: int | None,
    output_size: tuple[int, int] | None,
    geometry: str | None,
    allow_upscale: bool,
    overwrite: bool,
    skip_bad: bool,
    as_json: bool,
    no_progress: bool,
) -> None:
    """Generate the shards of PIPELINE (a YAML file or a name in pipelines/) into --out.

    Re-running the same command resumes an interrupted run. The options override the
    pipeline's values and so enter its config hash. `calq-datagen pipelines` lists the
    shipped PIPELINE names.

    Frames split into train and test by a draw of (split seed, frame id), the frame id being
    <sequence>/<frame>: a folder source's sequence is its folder name (or the source's name:),
    so renaming the folder changes the split.
    """
    if scheduler and backend != "dask":
        raise click.UsageError("--scheduler needs --backend dask")
    if sequence is not None:
        pipeline = sequence_recipe(pipeline, sequence)
    overrides = {
        "seed": seed,
        "max_frames": max_frames,
        "samples_per_frame": samples_per_frame,
        "samples_per_shard": samples_per_shard,
        "output_size": list(output_size) if output_size else None,
        "geometry": geometry,
    }
    from calq_datagen.run.generate import (
        RunOptions,
        capped_workers,
        prepare_run,
        result_dict,
        run_prepared,
    )

    load_config(pipeline, data_root=data_root)  # the file's own values must be valid too
    config = load_config(pipeline, data_root=data_root, overrides=overrides)
    if capped_workers(workers) < workers:
        click.echo(
            f"warning: --workers {workers} capped at the {capped_workers(workers)} CPU(s) "
            "this process may use",
            err=True,
        )
    options = RunOptions(
        workers,
        backend,
        scheduler,
        overwrite=overwrite,
        skip_bad=skip_bad,
        allow_upscale=allow_upscale,
    )
    with rendering_progress(config, enabled=not no_progress) as rendered:
        run = prepare_run(config, out, options, progress=rendered)
    with progress_bar(
        total=run.total_samples,
        initial=run.kept_samples,
        desc=config.name,
        unit="sample",
        enabled=not no_progress,
    ) as advance:
        result = run_prepared(run, progress=advance)
    if as_json:
        click.echo(json.dumps(result_dict(result), indent=2, sort_keys=True))
    else:
        click.echo(result.summary())


@cli.command(name="stats")
@shards_option("Dataset folder (manifest.json), or one shard file.")
@click.option("--json", "as_json", is_flag=True, help="Print the statistics as JSON.")
@click.option("--plot", type=click.Path(path_type=Path), default=None, help="Write a PNG.")
@click.option(
    "--full", is_flag=True, help="Every table: percentiles and a histogram per label and split."
)
def stats_cmd(shards: Path, as_json: bool, plot: Path | None, full: bool) -> None:
    """Samples per split and image shape, and per label (WODE, and misalignment_px,
    depth_error, e_epi, ... where stored) its median, range and share above its threshold, with
    the primary label's flatness; --full adds the percentiles and histograms."""
    stats = dataset_stats(shards)
    if as_json:
        click.echo(json.dumps(stats.to_dict(), indent=2, sort_keys=True))
    else:
        click.echo(format_stats(stats) if full else format_summary(stats))
    if plot is not None:
        written = plot_stats(stats, plot)
        if not as_json:
            click.echo(f"plot: {written}")


@cli.command(name="verify")
@shards_option("Dataset folder (manifest.json), or one shard file.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
def verify_cmd(shards: Path, as_json: bool) -> None:
    """Check the schema and checksums of every shard; exit 1 listing the bad ones (or when a
    dataset folder has no manifest: an unfinished or damaged run)."""
    if shards.is_dir() and not (shards / MANIFEST_NAME).is_file():
        problem = (
            f"{shards}: no manifest: unfinished or damaged (re-run generate with the same "
            "command to finish it or rebuild the manifest from its shards)"
        )
        if as_json:
            click.echo(json.dumps({"ok": False, "checked": 0, "bad": {}, "problem": problem}))
        else:
            click.echo(problem)
        sys.exit(1)
    result = verify_dataset(shards)
    if as_json:
        record = {
            "ok": result.ok,
            "checked": result.checked,
            "checksums": result.checksums,
            "bad": {str(k): list(v) for k, v in result.bad.items()},
        }
        click.echo(json.dumps(record, sort_keys=True))
        sys.exit(0 if result.ok else 1)
    if result.ok:
        what = "schema and checksums" if result.checksums else "schema (no manifest)"
        click.echo(f"ok: {result.checked} shard(s), {what}")
        return
    click.echo(f"{len(result.bad)} bad shard(s) of {result.checked}:")
    for shard, problems in result.bad.items():
        click.echo(f"  {shard}: {'; '.join(problems)}")
    sys.exit(1)


@cli.command(name="inspect")
@shards_option("Dataset folder (manifest.json), or one shard file.")
@click.option("--index", type=click.IntRange(min=0), required=True, help="Sample number K.")
@click.option("--split", type=click.Choice(SPLITS), default=None, help="Count within a split.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="PNG to write.")
@click.option("--json", "as_json", is_flag=True, help="Print the sample's record as JSON.")
def inspect_cmd(shards: Path, index: int, split: str | None, out: Path, as_json: bool) -> None:
    """Write sample K as a PNG: the pair side by side with row guides, its labels and
    disturbance."""
    info = inspect_sample(shards, index, out, split=split)
    if as_json:
        click.echo(json.dumps({**json_ready(info), "png": str(out)}, sort_keys=True))
        return
    d = ", ".join(f"{v:+.5f}" for v in info["disturbance"])
    labels = "".join(f" {k} {v:.4g}" for k, v in info["labels"].items())
    group = ""
    if "sequence_id" in info:
        group = f" (sequence {info['sequence_id']} position {info['sequence_pos']})"
    click.echo(
        f"{out}: {info['frame']} sample {info['sample_index']}{group} wode {info['wode']:.4f}"
        f"{labels} d [{d}]"
    )

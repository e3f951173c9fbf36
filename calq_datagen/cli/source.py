"""calq-datagen verbs (frame sources): ``synth`` renders the synthetic street, ``frames`` lists
the pairs of a source."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from calq_datagen.bags.calibration import NoCameraInfoError
from calq_datagen.cli.group import cli
from calq_datagen.cli.options import SIZE, calibration_options, open_calibration
from calq_datagen.sources import (
    SOURCE_KINDS,
    open_source_to_read,
    split_frames,
)
from calq_datagen.sources.base import Frame
from calq_datagen.sources.rosbag import BagPair, RosbagSource


@cli.command(name="synth")
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Dataset root to write (KITTI raw layout under OUT/2011_09_26/).",
)
@click.option(
    "--frames",
    default=100,
    show_default=True,
    type=click.IntRange(min=1),
    help="Stereo pairs to render.",
)
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@calibration_options(
    "Rig calibration (any supported format, radtan); default: KITTI 2011_09_26 02/03.",
    required=False,
)
@click.option("--render-size", type=SIZE, default=None, help="Render at WxH (intrinsics scaled).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--overwrite", is_flag=True, help="Render even when OUT already holds this sequence.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def synth(
    out: Path,
    frames: int,
    seed: int,
    calib_path: Path | None,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    render_size: tuple[int, int] | None,
    workers: int,
    overwrite: bool,
    as_json: bool,
    no_progress: bool,
) -> None:
    """Render the synthetic stereo street with exact ground truth (calibration and poses)."""
    from calq_common.progress import progress_bar
    from calq_datagen.synthetic import ensure_synthetic, render_sequence

    calibration = None
    if calib_path is not None:
        calibration = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    render = render_sequence if overwrite else ensure_synthetic
    shown = sys.stderr.isatty() and not no_progress
    with progress_bar(total=frames, desc="synth", unit="pair", leave=False, enabled=shown) as bar:
        seq = render(out, frames, seed, calibration, render_size, workers, bar)
    c = seq.calibration
    reused = seq.seconds == 0.0
    if as_json:
        record = {
            "frames": frames,
            "size": [c.width, c.height],
            "seed": seed,
            "folder": str(seq.drive_dir),
            "reused": reused,
            "seconds": seq.seconds,
        }
        click.echo(json.dumps(record, sort_keys=True))
        return
    if reused:
        click.echo(f"reused {frames} pairs ({c.width}x{c.height}, seed {seed}) in {seq.drive_dir}")
        return
    click.echo(
        f"rendered {frames} pairs ({c.width}x{c.height}, seed {seed}) in {seq.seconds:.1f} s "
        f"({frames / seq.seconds:.2f} pairs/s) into {seq.drive_dir}"
    )


@cli.command(name="frames")
@click.argument("root", type=click.Path(exists=True, path_type=Path))
@click.option("--kind", type=click.Choice(SOURCE_KINDS), required=True, help="Dataset layout.")
@click.option("--drive", "drives", multiple=True, help="KITTI drive name or glob (repeatable).")
@click.option("--prefer", type=click.Choice(["extract", "sync"]), default=None)
@click.option("--sequence", "sequences", multiple=True, help="EuRoC sequence name or glob.")
@click.option("--tolerance-ns", type=click.IntRange(min=0), default=None)
@click.option("--left-topic", default=None, help="ROS bag: left image topic (default: detected).")
@click.option("--right-topic", default=None, help="ROS bag: right image topic.")
@click.option("--every", type=click.IntRange(min=1), default=None, help="ROS bag: every N-th pair.")
@calibration_options(
    "The rig's calibration instead of the source's own (folder, ROS bag).", required=False
)
@click.option("--ratio", default=0.8, show_default=True, type=click.FloatRange(0, 1))
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def frames_cmd(
    root: Path,
    kind: str,
    drives: tuple[str, ...],
    prefer: str | None,
    sequences: tuple[str, ...],
    tolerance_ns: int | None,
    left_topic: str | None,
    right_topic: str | None,
    every: int | None,
    calib_path: Path | None,
    fmt: str,
    cameras: tuple[str, str] | None,
    rectified_calib: bool,
    image_size: tuple[int, int] | None,
    units: str,
    ratio: float,
    seed: int,
    as_json: bool,
) -> None:
    """List the stereo pairs a source finds under ROOT, what did not pair, and the split
    (--ratio of the frames to train). --cameras picks the source's camera pair (KITTI) and that
    of --calib.

    A frame's side of the split is drawn from --seed and its frame id, <sequence>/<frame>; a
    folder source's sequence is its folder name, so the same images under another folder name
    split differently (a pipeline's name: keeps it).
    """
    calibration = None
    if calib_path is not None:
        calibration = open_calibration(calib_path, fmt, cameras, rectified_calib, image_size, units)
    given: dict[str, Any] = {
        "drives": list(drives) or None,
        "cameras": cameras if kind == "kitti" else None,  # a folder source's are folder names
        "prefer": prefer,
        "sequences": list(sequences) or None,
        "tolerance_ns": tolerance_ns,
        "left_topic": left_topic,
        "right_topic": right_topic,
        "every": every,
        "calibration": calibration,
    }
    options = {k: v for k, v in given.items() if v is not None}
    source = open_source_to_read(kind, root, **options)
    uncalibrated = False
    try:
        frames: Sequence[BagPair | Frame] = source.frames()
        report = source.report
    except NoCameraInfoError:
        if not isinstance(source, RosbagSource):
            raise
        report, frames = source.list_pairs()
        uncalibrated = True
    split = split_frames(frames, ratio=ratio, seed=seed)
    if as_json:
        record = {
            "kind": report.kind,
            "root": str(report.root),
            "pairs": report.pairs,
            "unmatched": report.unmatched,
            "sequences": [dataclasses.asdict(s) for s in report.sequences],
            "calibrated": not uncalibrated,
            "split": {"ratio": ratio, "seed": seed, **{k: len(v) for k, v in split.items()}},
        }
        click.echo(json.dumps(record, sort_keys=True))
        return
    for line in report.lines():
        click.echo(line)
    if uncalibrated:
        click.echo(
            "no sensor_msgs/CameraInfo pair in the bag: generating will need --calib FILE "
            "(pipeline: source.calibration)"
        )
    click.echo(
        f"split (ratio {ratio}, seed {seed}): {len(split['train'])} train, "
        f"{len(split['test'])} test"
    )

"""calq-datagen verbs (sequence): ``synth`` (the synthetic street) and ``frames`` (a source)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import click

from calq_datagen.bags.calibration import NoCameraInfoError
from calq_datagen.cli import cli
from calq_datagen.cli.options import CAMERAS, SIZE
from calq_datagen.sources import SOURCE_KINDS, open_source_to_read, split_frames
from calq_datagen.sources.base import Frame
from calq_datagen.sources.rosbag import BagPair, RosbagSource


@cli.command(name="synth")
@click.option(
    "--out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Dataset root to write (KITTI raw layout under OUT/2011_09_26/).",
)
@click.option("--frames", default=100, show_default=True, type=click.IntRange(min=1))
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
@click.option(
    "--calib",
    type=click.Path(exists=True, path_type=Path),
    default=None,
    help="Rig calibration (any supported format, radtan); default: KITTI 2011_09_26 02/03.",
)
@click.option("--image-size", type=SIZE, default=None, help="Render at WxH (intrinsics scaled).")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1))
@click.option("--force", is_flag=True, help="Render even when OUT already holds this sequence.")
def synth(
    out: Path,
    frames: int,
    seed: int,
    calib: Path | None,
    image_size: tuple[int, int] | None,
    workers: int,
    force: bool,
) -> None:
    """Render the synthetic stereo street with exact ground truth (calibration and poses)."""
    from calq_common.progress import progress_bar
    from calq_datagen.formats import load_calibration
    from calq_datagen.synthetic import ensure_synthetic, render_sequence

    calibration = load_calibration(calib) if calib is not None else None
    render = render_sequence if force else ensure_synthetic
    shown = sys.stderr.isatty()
    with progress_bar(total=frames, desc="synth", unit="pair", leave=False, enabled=shown) as bar:
        seq = render(out, frames, seed, calibration, image_size, workers, bar)
    c = seq.calibration
    if seq.seconds == 0.0:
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
@click.option("--cameras", type=CAMERAS, default=None, help="KITTI camera pair, e.g. 02,03.")
@click.option("--prefer", type=click.Choice(["extract", "sync"]), default=None)
@click.option("--sequence", "sequences", multiple=True, help="EuRoC sequence name or glob.")
@click.option("--tolerance-ns", type=click.IntRange(min=0), default=None)
@click.option("--left-topic", default=None, help="ROS bag: left image topic (default: detected).")
@click.option("--right-topic", default=None, help="ROS bag: right image topic.")
@click.option("--every", type=click.IntRange(min=1), default=None, help="ROS bag: every N-th pair.")
@click.option("--calib", type=click.Path(exists=True, path_type=Path), default=None)
@click.option("--ratio", default=0.8, show_default=True, type=click.FloatRange(0, 1))
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0))
def frames_cmd(
    root: Path,
    kind: str,
    drives: tuple[str, ...],
    cameras: tuple[str, str] | None,
    prefer: str | None,
    sequences: tuple[str, ...],
    tolerance_ns: int | None,
    left_topic: str | None,
    right_topic: str | None,
    every: int | None,
    calib: Path | None,
    ratio: float,
    seed: int,
) -> None:
    """List the stereo pairs a source finds under ROOT, what did not pair, and the split."""
    given: dict[str, Any] = {
        "drives": list(drives) or None,
        "cameras": cameras,
        "prefer": prefer,
        "sequences": list(sequences) or None,
        "tolerance_ns": tolerance_ns,
        "left_topic": left_topic,
        "right_topic": right_topic,
        "every": every,
        "calibration": calib,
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
    for line in report.lines():
        click.echo(line)
    if uncalibrated:
        click.echo(
            "no sensor_msgs/CameraInfo pair in the bag: generating will need --calib FILE "
            "(pipeline: source.calibration)"
        )
    split = split_frames(frames, ratio=ratio, seed=seed)
    click.echo(
        f"split (ratio {ratio}, seed {seed}): {len(split['train'])} train, "
        f"{len(split['test'])} test"
    )

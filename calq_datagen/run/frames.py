"""Opening a run's source: its frames (paths only), what it could not pair, a calibration that
replaces the one found next to the images, and the channel count of its images."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from calq_common.errors import ImageError, SourceError
from calq_common.progress import Progress
from calq_datagen.geometry.rectify import Image
from calq_datagen.run.config import PipelineConfig
from calq_datagen.sources import open_source
from calq_datagen.sources.frame import StereoFrame


@dataclass(frozen=True)
class SourceFrames:
    """The frames of a source and what it could not pair."""

    frames: tuple[StereoFrame, ...]
    unmatched: int = 0
    report: tuple[str, ...] = ()


def open_frames(
    config: PipelineConfig,
    *,
    workers: int = 1,
    skip_bad: bool = False,
    progress: Progress | None = None,
) -> SourceFrames:
    """The source's frames (paths only), limited to ``max_frames``.

    Images the source could not pair (a missing left or right image) are an error naming them,
    or with ``skip_bad`` left out and counted. A ``source.calibration`` of a KITTI or EuRoC
    source replaces the calibration found next to the images. ``workers`` renders the synthetic
    sequence in parallel when it must be made first; ``progress`` is then called with the number
    of pairs just rendered (never when the sequence is already there).
    """
    src = config.source
    options = src.options()
    if src.kind == "synthetic":
        options["workers"] = workers
        if progress is not None:
            options["progress"] = progress
    source = open_source(src.kind, src.root, **options)
    frames = list(source.frames())
    report = getattr(source, "report", None)
    unmatched = int(getattr(report, "unmatched", 0) or 0)
    lines = tuple(report.lines()) if report is not None else ()
    if unmatched and not skip_bad:
        detail = "; ".join(line.strip() for line in lines[1:] if "only in" in line)
        raise SourceError(
            f"{src.root}: {unmatched} image(s) without a stereo partner ({detail}); "
            "add the missing images or pass --skip-bad to leave them out"
        )
    if src.calibration is not None and src.kind in ("kitti", "euroc"):
        from calq_datagen.formats import load_calibration

        calib = load_calibration(src.calibration, units=src.units or "m")
        frames = [dataclasses.replace(f, calibration=calib) for f in frames]
    if config.max_frames is not None:
        frames = frames[: config.max_frames]
    if not frames:
        raise SourceError(f"{src.root}: the source has no frames")
    return SourceFrames(tuple(frames), unmatched, lines)


def probe_channels(frames: Sequence[StereoFrame], skip_bad: bool) -> int:
    """Channels (1 or 3) of the first readable left image; bad ones skipped with ``skip_bad``."""
    for f in frames:
        try:
            img = f.load()[0]  # sources whose frames are no files (ROS bags) too
        except ImageError:
            if skip_bad:
                continue
            raise
        return 1 if img.ndim == 2 or img.shape[2] == 1 else 3
    raise SourceError("no readable frame in the source (every frame was skipped as bad)")


def verify_channels(frame: StereoFrame, left: Image, right: Image, channels: int) -> None:
    """Raise :class:`ImageError` naming the image when a frame's ``(H, W[, C])`` image has
    another channel count than the run's (``channels``, probed from the first frame), so that
    ``skip_bad`` can skip it like any other bad frame."""
    names = {1: "grayscale", 3: "colour"}
    for img, path in ((left, frame.left_path), (right, frame.right_path)):
        c = 1 if img.ndim == 2 else int(img.shape[2])
        if c != channels:
            raise ImageError(
                f"{path}: image is {names.get(c, f'{c}-channel')}, the source's first image is "
                f"{names.get(channels, f'{channels}-channel')}; make them agree or pass "
                "--skip-bad to leave this frame out"
            )

"""Frame sources: KITTI raw and odometry, EuRoC, plain folders, ROS bags, and the embedded
synthetic street.

``open_source(kind, root, **options)`` builds a source from a pipeline config; its
``frames()`` lists :class:`Frame` objects (paths only, images read by ``Frame.load``) and its
``report`` counts the images left without a partner. ``split_frames`` splits by frame with a
seeded, per-frame stable draw; ``split_by_sequence`` splits by drive or sequence.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

from calq_common.errors import ConfigError
from calq_datagen.sources.base import (
    Frame,
    SequenceReport,
    SequenceSource,
    SourceReport,
    split_by_sequence,
    split_frames,
)
from calq_datagen.sources.euroc import EurocSource
from calq_datagen.sources.folder import FolderSource
from calq_datagen.sources.kitti import KittiSource
from calq_datagen.sources.kitti_odometry import KittiOdometrySource
from calq_datagen.sources.rosbag import RosbagSource

SOURCE_KINDS = ("kitti", "kitti_odometry", "euroc", "folder", "rosbag", "synthetic")

__all__ = [
    "SOURCE_KINDS",
    "EurocSource",
    "FolderSource",
    "Frame",
    "KittiOdometrySource",
    "KittiSource",
    "RosbagSource",
    "SequenceReport",
    "SequenceSource",
    "SourceReport",
    "open_source",
    "open_source_to_read",
    "source_options",
    "split_by_sequence",
    "split_frames",
]


def _factory(kind: str):
    if kind == "synthetic":
        from calq_datagen.sources.synthetic import synthetic_source

        return synthetic_source
    return {
        "kitti": KittiSource,
        "kitti_odometry": KittiOdometrySource,
        "euroc": EurocSource,
        "folder": FolderSource,
        "rosbag": RosbagSource,
    }[kind]


def source_options(kind: str) -> tuple[str, ...]:
    """The option names ``open_source(kind, ...)`` accepts."""
    if kind not in SOURCE_KINDS:
        raise ConfigError(f"source kind {kind!r}: expected one of {', '.join(SOURCE_KINDS)}")
    params = inspect.signature(_factory(kind)).parameters
    return tuple(p for p in params if p != "root")


def open_source(kind: str, root: str | Path, **options: Any) -> SequenceSource:
    """A frame source of ``kind`` over ``root``.

    Kinds and options:

    - ``"kitti"``: ``drives`` (names or globs), ``cameras`` (``("02", "03")``), ``prefer``
      (``"extract"`` raw or ``"sync"`` rectified).
    - ``"kitti_odometry"``: ``sequences`` (names or globs), ``cameras`` (``"gray"`` or
      ``"colour"``), ``calibration``.
    - ``"euroc"``: ``sequences`` (names or globs), ``tolerance_ns`` (default 0).
    - ``"folder"``: ``calibration`` (path), ``image_size``, ``rate_hz``, ``name``, ``units``.
    - ``"rosbag"``: ``bags`` (names or globs), ``left_topic``, ``right_topic``,
      ``tolerance_ns`` (default: frame period / 4), ``every``, ``calibration`` (default: the
      bag's CameraInfo); ``root`` may be the bag itself.
    - ``"synthetic"``: ``frames``, ``seed``, ``image_size``, ``calibration`` (path or
      StereoCalibration), ``workers``, ``progress``: renders into ``root`` when missing or
      different, reuses it when current, and returns the KITTI source over it.

    Raises:
        ConfigError: unknown kind or option.
        SourceError: the layout under ``root`` is incomplete (the message names what is missing).
    """
    allowed = source_options(kind)
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ConfigError(
            f"{kind} source: unknown option {', '.join(map(repr, unknown))}, expected some of "
            f"{', '.join(allowed)}"
        )
    return _factory(kind)(root, **options)


def open_source_to_read(kind: str, root: str | Path, **options: Any) -> SequenceSource:
    """:func:`open_source` for the verbs that only read a source (``frames``, ``check
    --pairs``, ``monitor``): a synthetic sequence already rendered under ``root`` is read as it
    is when no rendering option (frames, seed, size, calibration) is given; every other case
    is :func:`open_source`."""
    if kind == "synthetic" and not options:
        from calq_datagen.sources.synthetic import rendered_synthetic_source

        source = rendered_synthetic_source(root)
        if source is not None:
            return source
    return open_source(kind, root, **options)

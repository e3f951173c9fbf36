"""The stereo calibration in a bag's ``sensor_msgs/CameraInfo`` topics, and which two image
topics of a bag are its stereo pair.

The CameraInfo topics sit beside the image topics (``/cam0/image_raw`` ->
``/cam0/camera_info``); every message of one must repeat its first. The messages become a
calibration through :mod:`calq_datagen.formats.camerainfo`. Used by the ``rosbag`` calibration
format (:func:`calq_datagen.formats.load_calibration`) and the ``rosbag`` frame source
(:class:`calq_datagen.sources.rosbag.RosbagSource`).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from calq_common.errors import CalibrationError, ConfigError, SourceError
from calq_common.naming import natural_key
from calq_datagen.bags.messages import (
    CAMERA_INFO_TYPE,
    IMAGE_TYPES,
    iter_topic,
    reader,
    topic_types,
)
from calq_datagen.formats.camerainfo import camera_info, same_calibration, stereo_from_camera_info
from calq_datagen.geometry.calibration import StereoCalibration


class NoCameraInfoError(SourceError):
    """A bag without a ``sensor_msgs/CameraInfo`` pair, and no calibration given."""


_PARTNERS = (("left", "right"), ("Left", "Right"), ("cam0", "cam1"), ("infra1", "infra2"))


def info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic: ``/cam0/image_raw`` -> ``/cam0/camera_info``."""
    return image_topic.rsplit("/", 1)[0] + "/camera_info"


def choose_topics(
    types: dict[str, str], left: str | None, right: str | None, where: str
) -> tuple[str, str, str | None]:
    """The (left, right) image topics and a note when they were detected, not given.

    Raises:
        SourceError: a given topic missing or not an image, or no clear pair (listing the
            image topics found).
    """
    images = sorted((t for t, ty in types.items() if ty in IMAGE_TYPES), key=natural_key)
    found = ", ".join(images) or "none"
    if left is not None or right is not None:
        if left is None or right is None:
            raise ConfigError("left_topic, right_topic: give both or neither")
        for option, topic in (("left_topic", left), ("right_topic", right)):
            if topic not in types:
                raise SourceError(f"{where}: {option}: no topic {topic} (image topics: {found})")
            if types[topic] not in IMAGE_TYPES:
                raise SourceError(
                    f"{where}: {option}: {topic} is a {types[topic]}, expected "
                    "sensor_msgs/Image or sensor_msgs/CompressedImage"
                )
        return left, right, None
    pairs = [(a, b) for a in images for b in images if a != b and _partners(a, b)]
    if len(images) == 2:
        pairs = [(images[0], images[1])]
    if len(pairs) != 1:
        raise SourceError(
            f"{where}: {len(images)} image topics ({found}), cannot tell the stereo pair; "
            "set left_topic and right_topic"
        )
    a, b = pairs[0]
    return a, b, f"topics detected: left {a}, right {b}"


def _partners(a: str, b: str) -> bool:
    return any(x in a and a.replace(x, y) == b for x, y in _PARTNERS)


def _first_info(bag: Path, topic: str):
    """The CameraInfo of ``topic``: its first message, which every later one must repeat."""
    first = None
    for ref, msg in iter_topic(reader(bag), topic):
        info = camera_info(msg, f"{bag}:{topic}")
        if first is None:
            first = info
        elif not same_calibration(first, info):
            raise CalibrationError(
                f"CameraInfo changes during the bag (at receive time {ref.time_ns} ns), "
                "expected one calibration",
                first.where,
                "K",
            )
    if first is None:
        raise CalibrationError("no message on the CameraInfo topic", f"{bag}:{topic}", "K")
    return first


def bag_calibration(
    bag: Path, topics: tuple[str, str] | None = None, image_topics: Iterable[str] = ()
) -> StereoCalibration:
    """The stereo calibration in a bag's CameraInfo topics.

    Args:
        bag: a ``.bag`` file or ROS 2 bag folder.
        topics: the (left, right) CameraInfo topics; default those beside ``image_topics``, or
            the bag's two CameraInfo topics in name order, or those beside its image pair.

    Raises:
        NoCameraInfoError: no CameraInfo pair in the bag (listing what exists).
        CalibrationError: an unusable CameraInfo (all zeros, an unknown model, ...).
    """
    types = topic_types(reader(bag))
    infos = sorted((t for t, ty in types.items() if ty == CAMERA_INFO_TYPE), key=natural_key)
    if topics is None:
        images = list(image_topics)
        if not images and len(infos) != 2:
            try:
                images = list(choose_topics(types, None, None, str(bag))[:2])
            except SourceError:
                images = []
        beside = tuple(info_topic(t) for t in images)
        if len(beside) == 2 and all(t in infos for t in beside):
            topics = (beside[0], beside[1])
        elif len(infos) == 2 and not images:
            topics = (infos[0], infos[1])
        else:
            expected = " and ".join(beside) or "two CameraInfo topics"
            raise NoCameraInfoError(
                f"{bag}: no sensor_msgs/CameraInfo pair (expected {expected}; CameraInfo topics: "
                f"{', '.join(infos) or 'none'}); give a calibration file as calibration"
            )
    for t in topics:
        if types.get(t) != CAMERA_INFO_TYPE:
            raise SourceError(f"{bag}: no sensor_msgs/CameraInfo topic {t}")
    left, right = (_first_info(bag, t) for t in topics)
    source = f"ROS bag {bag}: CameraInfo {topics[0]}, {topics[1]}"
    return stereo_from_camera_info(left, right, source)

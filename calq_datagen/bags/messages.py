"""Reading ROS bags: finding them, opening them once per process, one message by reference, and
turning ``sensor_msgs/Image`` and ``sensor_msgs/CompressedImage`` into calq's image arrays.

A bag is a ROS 1 ``.bag`` file or a ROS 2 bag folder (``metadata.yaml`` next to its sqlite3
``.db3`` or ``.mcap`` files). Bags are read with the pure-Python ``rosbags`` library (the
``ros`` extra: ``pip install 'calq[ros]'``); no ROS installation is needed. Nothing here loads
a whole bag: a :class:`MessageRef` names one message (bag, topic, receive time, position among
the topic's messages of that time) and :func:`read_message` reads just that one, through a small
per-process cache of open readers, so that worker processes can load frames independently.
"""

from __future__ import annotations

import fnmatch
import os
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calq_common.errors import ImageError, SourceError
from calq_common.images import quiet_opencv
from calq_common.naming import natural_key

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_CACHE_SIZE = 4  # open readers kept per process
_readers: OrderedDict[tuple[int, Path], Any] = OrderedDict()

# ROS Bayer encodings -> OpenCV codes. OpenCV names a Bayer pattern by the second row's second
# and third pixels, so ROS ``rggb`` (first row R G) is OpenCV ``BG`` (as cv_bridge maps it).
_BAYER = {
    "bayer_rggb8": cv2.COLOR_BayerBG2RGB,
    "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
    "bayer_gbrg8": cv2.COLOR_BayerGR2RGB,
    "bayer_grbg8": cv2.COLOR_BayerGB2RGB,
}
_CHANNELS = {"mono8": 1, "mono16": 1, "8UC1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}
ENCODINGS = (*_CHANNELS, *_BAYER)


@dataclass(frozen=True)
class MessageRef:
    """One message of a bag: ``bag`` (a ``.bag`` file or ROS 2 bag folder), ``topic``, the
    receive time ``time_ns`` (ns, as stored in the bag) and ``ordinal``, its position among the
    topic's messages received at that same time (almost always 0)."""

    bag: Path
    topic: str
    time_ns: int
    ordinal: int = 0

    def name(self) -> str:
        """``<bag>:<topic>@<time_ns>``, for messages."""
        return f"{self.bag}:{self.topic}@{self.time_ns}"


def is_bag(path: Path) -> bool:
    """A ROS 1 ``.bag`` file or a ROS 2 bag folder (one holding ``metadata.yaml``)."""
    if path.is_file():
        return path.suffix == ".bag"
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bag_name(bag: Path) -> str:
    """The sequence name of a bag: the stem of a ``.bag`` file, the name of a ROS 2 folder."""
    return bag.stem if bag.is_file() else bag.name


def _entries(root: Path) -> dict[str, list[Path]]:
    """Sequence name -> bags of the entries of ``root``: a bag is one sequence, and so is a
    folder of ROS 1 ``.bag`` files (a split recording, read in name order)."""
    out: dict[str, list[Path]] = {}
    for p in sorted(root.iterdir(), key=lambda q: natural_key(q.name)):
        parts = [p] if is_bag(p) else []
        if not parts and p.is_dir():
            parts = sorted(
                (q for q in p.glob("*.bag") if q.is_file()), key=lambda q: natural_key(q.name)
            )
        if parts:
            name = bag_name(p)
            if name in out:
                raise SourceError(f"{root}: two bags are sequence {name!r}, expected one")
            out[name] = parts
    return out


def find_sequences(
    root: Path, patterns: str | Iterable[str] | None = None
) -> list[tuple[str, list[Path]]]:
    """The sequences under ``root`` as ``(name, bags)``: ``root`` itself when it is a bag, else
    its entries (bags, folders of ``.bag`` files) whose name or file name matches ``patterns``
    (names or globs; None: all), in name order.

    Raises:
        SourceError: no bag, or a pattern matching none (listing what exists).
    """
    if is_bag(root):
        return [(bag_name(root), [root])]
    if not root.is_dir():
        raise SourceError(f"{root}: no such file or folder, expected a ROS bag or a folder of bags")
    found = _entries(root)
    if not found:
        raise SourceError(
            f"{root}: no ROS bag (expected *.bag files, ROS 2 bag folders with metadata.yaml, "
            "or folders of *.bag files)"
        )
    if patterns is None:
        return list(found.items())
    chosen: set[str] = set()
    for pat in [patterns] if isinstance(patterns, str) else list(patterns):
        hit = {n for n, bags in found.items() if _matches(n, bags, root, pat)}
        if not hit:
            names = ", ".join(list(found)[:8]) or "none"
            raise SourceError(f"bags: no ROS bag matching {pat!r} in {root} (found: {names})")
        chosen |= hit
    return [(n, bags) for n, bags in found.items() if n in chosen]


def _matches(name: str, bags: list[Path], root: Path, pattern: str) -> bool:
    entry = bags[0] if bags[0].parent == root else bags[0].parent
    return any(fnmatch.fnmatchcase(n, pattern) for n in (name, entry.name))


def _rosbags() -> Any:
    try:
        from rosbags import highlevel, typesys
    except ImportError as exc:
        raise SourceError(
            "reading ROS bags needs the rosbags package (pip install 'calq[ros]')"
        ) from exc
    return highlevel, typesys


def open_bag(bag: Path) -> Any:
    """An open ``rosbags.highlevel.AnyReader`` over one bag (close it, or use :func:`reader`).

    Raises:
        SourceError: naming the bag when it is missing, unreadable or not a bag.
    """
    highlevel, typesys = _rosbags()
    store = typesys.get_typestore(typesys.Stores.LATEST)  # for bags without message definitions
    try:
        r = highlevel.AnyReader([Path(bag)], default_typestore=store)
        r.open()
    except (highlevel.AnyReaderError, OSError, ValueError, KeyError) as exc:
        detail = " ".join(str(exc).split()) or type(exc).__name__
        raise SourceError(f"{bag}: not a readable ROS bag ({detail})") from exc
    return r


def reader(bag: Path) -> Any:
    """The open reader of ``bag`` in this process (a few are kept; a forked child opens its own)."""
    key = (os.getpid(), Path(bag))
    if key in _readers:
        _readers.move_to_end(key)
        return _readers[key]
    r = open_bag(bag)
    _readers[key] = r
    while len(_readers) > _CACHE_SIZE:
        (pid, _), old = _readers.popitem(last=False)
        if pid == os.getpid():
            old.close()
    return r


def topic_types(r: Any) -> dict[str, str]:
    """Topic -> message type (``sensor_msgs/msg/Image``) of an open reader."""
    return {c.topic: c.msgtype for c in r.connections}


def iter_topic(r: Any, topic: str) -> Iterator[tuple[MessageRef, Any]]:
    """``(ref, message)`` of every message on ``topic`` of the open reader ``r``, in bag order."""
    conns = [c for c in r.connections if c.topic == topic]
    bag = Path(r.paths[0])
    last, ordinal = None, 0
    for conn, t, raw in r.messages(connections=conns):
        ordinal = ordinal + 1 if t == last else 0
        last = t
        yield MessageRef(bag, topic, int(t), ordinal), _deserialize(r, raw, conn.msgtype, bag)


def _deserialize(r: Any, raw: bytes, msgtype: str, bag: Path) -> Any:
    try:
        return r.deserialize(raw, msgtype)
    except Exception as exc:  # rosbags raises its own error types for corrupt data
        raise SourceError(f"{bag}: cannot decode a {msgtype} message ({exc})") from exc


def read_message(ref: MessageRef) -> tuple[Any, str]:
    """The message ``ref`` names and its type, read alone (the per-process reader cache).

    Raises:
        SourceError: the bag has no such topic or message.
    """
    r = reader(ref.bag)
    conns = [c for c in r.connections if c.topic == ref.topic]
    if not conns:
        raise SourceError(f"{ref.bag}: no topic {ref.topic}")
    messages = r.messages(connections=conns, start=ref.time_ns, stop=ref.time_ns + 1)
    for seen, (conn, _, raw) in enumerate(messages):
        if seen == ref.ordinal:
            return _deserialize(r, raw, conn.msgtype, ref.bag), conn.msgtype
    raise SourceError(f"{ref.name()}: no such message in the bag (was it rewritten?)")


def stamp_ns(msg: Any) -> int:
    """``msg.header.stamp`` in nanoseconds."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(getattr(s, "nanosec", getattr(s, "nsec", 0)))


def decode_image(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """An image message as ``(H, W, 3)`` RGB or ``(H, W)`` gray uint8, as ``read_image`` gives.

    ``mono16`` keeps its high byte (``>> 8``); Bayer images are demosaiced to RGB; alpha is
    dropped. ``where`` names the message in errors.

    Raises:
        ImageError: an unsupported encoding or format (naming ``where`` and it), or bad data.
    """
    check_encoding(msg, msgtype, where)
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return _decode_compressed(msg, where)
    enc = str(msg.encoding)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    wide = enc == "mono16"
    ch = _CHANNELS.get(enc, 1)
    row = w * ch * (2 if wide else 1)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * h or h <= 0 or w <= 0:
        raise ImageError(
            f"{where}: {enc} image {w}x{h} needs {row} bytes per row and {step * h} in all, "
            f"got step {step} and {data.size} bytes"
        )
    rows = data[: step * h].reshape(h, step)[:, :row]
    if wide:
        order = ">u2" if msg.is_bigendian else "<u2"
        return np.ascontiguousarray((rows.copy().view(order) >> 8).astype(np.uint8))
    if enc in _BAYER:
        return cv2.cvtColor(np.ascontiguousarray(rows), _BAYER[enc])
    img = rows.reshape(h, w, ch) if ch > 1 else rows
    if enc.startswith("bgr"):
        img = img[:, :, 2::-1]
    elif ch == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img)


def _compression(fmt: str) -> str:
    """``jpeg`` of ``"jpeg"``, ``"bgr8; jpeg compressed bgr8"`` (image_transport's format)."""
    words = fmt.split(";")[-1].split()
    return words[0].lower() if words else ""


def check_encoding(msg: Any, msgtype: str, where: str) -> None:
    """ImageError naming ``where`` and the encoding unless :func:`decode_image` can read it."""
    if msgtype == "sensor_msgs/msg/CompressedImage":
        if _compression(str(msg.format)) not in ("jpeg", "jpg", "png"):
            raise ImageError(
                f"{where}: unsupported CompressedImage format {str(msg.format)!r}, "
                "expected jpeg or png"
            )
    elif str(msg.encoding) not in ENCODINGS:
        raise ImageError(
            f"{where}: unsupported image encoding {str(msg.encoding)!r}, expected one of "
            f"{', '.join(ENCODINGS)}"
        )


def _decode_compressed(msg: Any, where: str) -> np.ndarray:
    kind = _compression(str(msg.format))
    data = np.asarray(msg.data, dtype=np.uint8)
    with quiet_opencv():
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{where}: not a decodable {kind} image")
    if img.dtype != np.uint8:
        raise ImageError(f"{where}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 3:
        img = np.ascontiguousarray(img[:, :, 2::-1]) if img.shape[2] >= 3 else img[:, :, 0]
    return img

"""Where live pairs come from: a folder of pairs, a ROS bag, or a frame source of a kind.

A folder with ``left/`` and ``right/`` pairs by file name, in name order (its rig's stored
calibration: ``--calib``, else the folder's own ``calibration.json``, else the trained rig's); a
ROS bag (a ``.bag`` file or a ROS 2 bag folder) is recognised without a kind; any other source
needs its kind
(``kitti``, ``euroc``, ``folder``, ``synthetic``, ``rosbag``:
:func:`calq_datagen.sources.open_source_to_read`, which reads a rendered synthetic sequence as
it is). :func:`open_frames` lists the source (its errors are raised there) and yields each
frame's images only when asked for: listing is cheap (file names; a ROS bag's listing reads
each image message once for its stamp, decoding no image). :func:`open_frame_loaders` gives
each frame as a :class:`FrameLoader` instead, whose :meth:`~FrameLoader.load` raises for that
frame alone, so that a stream can skip a bad frame and go on.

This module is where calq_check meets calq_datagen's frame sources and calibration formats
(calq_train imports neither).
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Callable, Generator, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, TypeVar

import numpy as np

from calq_common.errors import ImageError, SourceError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration

if TYPE_CHECKING:
    from calq_datagen.sources import Frame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
CALIBRATED_KINDS = ("folder", "rosbag")  # sources whose own calibration --calib replaces
FOLDER_CALIBRATION = "calibration.json"  # a folder of pairs' own calibration (as FolderSource's)
# KITTI raw's folder names and date calibration (calq_datagen.sources.kitti's layout).
_KITTI_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")
_KITTI_DRIVE = re.compile(r"^\d{4}_\d{2}_\d{2}_drive_\d{4}_(extract|sync)$")
_KITTI_CALIB = "calib_cam_to_cam.txt"


class CalibrationResolver(Protocol):
    """What reading frames needs of a method: the calibration to rectify with (a
    :class:`calq_check.result.FramePredictor` is one)."""

    def resolve_calibration(self, calib: StereoCalibration | None) -> StereoCalibration:
        """``calib`` checked, or the method's default when ``None``."""


def _dirs(root: Path) -> list[Path]:
    return sorted(p for p in root.iterdir() if p.is_dir())


def _kitti_like(root: Path) -> bool:
    """A drive folder, a date folder holding drives, or a folder of such date folders."""
    if _KITTI_DRIVE.match(root.name):
        return True
    dates = [root] if _KITTI_DATE.match(root.name) or (root / _KITTI_CALIB).is_file() else []
    dates += [d for d in _dirs(root) if _KITTI_DATE.match(d.name)]
    return any(_KITTI_DRIVE.match(p.name) for d in dates for p in _dirs(d))


def source_kinds(root: str | Path) -> tuple[str, ...]:
    """The kinds of frame source whose layout ``root`` has, the likeliest first: ``synthetic``
    (calq's rendered sequence, which is also a ``kitti`` layout), ``kitti`` (date folders with
    drives, a date folder, a drive folder), ``euroc`` (``mav0/`` in ``root`` or in its
    sequence folders), ``folder`` (``left/`` and ``right/``), ``rosbag`` (a bag, or a folder
    holding bags or folders of ``.bag`` files). Empty when none fits (or ``root`` is missing)."""
    from calq_datagen.bags.messages import is_bag
    from calq_datagen.synthetic.sequence import DATE, DRIVE, MARKER

    root = Path(root)
    if not root.is_dir():
        return ("rosbag",) if is_bag(root) else ()
    children = _dirs(root)
    kinds = []
    if (root / DATE / DRIVE / MARKER).is_file():
        kinds.append("synthetic")
    if _kitti_like(root):
        kinds.append("kitti")
    if (root / "mav0").is_dir() or any((c / "mav0").is_dir() for c in children):
        kinds.append("euroc")
    if (root / "left").is_dir() and (root / "right").is_dir():
        kinds.append("folder")
    if (
        is_bag(root)
        or any(is_bag(p) for p in root.iterdir())
        or any(next(c.glob("*.bag"), None) for c in children)
    ):
        kinds.append("rosbag")
    return tuple(kinds)


class KindNeededError(SourceError):
    """A source root read without a kind that does not hold ``left/`` and ``right/``, whose
    layout fits ``kinds`` (:func:`source_kinds`): the message says which to give."""

    def __init__(self, why: str, kinds: Sequence[str]) -> None:
        self.why, self.kinds = why, tuple(kinds)
        super().__init__(self.message())

    def message(self, option: str = "--kind") -> str:
        """The one-line error, naming the kind option as ``option``."""
        fits = " or ".join(self.kinds)
        more = f" (or {', '.join(self.kinds[1:])})" if len(self.kinds) > 1 else ""
        return f"{self.why}; it looks like a {fits} source: give {option} {self.kinds[0]}{more}"


def _kind_hint(root: Path, kind: str, exc: SourceError) -> SourceError:
    """``exc`` of reading ``root`` as ``kind``, with the kinds ``root`` looks like when
    ``kind`` is not one of them."""
    kinds = source_kinds(root)
    if not kinds or kind in kinds:
        return exc
    return SourceError(f"{exc}; {root} looks like a {' or '.join(kinds)} source")


def read_calibration(path: str | Path, **options: Any) -> StereoCalibration:
    """The rig's stored calibration from ``path`` (any format calq reads; ``options``: those of
    :func:`calq_datagen.formats.load_calibration`); its ``source`` names ``path`` (a calq JSON
    keeps the source it was written with: it follows the path)."""
    import dataclasses

    from calq_datagen.formats import load_calibration

    calib = load_calibration(path, **options)
    if str(path) in calib.source:
        return calib
    source = f"{path} ({calib.source})" if calib.source else str(path)
    return dataclasses.replace(calib, source=source)


@dataclass(frozen=True)
class StreamSource:
    """Where live pairs come from: ``root`` and its ``kind`` (None: a folder with ``left/``
    and ``right/``, or a ROS bag)."""

    root: Path
    kind: str | None = None


@dataclass(frozen=True)
class LiveFrame:
    """A raw pair to judge: its name, the images (H, W[, C]) uint8, and the stored
    calibration they are rectified with."""

    name: str
    left: np.ndarray
    right: np.ndarray
    calibration: StereoCalibration


def check_pair_size(
    path_l: Path, path_r: Path, left: np.ndarray, right: np.ndarray, calib: StereoCalibration
) -> None:
    """ImageError naming the file when an image's size is not the calibration's."""
    for p, img in ((path_l, left), (path_r, right)):
        h, w = img.shape[:2]
        if (w, h) != calib.image_size:
            W, H = calib.image_size
            raise ImageError(f"{p}: image is {w}x{h}, the calibration expects {W}x{H}")


def folder_pairs(root: str | Path) -> list[tuple[str, Path, Path]]:
    """``(name, left, right)`` of ``root/left/<name>`` and ``root/right/<name>`` images.

    SourceError when a folder is missing, empty, or a left image has no right partner.
    """
    root = Path(root)
    left_dir, right_dir = root / "left", root / "right"
    for d in (left_dir, right_dir):
        if not d.is_dir():
            raise SourceError(
                f"{root}: expected folders left/ and right/ with the pairs ({d.name}/ missing)"
            )
    lefts = sorted(f for f in left_dir.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not lefts:
        raise SourceError(f"{left_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    pairs = []
    for f in lefts:
        partner = right_dir / f.name
        if not partner.is_file():
            raise SourceError(f"{f}: no right image {partner}")
        pairs.append((f.stem, f, partner))
    return pairs


class FrameLoader(NamedTuple):
    """One frame of a source, not read yet: its name and ``load()``, which reads the images
    (:class:`LiveFrame`); ImageError naming the file when one is unreadable or of another size
    than its calibration."""

    name: str
    load: Callable[[], LiveFrame]


class OpenedFrames(NamedTuple):
    """The lazy frames of a source, and where their calibration comes from (a key of
    :data:`calq_check.result.CALIBRATION_FROM`)."""

    frames: Iterator[LiveFrame]
    calibration_from: str


class OpenedLoaders(NamedTuple):
    """The frames of a source as :class:`FrameLoader` s, and where their calibration comes
    from (as :class:`OpenedFrames`)."""

    loaders: Iterator[FrameLoader]
    calibration_from: str


def open_frames(
    p: CalibrationResolver, src: StreamSource, calib: StereoCalibration | None
) -> OpenedFrames:
    """The frames of ``src`` as a lazy iterator; the source is listed (and its errors
    raised) here, each frame's images are read when it is asked for (the first bad frame
    ends the iteration with its ImageError). ``calib``: the rig's stored calibration (default:
    each frame's own; for a folder of pairs its ``calibration.json``, else the trained rig's)."""
    loaders, origin = open_frame_loaders(p, src, calib)
    return OpenedFrames((f.load() for f in loaders), origin)


def open_frame_loaders(
    p: CalibrationResolver, src: StreamSource, calib: StereoCalibration | None
) -> OpenedLoaders:
    """The frames of ``src`` as :class:`FrameLoader` s (as :func:`open_frames`, but a frame's
    ImageError is raised by its own ``load()``, so the frames after it can still be read)."""
    root = Path(src.root)
    kind = src.kind
    if kind is None:
        from calq_datagen.bags.messages import is_bag

        if not root.exists():
            raise SourceError(
                f"{root}: no such folder or ROS bag, expected a folder with left/ and right/, "
                "a ROS bag, or a frame source (give its kind)"
            )
        kind = "rosbag" if is_bag(root) else None
    if kind is None:
        return _open_folder(p, root, calib)
    from calq_datagen.sources import open_source_to_read

    given = {"calibration": calib} if calib is not None and kind in CALIBRATED_KINDS else {}
    try:
        frames = open_source_to_read(kind, root, **given).frames()
    except SourceError as exc:
        raise _kind_hint(root, kind, exc) from None
    if not frames:
        raise SourceError(f"{root}: source {kind!r} has no frames")
    return OpenedLoaders(_source_frames(p, frames, calib), "given" if calib else "source")


def _open_folder(
    p: CalibrationResolver, root: Path, calib: StereoCalibration | None
) -> OpenedLoaders:
    """A folder with ``left/`` and ``right/`` (:func:`folder_pairs`); without them, the kinds
    of source ``root`` looks like (:class:`KindNeededError`)."""
    try:
        pairs = folder_pairs(root)
    except SourceError as exc:
        kinds = [k for k in source_kinds(root) if k != "folder"]
        if not kinds:
            raise
        raise KindNeededError(str(exc), kinds) from None
    origin = "given" if calib is not None else "trained"
    if calib is None and (root / FOLDER_CALIBRATION).is_file():
        calib, origin = read_calibration(root / FOLDER_CALIBRATION), "folder"
    return OpenedLoaders(_folder_frames(pairs, p.resolve_calibration(calib)), origin)


def _folder_frame(name: str, fl: Path, fr: Path, cal: StereoCalibration) -> LiveFrame:
    img_l, img_r = read_image(fl), read_image(fr)
    check_pair_size(fl, fr, img_l, img_r, cal)
    return LiveFrame(name, img_l, img_r, cal)


def _folder_frames(
    pairs: list[tuple[str, Path, Path]], cal: StereoCalibration
) -> Iterator[FrameLoader]:
    for name, fl, fr in pairs:
        yield FrameLoader(name, partial(_folder_frame, name, fl, fr, cal))


def _source_frame(
    p: CalibrationResolver, frame: Frame, calib: StereoCalibration | None
) -> LiveFrame:
    cal = p.resolve_calibration(calib if calib is not None else frame.calibration)
    img_l, img_r = frame.load()
    check_pair_size(frame.left_path, frame.right_path, img_l, img_r, cal)
    return LiveFrame(frame.frame_id, img_l, img_r, cal)


def _source_frames(
    p: CalibrationResolver, frames: Sequence[Frame], calib: StereoCalibration | None
) -> Iterator[FrameLoader]:
    for frame in frames:
        yield FrameLoader(frame.frame_id, partial(_source_frame, p, frame, calib))


T = TypeVar("T")
R = TypeVar("R")


def prefetched(
    items: Iterable[T], work: Callable[[T], R], ahead: int = 1
) -> Generator[tuple[T, Future[R]], None, None]:
    """Each of ``items`` in order with ``work(item)`` as a future, whose ``result()`` gives its
    value or raises its exception in the caller's turn; ``work`` runs in a worker thread up to
    ``ahead`` items before the one the caller is at (0: no thread, each is run when yielded).

    A stream's next frame is read and matched while the caller fits the current one: OpenCV's
    decoding and tracking and numpy's larger operations release the GIL, so on two cores the
    two overlap. At most ``ahead`` items are read beyond the last one asked for; when the caller
    stops early (a decision, Ctrl-C) they are dropped, and a pending one is cancelled.
    """
    source = iter(items)
    if ahead < 1:
        for item in source:
            done: Future[R] = Future()
            try:
                done.set_result(work(item))
            except Exception as exc:  # re-raised by result(), in the caller's turn
                done.set_exception(exc)
            yield item, done
        return
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="calq-prefetch")
    queue: deque[tuple[T, Future[R]]] = deque()
    try:
        for item in source:
            queue.append((item, pool.submit(work, item)))
            if len(queue) > ahead:
                yield queue.popleft()
        while queue:
            yield queue.popleft()
    finally:
        for _, pending in queue:
            pending.cancel()
        pool.shutdown(wait=False, cancel_futures=True)

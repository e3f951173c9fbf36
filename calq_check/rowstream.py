"""Judging live pairs with the geometric estimator: ``check`` without a checkpoint, ``monitor
--method geometric``, and the estimator beside a network (``check --checkpoint``).

Each frame of a :class:`~calq_check.frames.StreamSource` is rectified with the rig's stored
calibration (or taken as it is, already rectified with it), its rows are matched
(:func:`calq_check.matching.match_rows`) and added to the window's rows, and the estimator
(:func:`calq_check.estimate.estimate`) is run again on all rows so far; the stream stops at the
first decision (valid or recalibrate), or as :class:`calq_check.aggregate.StreamOptions` says.

- **A still scene adds no rows.** The estimator's covariance treats the image cells of every
  frame passed as independent clusters; a frame that repeats the window's view
  (:class:`calq_check.still.StillScene`, on the rectified left image) would shrink the interval
  for nothing, so its rows are not added (the frame is counted as a repeat).
- **A bad frame is skipped.** A frame whose image is unreadable or of another size than its
  calibration, or whose view is blank (fewer than ``BLANK_MATCHES`` matches), is skipped (the
  step says why) and counted; the stream goes on.
- **Rows beyond the band.** The matcher's rows prior keeps matches within ``band_px`` rows
  (:class:`calq_check.matching.MatchSettings`, 8 px), but a rig far out of calibration offsets
  its rows by more: 0.05 rad about x is 50 px at 1392x512, 17 px at 464x172, and gives no match
  at all within 8 px. Such a frame is matched again in a wider band
  (:func:`calq_check.matching.match_rows_widening`, which :class:`RowReader` applies).

Its text is :mod:`calq_check.rowtext`'s; its judgement beside a network's is
:mod:`calq_check.crosscheck`'s.
"""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator, Mapping
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from calq_check.aggregate import UNTIL_DECIDED, StreamOptions
from calq_check.estimate import (
    DEFAULT_TOLERANCES,
    UNCERTAIN,
    Estimate,
    estimate,
)
from calq_check.frames import (
    FrameLoader,
    LiveFrame,
    StreamSource,
    open_frame_loaders,
    prefetched,
)
from calq_check.geometric import RowData, RowField
from calq_check.matching import DEFAULT_MATCHER, MatchSettings
from calq_check.reference import RowReader, calibration_hash, read_reference
from calq_check.result import flag_of
from calq_check.still import StillScene
from calq_common.errors import ConfigError, ImageError, SourceError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration


def estimator_labels(reference: bool) -> tuple[str, ...]:
    """The labels the estimator judges: ``misalignment_px``, and ``depth_error`` with a
    reference (without one the yaw, which makes the depth error, is not read)."""
    return ("misalignment_px", "depth_error") if reference else ("misalignment_px",)


@dataclass(frozen=True)
class RowSettings:
    """How the estimator reads a stream.

    Attributes:
        reference: a reference of ``calq-check reference`` (None: none).
        rectified: the images are already rectified with the stored calibration.
        matcher: ``lk`` or ``sift`` (:mod:`calq_check.matching`).
        tolerances: the given tolerance per label (None or missing: the estimator's default,
            :data:`calq_check.estimate.DEFAULT_TOLERANCES`).
    """

    reference: Path | None = None
    rectified: bool = False
    matcher: str = DEFAULT_MATCHER
    tolerances: Mapping[str, float | None] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class RowRigOf:
    """One stored calibration ready for rows: its reader and the reference field (or None)."""

    calibration: StereoCalibration
    reader: RowReader
    reference: RowField | None


class RowMethod:
    """The estimator for live pairs (a :class:`calq_check.frames.CalibrationResolver`): the
    match settings, the resolved tolerances, and per stored calibration its reader and
    reference (read once, checked against that calibration)."""

    def __init__(self, settings: RowSettings | None = None) -> None:
        self.settings = settings or RowSettings()
        self.match_settings = MatchSettings(matcher=self.settings.matcher)
        given = {k: v for k, v in self.settings.tolerances.items() if v is not None}
        self.tolerances = {k: float(given.get(k, v)) for k, v in DEFAULT_TOLERANCES.items()}
        self._rigs: list[tuple[str, RowRigOf]] = []
        self._lock = threading.Lock()  # a stream's worker thread asks for rigs too

    @property
    def labels(self) -> tuple[str, ...]:
        """The labels this estimator judges (:func:`estimator_labels`)."""
        return estimator_labels(self.settings.reference is not None)

    @property
    def description(self) -> str:
        """``geometric estimator (lk row matches, no reference)`` and the like."""
        s = self.settings
        ref = f"reference {s.reference}" if s.reference is not None else "no reference"
        how = "; images already rectified" if s.rectified else ""
        return f"geometric estimator ({s.matcher} row matches, {ref}{how})"

    def resolve_calibration(self, calib: StereoCalibration | None) -> StereoCalibration:
        """``calib``; ConfigError when there is none (the estimator has no trained rig)."""
        if calib is None:
            raise ConfigError(
                "no stored calibration: give --calib (the geometric estimator has no trained "
                "rig; a folder of pairs may hold its calibration.json)"
            )
        return calib

    def ignored(self) -> tuple[str, ...]:
        """One line when tolerances were given for labels the estimator does not judge."""
        unused = [k for k, t in self.settings.tolerances.items() if t is not None]
        unused = [k for k in unused if k not in self.labels]
        if not unused:
            return ()
        flags = ", ".join(sorted(flag_of(k) for k in unused))
        why = "the geometric estimator judges " + " and ".join(self.labels) + " only"
        if "depth_error" in unused:
            why += " (depth_error with --reference)"
        return (f"{flags} ignored: {why}",)

    def rig(self, calib: StereoCalibration) -> RowRigOf:
        """The reader and reference of ``calib`` (made once per calibration; CalqError when
        the reference was recorded for another calibration)."""
        with self._lock:
            return self._rig(calib)

    def _rig(self, calib: StereoCalibration) -> RowRigOf:
        for _, r in self._rigs:
            if r.calibration is calib:
                return r
        key = calibration_hash(calib)
        for c, r in self._rigs:
            if c == key:
                return r
        s = self.settings
        reader = RowReader(calib, rectified=s.rectified, settings=self.match_settings)
        field = None if s.reference is None else read_reference(s.reference, calib)
        made = RowRigOf(calib, reader, field)
        self._rigs.append((key, made))
        return made

    def rows(self, rig: RowRigOf, left: np.ndarray, right: np.ndarray) -> tuple[RowData, bool]:
        """The rows of a rectified pair, and whether they were matched again in the wide band
        (module docstring)."""
        return rig.reader.rows_and_band(left, right)

    def estimate(self, rows: list[RowData], rig: RowRigOf) -> Estimate:
        """The estimator over ``rows`` (one per frame) of ``rig``."""
        return estimate(rows, rig.calibration, rig.reader.rig, rig.reference, dict(self.tolerances))


PREFETCH = 1  # frames a stream reads and matches ahead in a worker thread (0: none)
BLANK_MATCHES = 10  # fewer matches: a blank, dark or textureless frame, skipped in a stream


class Added(NamedTuple):
    """What a frame gave a window: its matches (0 for a repeat), whether it was a new view
    (False: a repeat, its rows not added), and whether it was matched in the wide band."""

    matches: int
    new_view: bool
    wide: bool = False


class Prepared(NamedTuple):
    """A frame made ready for a window, which needs nothing of the window: its rig, its
    rectified images, and (when matched ahead) its rows and whether they come from the wide
    band, or the ImageError of matching it; ``error``: the ImageError of rectifying it. Each
    error is raised when the frame is added, where the sequential order would raise it."""

    frame: LiveFrame
    rig: RowRigOf
    pair: tuple[np.ndarray, np.ndarray]
    rows: tuple[RowData, bool] | ImageError | None = None
    error: ImageError | None = None

    @property
    def left(self) -> np.ndarray:
        return self.pair[0]


def prepare(method: RowMethod, frame: LiveFrame, match: bool = True) -> Prepared:
    """``frame`` rectified with its rig and (``match``) matched: the window-free part of
    :meth:`RowWindow.add`, which a stream runs a frame ahead in a worker thread. A frame that
    turns out to repeat the view has been matched for nothing (its rows are not added)."""
    rig = method.rig(frame.calibration)
    try:
        pair = rig.reader.rectify(frame.left, frame.right)
    except ImageError as exc:
        return Prepared(frame, rig, (frame.left, frame.right), None, exc)
    rows: tuple[RowData, bool] | ImageError | None = None
    if match:
        try:
            rows = method.rows(rig, *pair)
        except ImageError as exc:
            rows = exc
    return Prepared(frame, rig, pair, rows)


class RowWindow:
    """The rows of the frames of one window and the estimate over them; a frame that repeats
    the view adds none (module docstring), a window's first frame always does. Counts the
    frames read, the repeats and the skipped frames of the window."""

    def __init__(self, method: RowMethod) -> None:
        self.method = method
        self.reset()

    def reset(self) -> None:
        """Start a new window."""
        self.rows: list[RowData] = []
        self.rig: RowRigOf | None = None
        self.estimate: Estimate | None = None
        self.frames = self.repeats = self.skipped = 0

    def skip(self) -> None:
        """Count a frame that could not be read."""
        self.frames += 1
        self.skipped += 1

    def add(
        self,
        frame: LiveFrame | Prepared,
        still: StillScene | None = None,
        new_view: bool = True,
        skip_blank: bool = True,
    ) -> Added:
        """Add ``frame`` (or a frame already rectified and matched, :func:`prepare`): a new
        view (``still`` tells, on the rectified left image; without it, ``new_view``) adds its
        rows and re-estimates. SourceError when its calibration is not the window's;
        ImageError when an image does not fit it, or (``skip_blank``) when it gives fewer than
        ``BLANK_MATCHES`` matches (a blank, dark or textureless view)."""
        ready = frame if isinstance(frame, Prepared) else prepare(self.method, frame, False)
        frame, rig = ready.frame, ready.rig
        if self.rig is not None and rig is not self.rig:
            raise SourceError(
                f"{frame.name}: another stored calibration ({frame.calibration.source}) than "
                f"the frames before it ({self.rig.calibration.source}): judge one rig at a time"
            )
        if ready.error is not None:
            raise ready.error
        if still is not None:
            new_view = still.is_new_view(ready.left)
        if not new_view and self.rows:
            self.frames += 1
            self.repeats += 1
            return Added(0, False)
        got = ready.rows if ready.rows is not None else self.method.rows(rig, *ready.pair)
        if isinstance(got, ImageError):
            raise got
        data, wide = got
        if skip_blank and len(data) < BLANK_MATCHES:  # _step counts it as skipped
            raise ImageError(
                f"{frame.name}: a blank or textureless view ({len(data)} matches; a frame "
                f"needs {BLANK_MATCHES})"
            )
        self.frames += 1
        self.rig = rig
        self.rows.append(data)
        self.estimate = self.method.estimate(self.rows, rig)
        return Added(len(data), True, wide)

    def observe(self, frame: LiveFrame, new_view: bool) -> None:
        """Add a frame another method has read and judged (``new_view``: its own still-scene
        test): the estimator beside a network, on the same frames."""
        self.add(frame, new_view=new_view, skip_blank=False)

    @property
    def labels(self) -> tuple[str, ...]:
        """The labels the estimator judges (their tolerances are not ignored)."""
        return self.method.labels


@dataclass(frozen=True)
class RowStep:
    """One frame of a stream judged by the estimator.

    Attributes:
        index, name: its position from 0 in the stream, its name.
        window_start: the index of its window's first frame.
        estimate: the window's estimate after it (None while no frame has added rows).
        decided: whether that estimate is valid or recalibrate.
        added: what it gave the window (:class:`Added`; None when it was skipped).
        skipped: why it was skipped, one line ("" when it was read).
        frames, repeats, skips: the window's frames read, repeats and skipped frames so far.
    """

    index: int
    name: str
    window_start: int
    estimate: Estimate | None
    decided: bool
    added: Added | None = None
    skipped: str = ""
    frames: int = 1
    repeats: int = 0
    skips: int = 0

    @property
    def verdict(self) -> str:
        """The window's verdict so far (uncertain before any estimate)."""
        return self.estimate.verdict if self.estimate is not None else UNCERTAIN


class RowStream:
    """The estimator over the live frames of ``src``; iterate it for its :class:`RowStep` s.
    Opening lists the source (its errors are raised here); ``used`` holds the calibrations
    of the frames read so far."""

    def __init__(
        self,
        method: RowMethod,
        src: StreamSource,
        calib: StereoCalibration | None = None,
        options: StreamOptions = UNTIL_DECIDED,
        ahead: int = PREFETCH,
    ) -> None:
        self.method = method
        self.options = options
        self.ahead = ahead
        self.window = RowWindow(method)
        self.still = StillScene()
        self.used: list[StereoCalibration] = []
        self._loaders, self.calibration_from = open_frame_loaders(method, src, calib)

    @property
    def calibration(self) -> str:
        """The source of the calibration of the last frame read ("" before the first)."""
        return self.used[-1].source if self.used else ""

    def _prepare(self, loader: FrameLoader) -> Prepared:
        """A frame read and rectified, and matched when read ahead (:func:`prepare`); in the
        worker thread when ``ahead`` is positive."""
        return prepare(self.method, loader.load(), match=self.ahead > 0)

    def _step(self, i: int, loader: FrameLoader, ready: Future[Prepared], start: int) -> RowStep:
        w = self.window
        try:
            got = ready.result()
            if not any(c is got.frame.calibration for c in self.used):
                self.used.append(got.frame.calibration)
            added: Added | None = w.add(got, self.still)
            why = ""
        except ImageError as exc:
            w.skip()
            added, why = None, str(exc)
        est = w.estimate
        decided = est is not None and est.verdict != UNCERTAIN
        return RowStep(
            i, loader.name, start, est, decided, added, why, w.frames, w.repeats, w.skipped
        )

    def __iter__(self) -> Iterator[RowStep]:
        """The steps in frame order. With ``ahead`` > 0 the next ``ahead`` frames are read and
        matched in a worker thread while the window's estimate of this one is fitted (the
        same steps as without: matching needs nothing of the window)."""
        start = 0
        loaders = itertools.islice(self._loaders, self.options.max_frames)
        frames = prefetched(loaders, self._prepare, self.ahead)
        try:
            for i, (loader, ready) in enumerate(frames):
                step = self._step(i, loader, ready, start)
                yield step
                if step.decided and self.options.continuous:
                    self.window.reset()
                    start = i + 1
                elif step.decided and self.options.stop_at_decision:
                    return
        finally:
            frames.close()


@dataclass(frozen=True)
class RowResult:
    """The estimator's verdict on one pair or a stream: its steps, the method, the calibration
    (its source, and ``calibration_from``: a key of
    :data:`calq_check.result.CALIBRATION_FROM`), the tolerances and the warnings."""

    steps: tuple[RowStep, ...]
    method: str
    calibration: str
    calibration_from: str
    tolerances: dict[str, float]
    warnings: tuple[str, ...] = ()

    @property
    def estimate(self) -> Estimate | None:
        """The last window's estimate (None when no frame was read)."""
        return self.steps[-1].estimate if self.steps else None

    @property
    def verdict(self) -> str:
        return self.estimate.verdict if self.estimate is not None else UNCERTAIN


def check_rows(
    method: RowMethod,
    src: StreamSource,
    calib: StereoCalibration | None = None,
    options: StreamOptions = UNTIL_DECIDED,
) -> RowResult:
    """The estimator over the pairs of ``src`` in frame order, stopping at the first decision
    unless ``options`` says otherwise; bad frames are skipped, repeats add no rows."""
    stream = RowStream(method, src, calib, options)
    steps = tuple(stream)
    origin = stream.calibration_from
    return RowResult(
        steps, method.description, stream.calibration, origin, method.tolerances, method.ignored()
    )


def check_row_pair(
    method: RowMethod, left: Path, right: Path, calib: StereoCalibration | None
) -> RowResult:
    """The estimator on one raw pair (files); an unreadable image is an ImageError."""
    from calq_check.frames import check_pair_size

    cal = method.resolve_calibration(calib)
    img_l, img_r = read_image(left), read_image(right)
    check_pair_size(left, right, img_l, img_r, cal)
    window = RowWindow(method)
    added = window.add(LiveFrame(Path(left).name, img_l, img_r, cal))
    est = window.estimate
    step = RowStep(0, Path(left).name, 0, est, est is not None and est.verdict != UNCERTAIN, added)
    return RowResult(
        (step,), method.description, cal.source, "given", method.tolerances, method.ignored()
    )

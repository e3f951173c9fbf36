"""Frames of stereo sequences, and the logic every source shares.

A source (KITTI raw, EuRoC, a plain folder, the synthetic street) finds the sequences under a
root, lists each camera's images, pairs left and right images by key (file stem, or timestamp
within a tolerance), and yields :class:`Frame` objects that hold paths only: images are read
lazily by :meth:`Frame.load`. Subclasses only declare their layout (:meth:`SequenceSource._layouts`
and, where the listing is not a plain folder of images, :meth:`SequenceSource._entries`);
listing, pairing, reporting and the errors naming what is missing live here once.

Frames missing on one side are never paired by position: they are counted, and the first few
names are kept, in :attr:`SequenceSource.report`.
"""

from __future__ import annotations

import fnmatch
import hashlib
from abc import ABC, abstractmethod
from bisect import bisect_left
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Protocol, TypeVar

import numpy as np

from calq_common.errors import ConfigError, ImageError, SourceError
from calq_common.images import read_image
from calq_common.naming import natural_key
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.frame import StereoFrame

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")
FIRST_NAMES = 5  # unmatched names kept per side in a report


def read_text_file(path: Path) -> str:
    """The UTF-8 text of a layout's index file (timestamps, ``data.csv``); SourceError naming
    the file when it is unreadable or not UTF-8 text."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise SourceError(f"{path}: not UTF-8 text (byte {exc.start})") from None


@dataclass(frozen=True)
class Frame:
    """One raw stereo pair of a sequence (paths only; :meth:`load` reads the images).

    Attributes:
        frame_id: stable and unique within a dataset, e.g.
            ``"2011_09_26_drive_0048_extract/0000000005"``.
        sequence: the sequence (drive) name, e.g. ``"2011_09_26_drive_0048_extract"``.
        timestamp: seconds (KITTI: POSIX time of the left image; EuRoC: ns / 1e9).
        left_path, right_path: the image files.
        calibration: the sequence's stereo calibration (of these images: raw or rectified).
    """

    frame_id: str
    sequence: str
    timestamp: float
    left_path: Path
    right_path: Path
    calibration: StereoCalibration = field(repr=False)

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right images, ``(H, W, 3)`` RGB or ``(H, W)`` gray uint8.

        Raises:
            ImageError: naming the file, when it is unreadable or its size differs from
                ``calibration.image_size``.
        """
        images = (read_image(self.left_path), read_image(self.right_path))
        w, h = self.calibration.image_size
        for path, img in zip((self.left_path, self.right_path), images, strict=True):
            if img.shape[:2] != (h, w):
                raise ImageError(
                    f"{path}: image is {img.shape[1]}x{img.shape[0]}, expected {w}x{h} "
                    "as in the calibration"
                )
        return images


@dataclass(frozen=True)
class SequenceReport:
    """How one sequence paired: the number of pairs and the images left without a partner.

    ``left_only`` / ``right_only`` count the unmatched images of each side;
    ``first_left_only`` / ``first_right_only`` hold the first few of their names.
    """

    sequence: str
    sides: tuple[str, str]
    pairs: int
    left_only: int = 0
    right_only: int = 0
    first_left_only: tuple[str, ...] = ()
    first_right_only: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def summary(self) -> str:
        """One line, e.g. ``drive: 5 pairs, 1 only in image_02 (0000000010)``."""
        parts = [f"{self.sequence}: {self.pairs} pairs"]
        for side, n, names in (
            (self.sides[0], self.left_only, self.first_left_only),
            (self.sides[1], self.right_only, self.first_right_only),
        ):
            if n:
                more = ", ..." if n > len(names) else ""
                parts.append(f"{n} only in {side} ({', '.join(names)}{more})")
        parts.extend(self.notes)
        return "; ".join(parts)


@dataclass(frozen=True)
class SourceReport:
    """The pairing report of a whole source: one :class:`SequenceReport` per sequence."""

    kind: str
    root: Path
    sequences: tuple[SequenceReport, ...]

    @property
    def pairs(self) -> int:
        return sum(s.pairs for s in self.sequences)

    @property
    def unmatched(self) -> int:
        """Images without a partner, both sides, all sequences."""
        return sum(s.left_only + s.right_only for s in self.sequences)

    def lines(self) -> list[str]:
        head = f"{self.kind} source {self.root}: {self.pairs} pairs in {len(self.sequences)} "
        head += "sequence" if len(self.sequences) == 1 else "sequences"
        if self.unmatched:
            head += f", {self.unmatched} unmatched images"
        return [head] + ["  " + s.summary() for s in self.sequences]


@dataclass(frozen=True)
class Entry:
    """One image found for a side: the name shown in reports, its path, its time (s) if known."""

    name: str
    path: Path
    timestamp: float | None = None


@dataclass(frozen=True)
class SequenceLayout:
    """What a source declares for one sequence: where each camera's images are, its calibration.

    ``sides`` names the two cameras in reports and errors (``image_02``, ``cam0``, ``left``).
    """

    name: str
    left_dir: Path
    right_dir: Path
    calibration: StereoCalibration
    sides: tuple[str, str]
    notes: tuple[str, ...] = ()


def select_names(
    names: Sequence[str], patterns: str | Iterable[str] | None, what: str, option: str, root: Path
) -> list[str]:
    """The ``names`` matched by ``patterns`` (names or globs; None: all), in ``names`` order.

    Raises:
        SourceError: when a pattern matches nothing, listing what exists.
    """
    if patterns is None:
        return list(names)
    pats = [patterns] if isinstance(patterns, str) else list(patterns)
    if not pats:
        raise SourceError(f"{option}: expected at least one {what} name or glob, got none")
    chosen: set[str] = set()
    for pat in pats:
        hit = [n for n in names if fnmatch.fnmatchcase(n, str(pat))]
        if not hit:
            found = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "") or "none"
            raise SourceError(f"{option}: no {what} matching {pat!r} under {root} (found: {found})")
        chosen.update(hit)
    return [n for n in names if n in chosen]


def list_images(folder: Path, side: str) -> list[Path]:
    """Image files directly in ``folder``, naturally sorted.

    Raises:
        SourceError: naming the folder when it is missing or holds no images.
    """
    if not folder.is_dir():
        raise SourceError(f"{folder}: missing, expected the folder of the {side} images")
    files = [p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    if not files:
        raise SourceError(
            f"{folder}: no images for {side} (expected files ending in "
            f"{', '.join(IMAGE_SUFFIXES[:3])}, ...)"
        )
    return sorted(files, key=lambda p: natural_key(p.name))


class SequenceSource(ABC):
    """Base of all sources: the shared listing, pairing, reporting and frame building.

    A subclass declares its layout: :meth:`_layouts` returns one :class:`SequenceLayout` per
    selected sequence (raising :class:`SourceError` naming what is missing; a ``calibration``
    option replaces the dataset's own, see :meth:`_calibration_override`), and optionally
    overrides :meth:`_entries` (default: the images of a folder keyed by file stem) and
    :attr:`tolerance` (pairing of integer keys within a tolerance, default exact).

    ``frames()`` is cheap (paths only) and cached; ``report`` is available after it.
    """

    kind: ClassVar[str] = "source"
    tolerance: int = 0

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise SourceError(f"{self.root}: no such folder, expected a {self.kind} dataset root")
        self._frames: list[Frame] | None = None
        self._report: SourceReport | None = None

    def _calibration_override(
        self, value: str | Path | Sequence[str | Path] | StereoCalibration | None
    ) -> StereoCalibration | None:
        """A calibration given instead of the dataset's own: a StereoCalibration or a path (any
        supported format; relative paths are tried as given, then under ``root``)."""
        if value is None or isinstance(value, StereoCalibration):
            return value
        from calq_datagen.formats import load_calibration

        if isinstance(value, str | Path):
            return load_calibration(self._existing(value))
        return load_calibration([self._existing(p) for p in value])

    def _existing(self, value: str | Path) -> Path:
        p = Path(value)
        for candidate in (p, self.root / p):
            if candidate.exists():
                return candidate
        raise SourceError(f"{p}: missing, expected the calibration given as calibration")

    # -- what subclasses declare ---------------------------------------------------------

    @abstractmethod
    def _layouts(self) -> list[SequenceLayout]:
        """The selected sequences, in order."""

    def _entries(self, layout: SequenceLayout, side: int) -> dict[object, Entry]:
        """The images of one side (0 left, 1 right), keyed for pairing (default: file stem)."""
        folder = layout.right_dir if side else layout.left_dir
        out: dict[object, Entry] = {}
        for p in list_images(folder, layout.sides[side]):
            if p.stem in out:
                raise SourceError(
                    f"{folder}: {out[p.stem].name} and {p.name} share the name {p.stem!r}, "
                    "expected one image per frame"
                )
            out[p.stem] = Entry(p.name, p)
        return out

    def _timestamp(self, layout: SequenceLayout, key: object, left: Entry, index: int) -> float:
        """Seconds for a pair without a known time: its position in the sequence at 10 Hz."""
        return left.timestamp if left.timestamp is not None else index / 10.0

    # -- shared logic --------------------------------------------------------------------

    def frames(self) -> list[Frame]:
        """All pairs of the selected sequences, ordered by sequence then key."""
        if self._frames is None:
            frames: list[Frame] = []
            reports: list[SequenceReport] = []
            for layout in self._layouts():
                left, right = self._entries(layout, 0), self._entries(layout, 1)
                pairs, left_only, right_only = pair_keys(left, right, self.tolerance)
                if not pairs:
                    raise SourceError(self._no_pairs_message(layout, left, right))
                for i, (kl, kr) in enumerate(pairs):
                    el, er = left[kl], right[kr]
                    frames.append(
                        Frame(
                            frame_id=f"{layout.name}/{Path(el.name).stem}",
                            sequence=layout.name,
                            timestamp=float(self._timestamp(layout, kl, el, i)),
                            left_path=el.path,
                            right_path=er.path,
                            calibration=layout.calibration,
                        )
                    )
                reports.append(
                    SequenceReport(
                        sequence=layout.name,
                        sides=layout.sides,
                        pairs=len(pairs),
                        left_only=len(left_only),
                        right_only=len(right_only),
                        first_left_only=tuple(left[k].name for k in left_only[:FIRST_NAMES]),
                        first_right_only=tuple(right[k].name for k in right_only[:FIRST_NAMES]),
                        notes=layout.notes,
                    )
                )
            self._frames = frames
            self._report = SourceReport(self.kind, self.root, tuple(reports))
        return list(self._frames)

    @property
    def report(self) -> SourceReport:
        """Pairs and unmatched images per sequence (lists the frames on first access)."""
        if self._report is None:
            self.frames()
        assert self._report is not None
        return self._report

    def _no_pairs_message(self, layout: SequenceLayout, left: dict, right: dict) -> str:
        a, b = layout.sides
        first_l = ", ".join(e.name for e in list(left.values())[:3])
        first_r = ", ".join(e.name for e in list(right.values())[:3])
        how = f"within {self.tolerance} ns" if self.tolerance else "with the same key"
        return (
            f"{layout.name}: no {a} image has a {b} partner {how} "
            f"({len(left)} in {a}: {first_l}, ...; {len(right)} in {b}: {first_r}, ...)"
        )


def pair_keys(
    left: dict, right: dict, tolerance: int = 0
) -> tuple[list[tuple[object, object]], list, list]:
    """Pair the keys of two sides: equal keys, or integer keys at most ``tolerance`` apart.

    With a tolerance, the closest candidate pairs are taken first and each key is used once.

    Returns:
        ``(pairs, left_only, right_only)``: pairs ``(left_key, right_key)`` ordered by left key,
        and the unmatched keys of each side, sorted.
    """
    if tolerance <= 0:
        common = set(left) & set(right)
        pairs = [(k, k) for k in _sorted(common)]
        return pairs, _sorted(set(left) - common), _sorted(set(right) - common)
    lk, rk = sorted(left), sorted(right)  # integer keys
    candidates = []
    for a in lk:
        j = bisect_left(rk, a - tolerance)
        while j < len(rk) and rk[j] <= a + tolerance:
            candidates.append((abs(rk[j] - a), a, rk[j]))
            j += 1
    used_l, used_r, pairs = set(), set(), []
    for _, a, b in sorted(candidates):
        if a not in used_l and b not in used_r:
            used_l.add(a)
            used_r.add(b)
            pairs.append((a, b))
    pairs.sort()
    return pairs, [k for k in lk if k not in used_l], [k for k in rk if k not in used_r]


def _sorted(keys: Iterable) -> list:
    return sorted(keys, key=lambda k: natural_key(k) if isinstance(k, str) else (k,))


# -- splits -------------------------------------------------------------------------------------


def single_calibration(frames: Sequence[StereoFrame]) -> StereoCalibration:
    """The one calibration that all ``frames`` share; SourceError naming the first that differs.

    One pipeline (and one odometry run) is one rig: frames of several rigs are refused.
    """
    if not frames:
        raise SourceError("no frames")
    calib = frames[0].calibration
    for f in frames[1:]:
        if f.calibration is not calib and f.calibration != calib:
            raise SourceError(
                f"frame {f.frame_id}: its calibration differs from that of {frames[0].frame_id}; "
                "one pipeline is one rig (split the sources into separate pipelines)"
            )
    return calib


def _draw(seed: int, frame_id: str) -> float:
    """A uniform number in [0, 1) fixed by ``(seed, frame_id)`` alone."""
    digest = hashlib.blake2b(f"{int(seed)}\x00{frame_id}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") / 2.0**64


class _Identified(Protocol):
    """Anything with a frame id: a :class:`Frame`, or a pair listed without a calibration."""

    @property
    def frame_id(self) -> str: ...


_F = TypeVar("_F", bound=_Identified)
_S = TypeVar("_S", bound=StereoFrame)


def split_frames(frames: Sequence[_F], ratio: float = 0.8, seed: int = 0) -> dict[str, list[_F]]:
    """Split by frame: each frame goes to ``train`` when its draw is below ``ratio``, else ``test``.

    The draw of a frame depends only on ``(seed, frame_id)``, so the split is deterministic and
    adding frames never moves the others. With at least two frames and ``0 < ratio < 1``, both
    splits are non-empty: if the draws put every frame on one side, the frame whose draw lies
    closest to ``ratio`` moves to the other. Input order is kept within each split.

    Raises:
        ConfigError: ``ratio`` outside [0, 1].
        SourceError: two frames share a frame id.
    """
    if not 0.0 <= float(ratio) <= 1.0:
        raise ConfigError(f"split ratio: expected a number in [0, 1], got {ratio!r}")
    _check_unique(frames)
    draws = [_draw(seed, f.frame_id) for f in frames]
    train = [u < ratio for u in draws]
    if len(frames) >= 2 and 0.0 < ratio < 1.0 and len(set(train)) == 1:
        i = min(range(len(frames)), key=lambda k: (abs(draws[k] - ratio), frames[k].frame_id))
        train[i] = not train[i]
    return {
        "train": [f for f, t in zip(frames, train, strict=True) if t],
        "test": [f for f, t in zip(frames, train, strict=True) if not t],
    }


def split_by_sequence(
    frames: Sequence[_S], test_sequences: str | Iterable[str]
) -> dict[str, list[_S]]:
    """Split by sequence: frames of sequences matching ``test_sequences`` (names or globs) go to
    ``test``, all others to ``train``.

    Raises:
        ConfigError: a pattern matching no sequence, or no sequence left for training.
    """
    _check_unique(frames)
    names = list(dict.fromkeys(f.sequence for f in frames))
    pats = [test_sequences] if isinstance(test_sequences, str) else list(test_sequences)
    if not pats:
        raise ConfigError("test_sequences: expected at least one sequence name or glob")
    test: set[str] = set()
    for pat in pats:
        hit = [n for n in names if fnmatch.fnmatchcase(n, str(pat))]
        if not hit:
            raise ConfigError(
                f"test_sequences: {pat!r} matches no sequence (found: {', '.join(names)})"
            )
        test.update(hit)
    if test == set(names):
        raise ConfigError(
            "test_sequences: every sequence is a test sequence; expected at least one left "
            f"for training (found: {', '.join(names)})"
        )
    return {
        "train": [f for f in frames if f.sequence not in test],
        "test": [f for f in frames if f.sequence in test],
    }


def _check_unique(frames: Sequence[_Identified]) -> None:
    seen: set[str] = set()
    for f in frames:
        if f.frame_id in seen:
            raise SourceError(f"frame id {f.frame_id!r} appears twice, expected unique frame ids")
        seen.add(f.frame_id)

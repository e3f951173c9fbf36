"""ROS 1 and ROS 2 bags as a frame source (the ``ros`` extra: ``pip install 'calq[ros]'``).

Layout (``root`` is one sequence, or a folder of them)::

    root/
        MH_01_easy.bag                  ROS 1 bag: sequence MH_01_easy
        field_run/                      ROS 2 bag folder: sequence field_run
            metadata.yaml
            field_run_0.db3 | .mcap     sqlite3 or MCAP storage (split files are one bag)
        long_run/                       a folder of ROS 1 bags: sequence long_run, a recording
            long_run_0.bag ...          split by ``rosbag record --split`` (read in name order)

``bags`` selects sequences by name or glob (``MH_01_easy``, ``*.bag``; default all); ``root``
may also be one bag. The stereo images are two topics of
``sensor_msgs/Image`` (``mono8 mono16 bgr8 rgb8 rgba8 bgra8 bayer_*``) or
``sensor_msgs/CompressedImage`` (jpeg, png): ``left_topic`` and ``right_topic``, by default the
bag's two image topics (in name order), or the one pair that differs by left/right or
cam0/cam1. Left and right messages pair by ``header.stamp``, at most ``tolerance_ns`` apart
(default a quarter of the frame period, the median stamp step of the left topic), closest
first, each message used once; unpaired messages are counted in :attr:`report` like the EuRoC
source's. ``every: N`` keeps every N-th pair. Frame ids are ``<sequence>/<left stamp ns>``,
timestamps the left stamp in seconds.

The calibration is ``calibration`` (a file in any supported format) or else the bag's
``sensor_msgs/CameraInfo`` topics next to the image topics (``/cam0/image_raw`` ->
``/cam0/camera_info``), see :mod:`calq_datagen.bags.calibration`. Listing the pairs needs
none: :meth:`RosbagSource.list_pairs` pairs a bag without ``CameraInfo`` too.

Listing reads every message of the two image topics once (for its header stamp); a frame holds
only references (:class:`~calq_datagen.bags.messages.MessageRef`) and :meth:`BagFrame.load`
reads its two messages alone, in any process.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np

from calq_common.errors import ConfigError, ImageError, SourceError
from calq_datagen.bags.calibration import bag_calibration, choose_topics
from calq_datagen.bags.messages import (
    MessageRef,
    check_encoding,
    decode_image,
    find_sequences,
    iter_topic,
    read_message,
    reader,
    stamp_ns,
    topic_types,
)
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.base import (
    FIRST_NAMES,
    Frame,
    SequenceLayout,
    SequenceReport,
    SequenceSource,
    SourceReport,
    pair_keys,
)

TOLERANCE_FRACTION = 4  # default tolerance: the frame period / 4


@dataclass(frozen=True)
class BagPair:
    """A stereo pair of a bag as listed without a calibration: its frame id, sequence and the
    left stamp in seconds (:meth:`RosbagSource.list_pairs`)."""

    frame_id: str
    sequence: str
    timestamp: float


@dataclass(frozen=True)
class _Matched:
    """How one sequence's two image topics paired: the messages by stamp, the kept pairs of
    stamps, the unpaired stamps of each side and the notes for the report."""

    left: dict[int, MessageRef]
    right: dict[int, MessageRef]
    kept: list[tuple[int, int]]
    left_only: list[int]
    right_only: list[int]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class BagFrame(Frame):
    """A stereo pair in a bag. ``left_path``/``right_path`` name the messages
    (``<bag>/<topic>/<stamp_ns>``, not files); ``left_ref``/``right_ref`` locate them."""

    left_ref: MessageRef
    right_ref: MessageRef

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right images, ``(H, W, 3)`` RGB or ``(H, W)`` gray uint8.

        Raises:
            ImageError: naming the message, for an unsupported encoding or an image whose size
                differs from ``calibration.image_size``.
        """
        w, h = self.calibration.image_size
        images = []
        for ref in (self.left_ref, self.right_ref):
            msg, msgtype = read_message(ref)
            img = decode_image(msg, msgtype, ref.name())
            if img.shape[:2] != (h, w):
                raise ImageError(
                    f"{ref.name()}: image is {img.shape[1]}x{img.shape[0]}, expected {w}x{h} "
                    "as in the calibration"
                )
            images.append(img)
        return images[0], images[1]


@dataclass(frozen=True)
class _Sequence:
    """One sequence of bags with its chosen topics."""

    name: str
    bags: tuple[Path, ...]
    topics: tuple[str, str]
    notes: tuple[str, ...]


class RosbagSource(SequenceSource):
    """Frames of ROS 1 / ROS 2 bags (see the module docstring for the layout).

    Args:
        root: a ``.bag`` file, a ROS 2 bag folder, or a folder of bags.
        bags: names or globs of the bags in ``root`` (default all).
        left_topic, right_topic: the image topics (default: detected; give both or neither).
        tolerance_ns: largest stamp difference of a pair, ns (default: frame period / 4).
        every: keep every N-th pair (default 1: all).
        calibration: a calibration (file in any format, or StereoCalibration) instead of the
            bag's CameraInfo.
    """

    kind = "rosbag"

    def __init__(
        self,
        root: str | Path,
        bags: str | Iterable[str] | None = None,
        left_topic: str | None = None,
        right_topic: str | None = None,
        tolerance_ns: int | None = None,
        every: int = 1,
        calibration: str | Path | StereoCalibration | None = None,
    ):
        path = Path(root)
        super().__init__(path.parent if path.is_file() else path)
        self.root = path
        for option, value, low in (("tolerance_ns", tolerance_ns, 0), ("every", every, 1)):
            ok = value is None and option == "tolerance_ns"
            ok = ok or (isinstance(value, int) and not isinstance(value, bool) and value >= low)
            if not ok:
                raise ConfigError(f"{option}: expected a whole number >= {low}, got {value!r}")
        self.bags = bags
        self.topics = (left_topic, right_topic)
        self.tolerance_ns = tolerance_ns
        self.every = int(every)
        self.calibration = self._calibration_override(calibration)
        self._sequences: dict[str, _Sequence] = {}

    def _select(self) -> list[_Sequence]:
        out = []
        for name, group in find_sequences(self.root, self.bags):
            types: dict[str, str] = {}
            for bag in group:
                types.update(topic_types(reader(bag)))
            where = str(group[0]) if len(group) == 1 else f"{self.root} ({len(group)} bags)"
            left, right, note = choose_topics(types, *self.topics, where)
            out.append(_Sequence(name, tuple(group), (left, right), (note,) if note else ()))
        return out

    def _layouts(self) -> list[SequenceLayout]:
        """One layout per sequence: the first bag stands for both cameras' "folder"."""
        layouts = []
        for seq in self._select():
            self._sequences[seq.name] = seq
            calib = self.calibration or bag_calibration(seq.bags[0], image_topics=seq.topics)
            layouts.append(
                SequenceLayout(seq.name, seq.bags[0], seq.bags[0], calib, seq.topics, seq.notes)
            )
        return layouts

    def _side(self, seq: _Sequence, side: int) -> dict[int, MessageRef]:
        """``header.stamp`` (ns) -> message, for one image topic over the sequence's bags."""
        topic = seq.topics[side]
        out: dict[int, MessageRef] = {}
        for bag in seq.bags:
            for ref, msg in iter_topic(reader(bag), topic):
                if not out:
                    check_encoding(msg, topic_types(reader(bag))[topic], f"{bag}:{topic}")
                s = stamp_ns(msg)
                if s in out:
                    raise SourceError(
                        f"{ref.name()}: header.stamp {s} appears twice on {topic}, expected one "
                        "image per stamp"
                    )
                out[s] = ref
        if not out:
            raise SourceError(f"{seq.bags[0]}: no message on {topic}")
        return out

    def _tolerance(self, stamps: Iterable[int]) -> tuple[int, str | None]:
        """The pairing tolerance (ns) and, when derived from the bag, a note saying so."""
        if self.tolerance_ns is not None:
            return int(self.tolerance_ns), None
        steps = np.diff(np.asarray(sorted(stamps), dtype=np.int64))
        steps = steps[steps > 0]
        if not steps.size:
            return 0, None
        period = int(np.median(steps.astype(np.float64)))
        tol = period // TOLERANCE_FRACTION
        return tol, f"tolerance {tol / 1e6:.3g} ms (1/4 of the {period / 1e6:.3g} ms frame period)"

    def frames(self) -> list[Frame]:
        """All (kept) pairs of the selected sequences, ordered by sequence then left stamp."""
        if self._frames is None:
            frames: list[Frame] = []
            reports = []
            for layout in self._layouts():
                new, report = self._pair(layout)
                frames += new
                reports.append(report)
            self._frames = frames
            self._report = SourceReport(self.kind, self.root, tuple(reports))
        return list(self._frames)

    def list_pairs(self) -> tuple[SourceReport, list[BagPair]]:
        """The pairing report and the pairs of the selected sequences without a calibration
        (what ``frames`` lists for a bag without ``CameraInfo``; generating needs one)."""
        reports, pairs = [], []
        for seq in self._select():
            matched = self._match(seq, seq.notes)
            reports.append(self._sequence_report(seq.name, seq.topics, matched))
            pairs += [BagPair(f"{seq.name}/{kl}", seq.name, kl / 1e9) for kl, _ in matched.kept]
        return SourceReport(self.kind, self.root, tuple(reports)), pairs

    def _match(self, seq: _Sequence, notes: Iterable[str]) -> _Matched:
        """Pair the two image topics of ``seq`` by header stamp (module docstring)."""
        left, right = self._side(seq, 0), self._side(seq, 1)
        tol, note = self._tolerance(left)
        pairs, left_only, right_only = pair_keys(left, right, tol)
        a, b = seq.topics
        if not pairs:
            raise SourceError(
                f"{seq.name}: no {a} image has a {b} partner within {tol} ns of its "
                f"header.stamp ({len(left)} on {a}, first {min(left)}; {len(right)} on {b}, "
                f"first {min(right)}); set tolerance_ns or check the topics"
            )
        notes = list(notes) + ([note] if note else [])
        kept = cast(list[tuple[int, int]], pairs[:: self.every])  # keys are stamps (int)
        if self.every > 1:
            notes.append(f"every {self.every}th pair: {len(kept)} of {len(pairs)} kept")
        return _Matched(left, right, kept, left_only, right_only, tuple(notes))

    @staticmethod
    def _sequence_report(name: str, sides: tuple[str, str], matched: _Matched) -> SequenceReport:
        return SequenceReport(
            sequence=name,
            sides=sides,
            pairs=len(matched.kept),
            left_only=len(matched.left_only),
            right_only=len(matched.right_only),
            first_left_only=tuple(str(k) for k in matched.left_only[:FIRST_NAMES]),
            first_right_only=tuple(str(k) for k in matched.right_only[:FIRST_NAMES]),
            notes=matched.notes,
        )

    def _pair(self, layout: SequenceLayout) -> tuple[list[Frame], SequenceReport]:
        seq = self._sequences[layout.name]
        matched = self._match(seq, layout.notes)
        a, b = seq.topics
        left, right = matched.left, matched.right
        frames: list[Frame] = [
            BagFrame(
                frame_id=f"{layout.name}/{kl}",
                sequence=layout.name,
                timestamp=kl / 1e9,
                left_path=left[kl].bag / a.strip("/") / str(kl),
                right_path=right[kr].bag / b.strip("/") / str(kr),
                calibration=layout.calibration,
                left_ref=left[kl],
                right_ref=right[kr],
            )
            for kl, kr in matched.kept
        ]
        return frames, self._sequence_report(layout.name, layout.sides, matched)

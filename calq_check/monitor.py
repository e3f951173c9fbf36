"""Deciding over a stream of live pairs: ``check --pairs`` and ``calq-train monitor``.

Frames come from a folder with ``left/`` and ``right/`` (pairs by file name, in name order), a
ROS bag (a ``.bag`` file or a ROS 2 bag folder, recognised without a kind), or a frame source
of a kind (``kitti``, ``euroc``, ``folder``, ``synthetic``, ``rosbag``:
:func:`calq_datagen.sources.open_source_to_read`, which reads a rendered synthetic sequence as
it is). They are read one at a time as the stream goes on: listing is cheap (file names; a ROS
bag's listing reads each image message once for its stamp, decoding no image), and a frame's
images are read when its turn comes. Each pair is rectified with the rig's stored calibration
and prepared like a training sample (:meth:`calq_check.check.Predictor.prepare`), predicted,
and added to the running median (:class:`calq_check.aggregate.RunningVerdict`); the stream
stops at the first decision, or as
:class:`calq_check.aggregate.StreamOptions` says, and no frame after it is read.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from calq_check.aggregate import (
    DEFAULT_RULE,
    UNTIL_DECIDED,
    Estimate,
    Rule,
    RunningVerdict,
    Step,
    StreamOptions,
    run_stream,
)
from calq_check.check import (
    CheckResult,
    Predictor,
    check_pair_size,
    check_rule,
    check_warnings,
    folder_pairs,
)
from calq_check.verdict import QUANTITIES, UNCERTAIN, Quantity, verdict_line
from calq_common.errors import SourceError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration

if TYPE_CHECKING:
    from calq_datagen.sources import Frame

CALIBRATED_KINDS = ("folder", "rosbag")  # sources whose own calibration --calib replaces
KEPT_DECISIONS = 10  # decisions a summary lists (the last ones; the others are counted)
PAPER_BASIS = "the paper's rule: the median against 2 sigma of one frame, over every frame"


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


def open_frames(
    p: Predictor, src: StreamSource, calib: StereoCalibration | None
) -> Iterator[LiveFrame]:
    """The frames of ``src`` as a lazy iterator; the source is listed (and its errors
    raised) here, each frame's images are read when it is asked for. ``calib``: the rig's
    stored calibration (default: each frame's own, or for a folder of pairs the trained
    rig's)."""
    root = Path(src.root)
    kind = src.kind
    if kind is None:
        from calq_datagen.sources.bags import is_bag

        if not root.exists():
            raise SourceError(
                f"{root}: no such folder or ROS bag, expected a folder with left/ and right/, "
                "a ROS bag, or a frame source (give its kind)"
            )
        kind = "rosbag" if is_bag(root) else None
    if kind is None:
        return _folder_frames(folder_pairs(root), p.resolve_calibration(calib))
    from calq_datagen.sources import open_source_to_read

    given = {"calibration": calib} if calib is not None and kind in CALIBRATED_KINDS else {}
    frames = open_source_to_read(kind, root, **given).frames()
    if not frames:
        raise SourceError(f"{root}: source {kind!r} has no frames")
    return _source_frames(p, frames, calib)


def _folder_frames(
    pairs: list[tuple[str, Path, Path]], cal: StereoCalibration
) -> Iterator[LiveFrame]:
    for name, fl, fr in pairs:
        img_l, img_r = read_image(fl), read_image(fr)
        check_pair_size(fl, fr, img_l, img_r, cal)
        yield LiveFrame(name, img_l, img_r, cal)


def _source_frames(
    p: Predictor, frames: Sequence[Frame], calib: StereoCalibration | None
) -> Iterator[LiveFrame]:
    for frame in frames:
        cal = p.resolve_calibration(calib if calib is not None else frame.calibration)
        img_l, img_r = frame.load()
        check_pair_size(frame.left_path, frame.right_path, img_l, img_r, cal)
        yield LiveFrame(frame.frame_id, img_l, img_r, cal)


class Stream:
    """The running aggregation over the live frames of ``src``; iterate it for its
    :class:`~calq_check.aggregate.Step` s. Opening lists the source (its errors are raised
    here); ``used`` holds the calibrations the frames read so far were rectified with."""

    def __init__(
        self,
        p: Predictor,
        src: StreamSource,
        calib: StereoCalibration | None = None,
        rule: Rule = DEFAULT_RULE,
        options: StreamOptions = UNTIL_DECIDED,
    ) -> None:
        check_rule(p, rule)
        self.predictor = p
        self.rule = rule
        self.options = options
        self.running = RunningVerdict(p.labels, p.frame_sigmas, rule.resolve(p.tolerances), rule)
        self.used: list[StereoCalibration] = []
        self._frames = open_frames(p, src, calib)

    @property
    def sigma_basis(self) -> str:
        """Where the sigma of the running median comes from, in one line."""
        return self.predictor.frame_sigmas.basis() if self.running.decisive else PAPER_BASIS

    def warnings(self) -> tuple[str, ...]:
        """:func:`calq_check.check.check_warnings` for the calibrations used so far."""
        return check_warnings(self.predictor, self.used)

    def _predicted(self, frames: Iterable[LiveFrame]) -> Iterator[tuple[str, np.ndarray]]:
        for f in frames:
            if not any(c is f.calibration for c in self.used):
                self.used.append(f.calibration)
            x_l, x_r = self.predictor.prepare(f.left, f.right, f.calibration)
            yield f.name, self.predictor.predict_labels([x_l], [x_r])[0]

    def __iter__(self) -> Iterator[Step]:
        return run_stream(self._predicted(self._frames), self.running, self.options)


def check_pairs(
    checkpoint: str | Path,
    src: StreamSource,
    calib: StereoCalibration | None = None,
    device: str = "cpu",
    rule: Rule = DEFAULT_RULE,
    options: StreamOptions = UNTIL_DECIDED,
) -> CheckResult:
    """The verdict on the running median over the pairs of ``src``, in frame order, stopping
    at the first decision (valid or recalibrate) unless ``options`` says otherwise
    (``max_frames``: the first frames only); the result holds every step and the frames used."""
    p = Predictor.load(checkpoint, device)
    stream = Stream(p, src, calib, rule, options)
    steps = tuple(stream)
    last = steps[-1].estimate
    return CheckResult(
        frames=tuple((s.name, s.values) for s in steps),
        labels=p.labels,
        judgements=last.judgements,
        verdict=last.verdict,
        rule=rule.name,
        calibration=stream.used[-1].source,
        warnings=stream.warnings(),
        steps=steps,
        sigma_basis=stream.sigma_basis,
    )


# -- text -----------------------------------------------------------------------------------------


def _value(label: str, v: float) -> str:
    q = QUANTITIES.get(label, Quantity(label, ""))
    unit = f" {q.unit}" if q.unit else ""
    return f"{v * q.factor:.{q.digits}f}{unit}"


def step_line(step: Step, labels: Sequence[str]) -> str:
    """One frame: ``name  wode 0.412 | median of 8: wode 0.398 +- 0.142 (2 sigma): uncertain``."""
    now = "  ".join(f"{k} {_value(k, v)}" for k, v in zip(labels, step.values, strict=True))
    est = step.estimate
    running = "  ".join(
        f"{j.label} {_value(j.label, j.median)} +- {_value(j.label, 2 * j.sigma)}"
        for j in est.judgements
    )
    return f"{step.name}  {now} | median of {est.n} (+- 2 sigma): {running}: {est.verdict}"


@dataclass(frozen=True)
class Decision:
    """A decided window: its verdict, first and last frame (index and name), the estimate."""

    verdict: str
    first: int
    last: int
    first_name: str
    last_name: str
    estimate: Estimate


class StreamLog:
    """What a stream has shown so far, for its summary, without keeping every frame: the
    frames read, the decisions (the first decided step of each window: the last
    :data:`KEPT_DECISIONS` of them, and a count per verdict), the first and the last step of the
    current window."""

    def __init__(self) -> None:
        self.frames = 0
        self.decisions: deque[Decision] = deque(maxlen=KEPT_DECISIONS)
        self.counts: Counter[str] = Counter()
        self.window_first: Step | None = None
        self.last: Step | None = None

    def add(self, step: Step) -> Decision | None:
        """Record ``step``; the decision it makes, if it is its window's first."""
        self.frames += 1
        if self.window_first is None or step.window_start != self.window_first.window_start:
            self.window_first = step
        self.last = step
        if not step.decided or (self.decisions and self.decisions[-1].first == step.window_start):
            return None
        first = self.window_first
        d = Decision(
            step.estimate.verdict, first.index, step.index, first.name, step.name, step.estimate
        )
        self.decisions.append(d)
        self.counts[d.verdict] += 1
        return d


def _frames(n: int) -> str:
    return f"{n} frame" if n == 1 else f"{n} frames"


def decision_line(d: Decision) -> str:
    """``decided valid after 5 frames (0 .. 4: a .. e)``."""
    return (
        f"decided {d.verdict} after {_frames(d.estimate.n)} ({d.first} .. {d.last}: "
        f"{d.first_name} .. {d.last_name})"
    )


def summary_lines(log: StreamLog, basis: str, interrupted: bool = False) -> list[str]:
    """The end of a stream: frames read, each decision with its frame range, the judgement
    of the last window per label, and where the sigma came from."""
    how = " (interrupted)" if interrupted else ""
    last, first = log.last, log.window_first
    if last is None or first is None:
        return [f"no frame judged{how}"]
    lines = [f"summary: {_frames(log.frames)} read{how}"]
    total = sum(log.counts.values())
    if total > len(log.decisions):
        counts = ", ".join(f"{v} {n}" for v, n in sorted(log.counts.items()))
        lines.append(f"  {total} decisions ({counts}); the last {len(log.decisions)}:")
    lines += [f"  {decision_line(d)}" for d in log.decisions]
    if not log.decisions or first.index > log.decisions[-1].first:
        lines.append(
            f"  not decided: {last.estimate.verdict} over {_frames(last.estimate.n)} "
            f"({first.index} .. {last.index}: {first.name} .. {last.name})"
        )
    for j in last.estimate.judgements:
        if j.tolerance is None:
            lines.append(f"  WODE {j.median:.4f} +- {j.sigma:.4f} (paper's rule): {j.verdict}")
        else:
            lines.append("  " + verdict_line(j.label, j.median, j.sigma, j.tolerance, j.verdict))
    lines.append(f"  ({basis})")
    more = " (look at more frames)" if last.estimate.verdict == UNCERTAIN else ""
    lines.append(f"  overall: {last.estimate.verdict}{more}")
    return lines

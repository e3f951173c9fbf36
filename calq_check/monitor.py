"""Deciding over a stream of live pairs: ``calq-check check --pairs`` and ``calq-check monitor``.

The frames of a :class:`~calq_check.frames.StreamSource` (:func:`calq_check.frames.open_frames`)
are read one at a time as the stream goes on. Each pair is rectified with the rig's stored
calibration and prepared like a training sample (:meth:`calq_check.check.Predictor.prepare`),
predicted, and added to the running median (:class:`calq_check.aggregate.RunningVerdict`) --
as a repeat of the view before it when its rectified left image is nearly the same
(:class:`calq_check.still.StillScene`: a still scene's frames count as one independent frame
for the sigma); the stream stops at the first decision, or as
:class:`calq_check.aggregate.StreamOptions` says, and no frame after it is read. A
:class:`~calq_check.result.Companion` (the geometric estimator, ``check --checkpoint``) is
given every frame judged, with its new-view flag. Its text is :mod:`calq_check.text`'s.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from calq_check.aggregate import (
    DEFAULT_RULE,
    UNTIL_DECIDED,
    Estimate,
    Rule,
    RunningVerdict,
    Step,
    StreamOptions,
    ToDecide,
    run_stream,
    to_decide,
)
from calq_check.check import loaded
from calq_check.frames import LiveFrame, StreamSource, open_frames
from calq_check.result import (
    CheckResult,
    Companion,
    FramePredictor,
    check_rule,
    ignored_tolerances,
)
from calq_check.still import StillScene
from calq_datagen.geometry.calibration import StereoCalibration

__all__ = ["PAPER_BASIS", "Stream", "StreamSource", "check_pairs"]

PAPER_BASIS = "the paper's rule: the median against 2 sigma of one frame, over every frame"


class Stream:
    """The running aggregation of ``p``'s predictions over the live frames of ``src``; iterate
    it for its :class:`~calq_check.aggregate.Step` s. Opening lists the source (its errors are
    raised here); ``used`` holds the calibrations the frames read so far were rectified with;
    ``companion`` (if any) is given each frame judged."""

    def __init__(
        self,
        p: FramePredictor,
        src: StreamSource,
        calib: StereoCalibration | None = None,
        rule: Rule = DEFAULT_RULE,
        options: StreamOptions = UNTIL_DECIDED,
        companion: Companion | None = None,
    ) -> None:
        check_rule(p, rule)
        self.predictor = p
        self.companion = companion
        self.rule = rule
        self.options = options
        self.running = RunningVerdict(p.labels, p.frame_sigmas, rule.resolve(p.tolerances), rule)
        self.used: list[StereoCalibration] = []
        self.still = StillScene()
        self._frames, self.calibration_from = open_frames(p, src, calib)

    @property
    def sigma_basis(self) -> str:
        """Where the sigma of the running median comes from, in one line."""
        return self.predictor.frame_sigmas.basis() if self.running.decisive else PAPER_BASIS

    def warnings(self) -> tuple[str, ...]:
        """The predictor's warnings for the calibrations used so far, and the tolerances given
        that the rule does not use."""
        also = self.companion.labels if self.companion is not None else ()
        ignored = ignored_tolerances(self.predictor.labels, self.rule, also)
        return self.predictor.warnings(self.used) + ignored

    def _predicted(self, frames: Iterable[LiveFrame]) -> Iterator[tuple[str, np.ndarray, bool]]:
        for f in frames:
            if not any(c is f.calibration for c in self.used):
                self.used.append(f.calibration)
            values, seen = self.predictor.predict_frame(f.left, f.right, f.calibration)
            new_view = self.still.is_new_view(seen)
            if self.companion is not None:
                self.companion.observe(f, new_view)
            yield f.name, values, new_view

    def __iter__(self) -> Iterator[Step]:
        return run_stream(self._predicted(self._frames), self.running, self.options)

    @property
    def calibration(self) -> str:
        """The source of the calibration of the last frame read ("" before the first)."""
        return self.used[-1].source if self.used else ""

    def to_decide(self, estimate: Estimate) -> tuple[ToDecide, ...]:
        """What would decide each uncertain label of ``estimate`` (a step's)."""
        return to_decide(estimate.judgements, self.predictor.frame_sigmas)


def check_pairs(
    checkpoint: str | Path | FramePredictor,
    src: StreamSource,
    calib: StereoCalibration | None = None,
    device: str = "cpu",
    rule: Rule = DEFAULT_RULE,
    options: StreamOptions = UNTIL_DECIDED,
    companion: Companion | None = None,
) -> CheckResult:
    """The verdict on the running median over the pairs of ``src``, in frame order, stopping
    at the first decision (valid or recalibrate) unless ``options`` says otherwise
    (``max_frames``: the first frames only); the result holds every step and the frames used.
    ``checkpoint``: a CalQNet checkpoint, or any :class:`~calq_check.result.FramePredictor`;
    ``companion``: given each frame used."""
    p = loaded(checkpoint, device)
    stream = Stream(p, src, calib, rule, options, companion)
    steps = tuple(stream)
    last = steps[-1].estimate
    return CheckResult(
        frames=tuple((s.name, s.values) for s in steps),
        labels=p.labels,
        judgements=last.judgements,
        verdict=last.verdict,
        rule=rule.name,
        calibration=stream.calibration,
        warnings=stream.warnings(),
        steps=steps,
        sigma_basis=stream.sigma_basis,
        method=p.description,
        calibration_from=stream.calibration_from,
        to_decide=stream.to_decide(last),
    )

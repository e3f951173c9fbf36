"""What ``check`` and ``monitor`` need of a predictor, and what they report.

A predictor (:class:`FramePredictor`: CalQNet's :class:`calq_check.check.Predictor`, or any
other method) turns one raw pair and its stored calibration into a prediction per label, and
knows the sigma of a median of n of its predictions; :mod:`calq_check.aggregate` judges the
running median with it. :class:`CheckResult` is the outcome of a check: the frames, the
judgement per label, the overall verdict, and what it rests on (method, calibration, sigma).
A :class:`Companion` (the geometric estimator beside a network) sees the same frames; the
tolerances of the labels it judges are not ignored.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from calq_check.aggregate import FrameSigmas, Judgement, Rule, Step, ToDecide, judge_medians
from calq_common.errors import CheckpointError
from calq_datagen.geometry.calibration import StereoCalibration

if TYPE_CHECKING:
    from calq_check.frames import LiveFrame

# Where the calibration a result was rectified with came from (CheckResult.calibration_from).
CALIBRATION_FROM = {
    "given": "given",
    "folder": "the folder's calibration.json",
    "source": "the source's own",
    "trained": "the trained rig's, stored in the checkpoint",
}


class FramePredictor(Protocol):
    """A method that predicts the labels of live pairs (what :class:`calq_check.monitor.Stream`
    and :func:`judge` use)."""

    @property
    def labels(self) -> tuple[str, ...]:
        """The predicted labels, in the order of :meth:`predict_frame`'s values."""

    @property
    def tolerances(self) -> Mapping[str, float]:
        """The default tolerance per label, label units."""

    @property
    def frame_sigmas(self) -> FrameSigmas:
        """The sigma of the median of n predictions per label."""

    @property
    def description(self) -> str:
        """One line naming the method (for CalQNet: the checkpoint and the arch)."""

    def resolve_calibration(self, calib: StereoCalibration | None) -> StereoCalibration:
        """The calibration to rectify with: ``calib`` checked, or the method's default."""

    def predict_frame(
        self, left: np.ndarray, right: np.ndarray, calib: StereoCalibration
    ) -> tuple[np.ndarray, np.ndarray]:
        """A raw pair (H, W[, C]) uint8 -> (its prediction (L,) in label units, the rectified
        left image the prediction saw, uint8)."""

    def warnings(self, used: Sequence[StereoCalibration]) -> tuple[str, ...]:
        """One line each about what the sigma does not cover for the calibrations ``used``."""


class Companion(Protocol):
    """A second method that sees every frame a predictor judges (the geometric estimator beside
    a network: :class:`calq_check.rowstream.RowWindow`)."""

    @property
    def labels(self) -> tuple[str, ...]:
        """The labels it judges (their tolerances are used, not ignored)."""

    def observe(self, frame: LiveFrame, new_view: bool) -> None:
        """Take a frame the predictor judged; ``new_view`` False: it repeated the view."""


def flag_of(label: str) -> str:
    """The tolerance option of a label: ``depth_error`` -> ``--max-depth-error``."""
    return "--max-" + label.replace("_", "-")


def ignored_tolerances(
    labels: Sequence[str], rule: Rule, also: Sequence[str] = ()
) -> tuple[str, ...]:
    """One line when tolerances were given that ``rule`` does not use: for labels not in
    ``labels``, or any under the paper's rule (it judges WODE against 2 sigma of 0); ``also``:
    the labels the geometric estimator judges beside the model (never ignored)."""
    given = [k for k, t in rule.tolerances.items() if t is not None and k not in also]
    if rule.name == "paper":
        unused = given
        why = "the paper's rule judges wode against 2 sigma of 0"
    else:
        unused = [k for k in given if k not in labels]
        why = f"this model predicts {', '.join(labels)} only"
        if also:
            why += f", the geometric estimator judges {' and '.join(also)} only"
            if "depth_error" in unused:
                why += " (depth_error with --reference)"
    if not unused:
        return ()
    return (f"{', '.join(sorted(flag_of(k) for k in unused))} ignored: {why}",)


def check_rule(p: FramePredictor, rule: Rule) -> None:
    """CheckpointError when ``rule`` judges a label the method does not predict."""
    if rule.name == "paper" and "wode" not in p.labels:
        raise CheckpointError(
            f"{p.description}: the paper's rule judges wode, which this method does not predict"
        )


def judge(p: FramePredictor, values: np.ndarray, rule: Rule) -> tuple[tuple[Judgement, ...], str]:
    """The judgement per label of the medians of ``values`` (n, L) with the one-frame sigma,
    and the overall verdict."""
    medians = np.median(np.asarray(values).reshape(len(values), -1), axis=0)
    by_label = dict(zip(p.labels, (float(m) for m in medians), strict=True))
    return judge_medians(by_label, p.frame_sigmas.single, rule.resolve(p.tolerances), rule)


@dataclass(frozen=True)
class CheckResult:
    """Per-frame predictions (name, (L,) label values), the judgement per label of the median,
    the overall verdict, and which rule gave them. Over many pairs also the running
    aggregation's ``steps`` (one per frame used, :class:`calq_check.aggregate.Step`) and where
    the sigma of the median came from (``sigma_basis``). ``method``: the predictor's
    description; ``calibration``: the source of the calibration used, ``calibration_from`` a
    key of :data:`CALIBRATION_FROM`; ``to_decide``: what would decide each uncertain label;
    ``notes``: lines printed before the overall verdict (the geometric estimator's judgement of
    the same frames, :func:`calq_check.crosscheck.with_estimator`)."""

    frames: tuple[tuple[str, tuple[float, ...]], ...]
    labels: tuple[str, ...]
    judgements: tuple[Judgement, ...]
    verdict: str
    rule: str = "tolerance"
    calibration: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()
    steps: tuple[Step, ...] = ()
    sigma_basis: str = ""
    method: str = ""
    calibration_from: str = ""
    to_decide: tuple[ToDecide, ...] = ()
    notes: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        running = {}
        if self.steps:
            last = self.steps[-1].estimate
            running = {
                "frames_used": len(self.steps),
                "independent_frames": last.independent_frames,
                "still_scene": last.still,
                "decided": self.steps[-1].decided,
                "sigma_basis": self.sigma_basis,
                "running": [_step_dict(s) for s in self.steps],
            }
        return {
            "frames": [
                {"frame": n, **dict(zip(self.labels, v, strict=True))} for n, v in self.frames
            ],
            "labels": {
                j.label: {
                    "median": j.median,
                    "sigma": j.sigma,
                    "tolerance": j.tolerance,
                    "verdict": j.verdict,
                }
                for j in self.judgements
            },
            "rule": self.rule,
            "verdict": self.verdict,
            "note": "median is a prediction of CalQNet; sigma its error on new scenes",
            "method": self.method,
            "calibration": self.calibration,
            "calibration_from": CALIBRATION_FROM.get(self.calibration_from, ""),
            "to_decide": {
                d.label: {
                    "valid_below": d.valid_below,
                    "recalibrate_above": d.recalibrate_above,
                    "independent_frames": d.frames,
                }
                for d in self.to_decide
            },
            "warnings": list(self.warnings),
            **({"notes": list(self.notes)} if self.notes else {}),
            **running,
            **self.extra,
        }


def _step_dict(s: Step) -> dict[str, Any]:
    return {
        "index": s.index,
        "frame": s.name,
        "n": s.estimate.n,
        "independent_frames": s.estimate.independent_frames,
        "new_view": s.new_view,
        "labels": {j.label: {"median": j.median, "sigma": j.sigma} for j in s.estimate.judgements},
        "verdict": s.estimate.verdict,
        "sigma_assumes_independent_frames": s.estimate.independent,
    }

"""The text and JSON of the geometric estimator in ``check`` and ``monitor``.

:func:`step_line` is one frame of a stream (its matches, the window's running estimate with its
95 % interval against the tolerance, the verdict so far), :class:`RowLog` and
:func:`summary_lines` the end of ``monitor``, :func:`format_rows` the output of ``check``
without a checkpoint (text, or JSON with an ``estimator`` object: the estimate's own
``to_dict()``), :mod:`calq_check.crosscheck` the estimator's lines beside a network's verdict.
Intervals are 95 %, sigmas 1 sigma, as everywhere in ``calq-check``.
"""

from __future__ import annotations

import json
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from calq_check.estimate import DEFAULT_TOLERANCES, UNCERTAIN, Estimate, Interval, judge
from calq_check.result import CALIBRATION_FROM
from calq_check.text import KEPT_DECISIONS, decisions_lines, header_lines
from calq_check.verdict import QUANTITIES, Quantity

if TYPE_CHECKING:
    from calq_check.rowstream import RowResult, RowStep

UNITS = {"alpha": "rad", "beta": "rad", "gamma": "rad", "t_y": "m", "t_z": "m"}


def quantity_of(label: str) -> Quantity:
    """How ``label`` is printed (name, unit, scale, digits); a bare name when it is unknown."""
    return QUANTITIES.get(label, Quantity(label, ""))


def value_text(label: str, v: float) -> str:
    """``16.95 px``, ``0.41 %``: a label value in its printed unit."""
    q = quantity_of(label)
    return f"{v * q.factor:.{q.digits}f}" + (f" {q.unit}" if q.unit else "")


def interval_text(label: str, iv: Interval, tolerance: float) -> str:
    """``vertical misalignment 16.95 px (95 % 16.77 to 17.16), tolerance 1.00 px``."""
    q = quantity_of(label)
    lo, hi = (f"{x * q.factor:.{q.digits}f}" for x in (iv.low, iv.high))
    return (
        f"{q.name} {value_text(label, iv.value)} (95 % {lo} to {hi}), "
        f"tolerance {value_text(label, tolerance)}"
    )


def label_states(est: Estimate, tolerances: Mapping[str, float]) -> list[tuple[str, str]]:
    """``(label text, its verdict)`` of each label the estimate has an interval for."""
    out = []
    for label in DEFAULT_TOLERANCES:
        iv = est.labels.get(label)
        if iv is not None:
            state, _ = judge({label: iv}, {label: float(tolerances[label])})
            out.append((interval_text(label, iv, float(tolerances[label])), state))
    return out


def estimate_text(est: Estimate | None, tolerances: Mapping[str, float]) -> str:
    """The labels of ``est`` against their tolerances, or why there are none."""
    if est is None:
        return "nothing measured yet"
    states = label_states(est, tolerances)
    if not states:
        return est.reasons[0] if est.reasons else "no label could be estimated"
    return "; ".join(text for text, _ in states)


def _count(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def window_text(step: RowStep) -> str:
    """``2 frames, 1154 matches (1 repeat: rows not added; 1 skipped)``: the window so far."""
    est = step.estimate
    used = est.frames if est is not None else 0
    text = _count(used, "frame") + (f", {_count(est.matches, 'match', 'matches')}" if est else "")
    extra = []
    if step.repeats:
        extra.append(f"{_count(step.repeats, 'repeat')}: rows not added")
    if step.skips:
        extra.append(f"{step.skips} skipped")
    return text + (f" ({'; '.join(extra)})" if extra else "")


def step_line(step: RowStep, tolerances: Mapping[str, float]) -> str:
    """One frame: ``f03  412 matches | 3 frames, 1154 matches: vertical misalignment 0.50 px
    (95 % 0.26 to 0.76), tolerance 1.00 px: valid``; a skipped frame says why."""
    if step.added is None:
        return f"{step.name}  skipped: {step.skipped}"
    if not step.added.new_view:
        now = "repeats the view: rows not added"
    else:
        now = _count(step.added.matches, "match", "matches")
        if step.added.wide:
            now += " (rows beyond the matcher's band: matched again in a wide band)"
    judged = estimate_text(step.estimate, tolerances)
    return f"{step.name}  {now} | {window_text(step)}: {judged}: {step.verdict}"


@dataclass(frozen=True)
class RowDecision:
    """A decided window: its verdict, first and last frame (index and name), its last step."""

    verdict: str
    first: int
    last: int
    first_name: str
    last_name: str
    step: RowStep


def decision_line(d: RowDecision) -> str:
    """``decided recalibrate after 3 frames (0 .. 2: f00 .. f02)``, with the repeats and the
    skipped frames of the window when there were any."""
    s = d.step
    extra = [
        x for x in (s.repeats and f"{s.repeats} repeated", s.skips and f"{s.skips} skipped") if x
    ]
    how = f", {', '.join(extra)}" if extra else ""
    return (
        f"decided {d.verdict} after {_count(s.frames, 'frame')}{how} ({d.first} .. {d.last}: "
        f"{d.first_name} .. {d.last_name})"
    )


class RowLog:
    """What a stream has shown so far, for its summary: frames read, skipped and repeated,
    the decisions (the last :data:`~calq_check.text.KEPT_DECISIONS`, and a count per verdict),
    the first and the last step of the current window."""

    def __init__(self) -> None:
        self.frames = self.skipped = self.repeats = 0
        self.decisions: deque[RowDecision] = deque(maxlen=KEPT_DECISIONS)
        self.counts: Counter[str] = Counter()
        self.window_first: RowStep | None = None
        self.last: RowStep | None = None

    def add(self, step: RowStep) -> RowDecision | None:
        """Record ``step``; the decision it makes, if it is its window's first."""
        self.frames += 1
        self.skipped += step.added is None
        self.repeats += step.added is not None and not step.added.new_view
        if self.window_first is None or step.window_start != self.window_first.window_start:
            self.window_first = step
        self.last = step
        if not step.decided or (self.decisions and self.decisions[-1].first == step.window_start):
            return None
        first = self.window_first
        d = RowDecision(step.verdict, first.index, step.index, first.name, step.name, step)
        self.decisions.append(d)
        self.counts[d.verdict] += 1
        return d


def read_text(frames: int, skipped: int, repeats: int, interrupted: bool = False) -> str:
    """``7 frames read (1 skipped: ...; 2 repeated a still view: ...)``."""
    how = " (interrupted)" if interrupted else ""
    extra = []
    if skipped:
        extra.append(f"{skipped} skipped: unreadable, of another size or blank")
    if repeats:
        extra.append(f"{repeats} repeated a still view: their rows not added")
    return f"{_count(frames, 'frame')} read{how}" + (f" ({'; '.join(extra)})" if extra else "")


def drift_line(est: Estimate) -> str:
    """``drift (1 sigma): alpha +0.0500 +- 0.0002 rad, ...; beta needs a reference``."""
    seen, missing = [], []
    for name, value in est.drift.items():
        sigma = est.sigma.get(name)
        if value is None or sigma is None:
            missing.append(name)
        else:
            seen.append(f"{name} {value:+.5f} +- {sigma:.5f} {UNITS.get(name, '')}".rstrip())
    text = "drift (1 sigma): " + ", ".join(seen) if seen else "drift: not estimated"
    if missing and seen:
        why = est.reasons_missing.get(missing[0], "not estimated").split(" (")[0]
        text += f"; {', '.join(missing)}: {why}"
    return text + "; t_x is not seen by the rows"


def judged_lines(est: Estimate | None, tolerances: Mapping[str, float]) -> list[str]:
    """Each label against its tolerance with its verdict, the drift, and what would decide."""
    if est is None:
        return ["no frame could be judged"]
    lines = [f"{text}: {state}" for text, state in label_states(est, tolerances)]
    if not lines:
        lines.append(f"not judged: {'; '.join(est.reasons)}")
    if est.labels.get("depth_error") is None and "depth_error" in est.reasons_missing:
        lines.append(f"depth error: {est.reasons_missing['depth_error']}")
    if est.d is not None:
        lines.append(drift_line(est))
    if est.verdict == UNCERTAIN:
        if not any(est.labels.values()):
            lines.append("to decide: frames with texture (rows need matches)")
        else:
            lines.append(
                f"to decide: more frames of new views narrow the interval ({est.frames} "
                f"independent frames, {est.matches} matches so far; a still scene's repeats "
                "add none)"
            )
    return lines


def summary_lines(
    log: RowLog, tolerances: Mapping[str, float], interrupted: bool = False
) -> list[str]:
    """The end of a stream: frames read (skipped, repeated), each decision, the last window's
    judgement per label, the drift, what would decide, and the overall verdict."""
    last, first = log.last, log.window_first
    if last is None or first is None:
        return [f"no frame judged{' (interrupted)' if interrupted else ''}"]
    lines = [f"summary: {read_text(log.frames, log.skipped, log.repeats, interrupted)}"]
    lines += decisions_lines(log, decision_line, last.verdict, _count(last.frames, "frame"))
    lines += [f"  {line}" for line in judged_lines(last.estimate, tolerances)]
    more = " (look at more frames)" if last.verdict == UNCERTAIN else ""
    lines.append(f"  overall: {last.verdict}{more}")
    return lines


def _labels_dict(est: Estimate | None) -> dict[str, Any]:
    if est is None:
        return {}
    return {k: (v.to_dict() if v is not None else None) for k, v in est.labels.items()}


def result_dict(result: RowResult) -> dict[str, Any]:
    """The JSON of ``check`` without a checkpoint."""
    est = result.estimate
    last = result.steps[-1] if result.steps else None
    return {
        "method": result.method,
        "calibration": result.calibration,
        "calibration_from": CALIBRATION_FROM.get(result.calibration_from, ""),
        "frames": [
            {
                "frame": s.name,
                "matches": s.added.matches if s.added is not None else None,
                "new_view": s.added.new_view if s.added is not None else None,
                "wide_band": bool(s.added and s.added.wide),
                "skipped": s.skipped or None,
            }
            for s in result.steps
        ],
        "frames_read": len(result.steps),
        "frames_used": est.frames if est is not None else 0,
        "repeats": sum(s.added is not None and not s.added.new_view for s in result.steps),
        "skipped": sum(s.added is None for s in result.steps),
        "decided": bool(last and last.decided),
        "tolerances": dict(result.tolerances),
        "verdict": result.verdict,
        "reasons": list(est.reasons) if est is not None else ["no frame could be read"],
        "running": [
            {"index": s.index, "frame": s.name, "verdict": s.verdict, **_labels_dict(s.estimate)}
            for s in result.steps
        ],
        "estimator": est.to_dict() if est is not None else None,
        "sigma_convention": "1 sigma; label intervals are 95 %",
        "warnings": list(result.warnings),
    }


def format_rows(result: RowResult, as_json: bool = False) -> str:
    """The text (or JSON) of ``check`` judged by the estimator: the method and calibration,
    one line per frame, the judgement per label, the drift, and the overall verdict."""
    if as_json:
        return json.dumps(result_dict(result), indent=2)
    lines = header_lines(result.method, result.calibration, result.calibration_from)
    lines += [step_line(s, result.tolerances) for s in result.steps]
    if len(result.steps) > 1:
        last = result.steps[-1]
        how = "decided" if last.decided else "not decided"
        skipped = sum(s.added is None for s in result.steps)
        repeats = sum(s.added is not None and not s.added.new_view for s in result.steps)
        lines.append(f"{read_text(len(result.steps), skipped, repeats)}, {how}:")
    lines += judged_lines(result.estimate, result.tolerances)
    more = " (look at more frames)" if result.verdict == UNCERTAIN else ""
    lines.append(f"overall: {result.verdict}{more}")
    return "\n".join(lines)

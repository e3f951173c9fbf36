"""The text of ``calq-check``: a verdict, a stream frame by frame, and its summary.

:func:`format_check` prints a :class:`~calq_check.check.CheckResult` (one pair, or the running
median over many; its notes, the geometric estimator's lines, before the overall verdict);
:func:`step_line`, :class:`StreamLog`, :func:`decision_line` and :func:`summary_lines` are the
lines of ``monitor --method network`` (the estimator's are :mod:`calq_check.rowtext`'s).
"""

from __future__ import annotations

import json
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from calq_check.aggregate import Estimate, Step, ToDecide
from calq_check.result import CALIBRATION_FROM, CheckResult
from calq_check.verdict import PREDICTION_NOTE, QUANTITIES, UNCERTAIN, Quantity, verdict_line

KEPT_DECISIONS = 10  # decisions a summary lists (the last ones; the others are counted)


def _value(label: str, v: float) -> str:
    q = QUANTITIES.get(label, Quantity(label, ""))
    unit = f" {q.unit}" if q.unit else ""
    return f"{v * q.factor:.{q.digits}f}{unit}"


def header_lines(method: str, calibration: str, calibration_from: str = "") -> list[str]:
    """What a verdict rests on: ``method: CalQNet runs/x/best.pt (arch calqnet)`` and
    ``calibration (the folder's calibration.json): live/calibration.json``."""
    where = CALIBRATION_FROM.get(calibration_from, "")
    lines = [f"method: {method}"] if method else []
    if calibration:
        lines.append(
            f"calibration ({where}): {calibration}" if where else f"calibration: {calibration}"
        )
    return lines


def decide_line(d: ToDecide, still: bool = False) -> str:
    """What would decide an uncertain label: the median it would need at this sigma, and the
    independent frames that would shrink the sigma enough at this median (``still``: the frames
    so far showed a still scene, whose repeats do not count)."""
    name = QUANTITIES.get(d.label, Quantity(d.label, "")).name
    below = f"valid needs a median below {_value(d.label, d.valid_below)}"
    if not d.valid_below > 0:
        below += (
            f": none at this sigma (2 sigma = {_value(d.label, 2 * d.sigma)} is above the "
            f"tolerance {_value(d.label, d.tolerance)})"
        )
    above = f"recalibrate one above {_value(d.label, d.recalibrate_above)}"
    if d.frames is None:
        frames = "no number of frames decides at this median"
    else:
        about = "" if d.measured else "about "
        frames = f"{about}{d.frames} independent frames in all would decide at this median"
    if still:
        frames += " (a still scene counts once: more frames need the view to change)"
    return f"to decide {name}: {below}, {above}; {frames}"


def step_line(step: Step, labels: Sequence[str]) -> str:
    """One frame: ``name  wode 0.412 | median of 8: wode 0.398 +- 0.071 (1 sigma): uncertain``."""
    now = "  ".join(f"{k} {_value(k, v)}" for k, v in zip(labels, step.values, strict=True))
    est = step.estimate
    running = "  ".join(
        f"{j.label} {_value(j.label, j.median)} +- {_value(j.label, j.sigma)} (1 sigma)"
        for j in est.judgements
    )
    of = f"{est.n} ({est.independent_frames} independent)" if est.still else f"{est.n}"
    return f"{step.name}  {now} | median of {of}: {running}: {est.verdict}"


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


def frames_of(est: Estimate) -> str:
    """``40 frames, 1 independent (still scene)``, or ``40 frames`` when every frame was a new
    view."""
    if not est.still:
        return _frames(est.n)
    return f"{_frames(est.n)}, {est.independent_frames} independent (still scene)"


def decision_line(d: Decision) -> str:
    """``decided valid after 5 frames (0 .. 4: a .. e)``."""
    return (
        f"decided {d.verdict} after {frames_of(d.estimate)} ({d.first} .. {d.last}: "
        f"{d.first_name} .. {d.last_name})"
    )


def decisions_lines(
    log: Any, line_of: Callable[[Any], str], verdict: str, frames: str
) -> list[str]:
    """The decisions part of a stream's summary (network or rows alike; ``log`` a
    :class:`StreamLog` or a ``RowLog``): how many were taken, by verdict, when more than the
    kept ones; each kept decision (``line_of``); and the open window, ``verdict`` over
    ``frames``, when it is not decided."""
    last, first = log.last, log.window_first
    lines = []
    total = sum(log.counts.values())
    if total > len(log.decisions):
        counts = ", ".join(f"{v} {n}" for v, n in sorted(log.counts.items()))
        lines.append(f"  {total} decisions ({counts}); the last {len(log.decisions)}:")
    lines += [f"  {line_of(d)}" for d in log.decisions]
    if not log.decisions or first.index > log.decisions[-1].first:
        lines.append(
            f"  not decided: {verdict} over {frames} "
            f"({first.index} .. {last.index}: {first.name} .. {last.name})"
        )
    return lines


def summary_lines(
    log: StreamLog, basis: str, interrupted: bool = False, decide: Sequence[ToDecide] = ()
) -> list[str]:
    """The end of a stream: frames read, each decision with its frame range, the judgement
    of the last window per label, where the sigma came from, and what would decide the
    uncertain labels (``decide``)."""
    how = " (interrupted)" if interrupted else ""
    last, first = log.last, log.window_first
    if last is None or first is None:
        return [f"no frame judged{how}"]
    lines = [f"summary: {_frames(log.frames)} read{how}"]
    lines += decisions_lines(log, decision_line, last.estimate.verdict, frames_of(last.estimate))
    for j in last.estimate.judgements:
        if j.tolerance is None:
            lines.append(
                f"  WODE {j.median:.3f} +- {j.sigma:.3f} (1 sigma; paper's rule): {j.verdict}"
            )
        else:
            lines.append("  " + verdict_line(j.label, j.median, j.sigma, j.tolerance, j.verdict))
    lines.append(f"  ({basis})")
    lines += [f"  {decide_line(d, last.estimate.still)}" for d in decide]
    more = " (look at more frames)" if last.estimate.verdict == UNCERTAIN else ""
    lines.append(f"  overall: {last.estimate.verdict}{more}")
    return lines


def format_check(result: CheckResult, as_json: bool = False) -> str:
    """The text (or JSON) of ``check``: the frames, the judgement per label, the overall."""
    if as_json:
        return json.dumps(result.to_dict(), indent=2)
    lines = header_lines(result.method, result.calibration, result.calibration_from)
    if result.steps:
        lines += [step_line(s, result.labels) for s in result.steps]
        first, last = result.steps[0].name, result.steps[-1].name
        how = "decided" if result.steps[-1].decided else "not decided"
        n, est = len(result.steps), result.steps[-1].estimate
        repeats = f" -- {frames_of(est)}" if est.still else ""
        lines.append(f"median over {n} pair{'s' * (n > 1)} ({first} .. {last}), {how}{repeats}:")
    elif len(result.frames) > 1:
        width = max(len(name) for name, _ in result.frames)
        for name, values in result.frames:
            cells = "  ".join(f"{k} {v:.4f}" for k, v in zip(result.labels, values, strict=True))
            lines.append(f"{name:<{width}}  {cells}")
        lines.append(f"median over {len(result.frames)} pairs:")
    for j in result.judgements:
        if j.tolerance is None:  # the paper's rule
            lines.append(
                f"WODE {j.median:.3f} +- {j.sigma:.3f} (1 sigma; paper's rule: valid below "
                f"2 sigma = {2 * j.sigma:.3f}): {j.verdict}"
            )
        else:
            lines.append(verdict_line(j.label, j.median, j.sigma, j.tolerance, j.verdict))
    if result.sigma_basis:
        lines.append(f"({result.sigma_basis})")
    still = bool(result.steps) and result.steps[-1].estimate.still
    lines += [decide_line(d, still) for d in result.to_decide]
    if result.rule == "tolerance":
        lines.append(f"({PREDICTION_NOTE})")
    lines += list(result.notes)
    if result.rule == "tolerance" or result.notes:
        more = " (look at more frames)" if result.verdict == "uncertain" else ""
        lines.append(f"overall: {result.verdict}{more}")
    return "\n".join(lines)

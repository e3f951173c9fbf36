"""A network's verdict beside the geometric estimator's on the same frames.

``calq-check check`` with a checkpoint also runs the estimator
(:class:`calq_check.rowstream.RowWindow`) over the frames the network judged;
:func:`with_estimator` adds its judgement to the network's result (``estimator`` in the JSON,
:func:`estimator_line` in the text) and turns the network's *valid* into *uncertain* when the
estimator says *recalibrate*, with :func:`conflict_line` naming both.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

from calq_check.estimate import DEFAULT_TOLERANCES, RECALIBRATE, UNCERTAIN, VALID, Estimate
from calq_check.result import CheckResult
from calq_check.rowstream import RowWindow
from calq_check.rowtext import estimate_text, quantity_of, value_text


def with_estimator(result: CheckResult, window: RowWindow) -> CheckResult:
    """A network's ``result`` with the estimator's judgement of the same frames (``window``):
    ``estimator`` in its JSON, its verdict in the text, and *uncertain* in place of the
    network's *valid* when the estimator says *recalibrate* (a label's 95 % interval lies
    above its tolerance), with one line naming both."""
    est = window.estimate
    method = window.method
    doc = None if est is None else est.to_dict()
    extra = {**result.extra, "estimator": doc, "network_verdict": result.verdict}
    extra["estimator_method"] = method.description
    notes = [*result.notes, estimator_line(est, method.tolerances)]
    verdict = result.verdict
    if verdict == VALID and est is not None and est.verdict == RECALIBRATE:
        verdict = UNCERTAIN
        notes.append(conflict_line(result, est, method.tolerances))
    return dataclasses.replace(result, verdict=verdict, notes=tuple(notes), extra=extra)


def estimator_line(est: Estimate | None, tolerances: Mapping[str, float]) -> str:
    """``geometric estimator on the same frames: vertical misalignment ... : recalibrate``."""
    if est is None:
        return "geometric estimator on the same frames: no frame judged"
    return (
        f"geometric estimator on the same frames: {estimate_text(est, tolerances)}: {est.verdict}"
    )


def conflict_line(result: CheckResult, est: Estimate, tolerances: Mapping[str, float]) -> str:
    """Why a network's *valid* became *uncertain*, in one line: the network's judgement, and
    each label of the estimator whose 95 % interval lies above its tolerance."""
    net = ", ".join(
        f"{quantity_of(j.label).name} {value_text(j.label, j.median)} +- "
        f"{value_text(j.label, j.sigma)} (1 sigma)"
        + (f", tolerance {value_text(j.label, j.tolerance)}" if j.tolerance is not None else "")
        for j in result.judgements
    )
    above = []
    for label in DEFAULT_TOLERANCES:
        iv, tol = est.labels.get(label), float(tolerances[label])
        if iv is not None and iv.low > tol:
            q = quantity_of(label)
            lo, hi = (f"{x * q.factor:.{q.digits}f}" for x in (iv.low, iv.high))
            above.append(
                f"{q.name} {value_text(label, iv.value)} (95 % {lo} to {hi}), above the "
                f"tolerance {value_text(label, tol)}"
            )
    return (
        f"uncertain: the network says valid ({net}), but the geometric estimator on the same "
        f"frames measures {'; '.join(above)}"
    )

"""The verdict at the user's tolerance (issue 15), and how well it matches the true labels.

A prediction ``p`` of a label with the network's error ``sigma`` (measured on new scenes) is
judged against the user's tolerance ``t`` in that label's units:

- **recalibrate** when ``p - 2 sigma > t`` (even an optimistic reading is too much),
- **valid** when ``p + 2 sigma < t`` (even a pessimistic reading is fine),
- **uncertain** otherwise: the prediction cannot tell; look at more frames.

Overall: recalibrate when any label says so, valid when every label does, else uncertain.
The paper's rule (method section 8) stays as :func:`paper_verdict`: valid when the predicted
WODE is within 2 sigma of zero.

Against the truth, "positive" is **recalibrate** (the true label above the tolerance):
precision is the share of recalibrate verdicts that were needed, recall the share of needed
recalibrations that were called. Uncertain verdicts are counted apart; the metrics are over
the decided ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

VALID, RECALIBRATE, UNCERTAIN = "valid", "recalibrate", "uncertain"
POSITIVE = RECALIBRATE


@dataclass(frozen=True)
class Quantity:
    """How a label is named and printed: its name, unit, and the factor from label units to
    printed units (depth error is a fraction, printed in percent)."""

    name: str
    unit: str
    factor: float = 1.0
    digits: int = 2


QUANTITIES: dict[str, Quantity] = {
    "wode": Quantity("WODE", "", 1.0, 3),
    "misalignment_px": Quantity("vertical misalignment", "px", 1.0, 2),
    "depth_error": Quantity("depth error", "%", 100.0, 2),
}


def paper_verdict(pred_wode: float, sigma: float) -> str:
    """The paper's rule: ``"valid"`` when ``pred_wode < 2 sigma``, else ``"recalibrate"``."""
    return VALID if pred_wode < 2.0 * sigma else RECALIBRATE


def tolerance_verdicts(pred: np.ndarray, sigma: float, tolerance: float) -> np.ndarray:
    """Verdict of each prediction ``pred`` (n,) with error ``sigma`` against ``tolerance``
    (label units): (n,) str array of valid / recalibrate / uncertain."""
    p = np.asarray(pred, dtype=np.float64)
    out = np.full(p.shape, UNCERTAIN, dtype=object)
    out[p - 2.0 * sigma > tolerance] = RECALIBRATE
    out[p + 2.0 * sigma < tolerance] = VALID
    return out.astype(str)


def tolerance_verdict(pred: float, sigma: float, tolerance: float) -> str:
    """The verdict of one prediction (see the module docstring)."""
    return str(tolerance_verdicts(np.array([pred]), sigma, tolerance)[0])


def overall_verdict(verdicts: Sequence[str]) -> str:
    """Recalibrate when any label says so, valid when every one does, else uncertain."""
    if RECALIBRATE in verdicts:
        return RECALIBRATE
    return VALID if verdicts and all(v == VALID for v in verdicts) else UNCERTAIN


def overall_verdicts(per_label: np.ndarray) -> np.ndarray:
    """Row-wise :func:`overall_verdict` of (n, L) verdicts: (n,) str."""
    v = np.asarray(per_label, dtype=str).reshape(len(per_label), -1)
    out = np.full(len(v), UNCERTAIN, dtype=object)
    out[np.all(v == VALID, axis=1)] = VALID
    out[np.any(v == RECALIBRATE, axis=1)] = RECALIBRATE
    return out.astype(str)


def verdict_line(label: str, pred: float, sigma: float, tolerance: float, verdict: str) -> str:
    """``vertical misalignment 1.40 px +- 0.30 (1 sigma), tolerance 1.00 px: recalibrate``;
    every ``+-`` calq prints is one sigma."""
    q = QUANTITIES.get(label, Quantity(label, ""))
    unit = f" {q.unit}" if q.unit else ""
    d = q.digits
    tail = " (look at more frames)" if verdict == UNCERTAIN else ""
    return (
        f"{q.name} {pred * q.factor:.{d}f}{unit} +- {sigma * q.factor:.{d}f} (1 sigma), "
        f"tolerance {tolerance * q.factor:.{d}f}{unit}: {verdict}{tail}"
    )


PREDICTION_NOTE = (
    "each number is CalQNet's prediction +- its error sigma on new scenes (1 sigma, test "
    "split); recalibrate when prediction - 2 sigma > tolerance, valid when prediction + 2 "
    "sigma < tolerance, else uncertain"
)


def ratio(a: int, b: int) -> float:
    """``a / b``; NaN when ``b`` is 0 (precision of a rule that judged nothing positive)."""
    return a / b if b else math.nan


def rule_metrics(verdicts: np.ndarray, needs_recalibration: Any) -> dict[str, Any]:
    """Accuracy, precision and recall of verdicts (n,) against the truth (n,) bool (True:
    the true label exceeds the tolerance), positive = recalibrate, over the decided verdicts;
    the uncertain ones counted apart. Confusion rows: truth (recalibrate, valid); columns:
    verdict (recalibrate, valid)."""
    v = np.asarray(verdicts, dtype=str)
    truth = np.asarray(needs_recalibration, dtype=bool)
    pos, neg = v == RECALIBRATE, v == VALID
    tp, fp = int(np.sum(pos & truth)), int(np.sum(pos & ~truth))
    fn, tn = int(np.sum(neg & truth)), int(np.sum(neg & ~truth))
    decided, n = tp + fp + fn + tn, int(v.size)
    return {
        "positive": f"positive = {POSITIVE}",
        "n": n,
        "decided": decided,
        "uncertain": n - decided,
        "decided_share": ratio(decided, n),
        "accuracy": ratio(tp + tn, decided),
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
        "confusion_matrix": {
            "rows": ["truth recalibrate", "truth valid"],
            "columns": [RECALIBRATE, VALID],
            "counts": [[tp, fn], [fp, tn]],
        },
    }


def tolerance_rule_metrics(
    labels: Sequence[str],
    pred: np.ndarray,
    truth: np.ndarray,
    sigma: Mapping[str, float],
    tolerances: Mapping[str, float],
) -> dict[str, Any]:
    """:func:`rule_metrics` per label and overall for predictions and true labels (n, L) in
    label units; ``sigma`` and ``tolerances`` per label."""
    pred = np.asarray(pred, dtype=np.float64).reshape(len(pred), -1)
    truth = np.asarray(truth, dtype=np.float64).reshape(len(truth), -1)
    verdicts = np.empty(pred.shape, dtype=object)
    needed = np.zeros(pred.shape, dtype=bool)
    out: dict[str, Any] = {"labels": {}}
    for c, k in enumerate(labels):
        verdicts[:, c] = tolerance_verdicts(pred[:, c], sigma[k], tolerances[k])
        needed[:, c] = truth[:, c] > tolerances[k]
        m = rule_metrics(verdicts[:, c], needed[:, c])
        out["labels"][k] = {"tolerance": float(tolerances[k]), "sigma": float(sigma[k]), **m}
    out["overall"] = rule_metrics(
        overall_verdicts(verdicts), np.any(needed, axis=1, keepdims=False)
    )
    return out

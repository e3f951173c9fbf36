"""Deciding over many frames (issue 16): the median of k predictions, its sigma, the verdict.

A deployed rig sees many frames of one drift. The median of the network's predictions over
k of them is steadier than one frame's, by how much depends on how the errors of those frames
are related:

- independent normal errors of sigma_1: the median of k frames has a sigma close to
  ``MEDIAN_EFFICIENCY * sigma_1 / sqrt(k)`` (``sqrt(pi / 2) = 1.2533``, the median's large-k
  factor over the mean's ``1 / sqrt(k)``; for small k an upper bound: k = 3 gives
  0.67 sigma_1, not 0.72);
- what the frames of one drift share (the network's bias for that drift and rig, the scene
  content of consecutive frames) is common to them: it stays in the median whatever k.

So sigma_k is measured, not derived. :func:`frames_table` (``calq-train eval --split sequence
--window K``) cuts each group of the sequence split (frames sharing one true drift) into
consecutive, non-overlapping windows of K frames in ``sequence_pos`` order (:func:`windows`),
takes the median per label and the standard deviation of its error over the windows, and
judges each median by the tolerance rule with that sigma. ``eval --store-sigma`` keeps the
measured values in the checkpoint as ``sigma_frames`` ``{label: {k: sigma}}``.

The running aggregation of ``check --pairs`` and ``monitor`` (:class:`RunningVerdict`,
:func:`run_stream`) judges the median of the frames seen so far with, per label, the stored
sigma at the largest stored k <= n (:class:`FrameSigmas`), or, when none is stored,
``1.2533 sigma_1 / sqrt(n)`` from the decision sigma sigma_1 (n = 1: sigma_1): an estimate that
assumes independent frames, and says so. Here n counts independent frames: a frame that
repeats the view before it (a parked rig's still scene, :mod:`calq_check.still`) enters the
median but not n, its error being its predecessor's. The rule is :mod:`calq_check.verdict`'s.
Numpy only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calq_check.verdict import (
    UNCERTAIN,
    overall_verdict,
    paper_verdict,
    tolerance_rule_metrics,
    tolerance_verdict,
)
from calq_common.errors import CheckpointError, ConfigError

MEDIAN_EFFICIENCY = math.sqrt(math.pi / 2.0)  # 1.2533: sigma of a median / sigma of a mean
RULES = ("tolerance", "paper")


def independent_sigma(sigma_1: float, n: int) -> float:
    """Sigma of the median of ``n`` frames whose errors are independent with sigma
    ``sigma_1`` (label units): ``sigma_1`` for one frame, else ``1.2533 sigma_1 / sqrt(n)``."""
    if n < 1:
        raise ValueError(f"n: expected at least one frame, got {n}")
    return float(sigma_1) if n == 1 else MEDIAN_EFFICIENCY * float(sigma_1) / math.sqrt(n)


# -- windows of a sequence split ----------------------------------------------------------------


@dataclass(frozen=True)
class Sequences:
    """Where each sample of a split sits: ``sequence_id`` (n,) int (its group: one true drift)
    and ``sequence_pos`` (n,) int (its frame order in the group), in split order."""

    sequence_id: np.ndarray
    sequence_pos: np.ndarray


def windows(seq: Sequences, k: int) -> np.ndarray:
    """Sample indices (w, k) int64: per group, consecutive non-overlapping runs of ``k``
    frames in ``sequence_pos`` order (a group's last frames short of ``k`` left out); groups
    in the order they first appear in the split."""
    if k < 1:
        raise ConfigError(f"frames: expected a positive number of frames, got {k}")
    ids = np.asarray(seq.sequence_id).reshape(-1)
    pos = np.asarray(seq.sequence_pos).reshape(-1)
    _, first = np.unique(ids, return_index=True)
    rows = []
    for g in ids[np.sort(first)]:
        members = np.flatnonzero(ids == g)
        members = members[np.argsort(pos[members], kind="stable")]
        rows.append(members[: members.size // k * k].reshape(-1, k))
    return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, k), np.int64)


def _longest_group(seq: Sequences) -> int:
    _, counts = np.unique(np.asarray(seq.sequence_id), return_counts=True)
    return int(counts.max(initial=0))


def frames_table(
    pred: np.ndarray,
    truth: np.ndarray,
    seq: Sequences,
    ks: Iterable[int],
    labels: Sequence[str],
    tolerances: Mapping[str, float],
) -> list[dict[str, Any]]:
    """The decision over k frames, one row per k (ascending, duplicates once).

    ``pred``, ``truth`` (n, L) label units, columns in ``labels`` order (the primary first).
    Per k: ``n`` windows, ``groups`` holding one, and per label the median's error
    (``sigma``, ``bias``, ``mae``), ``sigma_if_independent`` (what 1.2533 sigma_1 / sqrt(k)
    would claim, sigma_1 the per-frame sigma of this split) and the tolerance rule applied to
    the median with this k's sigma (:func:`calq_check.verdict.rule_metrics`); at the top, the
    primary label's sigma and the overall rule's decided share, accuracy, precision and
    recall. ConfigError when no group holds ``k`` frames.
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(len(pred), -1)
    truth = np.asarray(truth, dtype=np.float64).reshape(len(truth), -1)
    sigma_1 = np.std(pred - truth, axis=0)
    out = []
    for k in sorted(set(int(v) for v in ks)):
        win = windows(seq, k)
        if not len(win):
            raise ConfigError(
                f"frames {k}: no group of the split has {k} frames (the longest has "
                f"{_longest_group(seq)})"
            )
        med, true = np.median(pred[win], axis=1), np.median(truth[win], axis=1)
        err = med - true
        sigma = {lab: float(np.std(err[:, c])) for c, lab in enumerate(labels)}
        rule = tolerance_rule_metrics(labels, med, true, sigma, tolerances)
        per_label = {
            lab: {
                **rule["labels"][lab],
                "bias": float(np.mean(err[:, c])),
                "mae": float(np.mean(np.abs(err[:, c]))),
                "sigma_if_independent": independent_sigma(float(sigma_1[c]), k),
            }
            for c, lab in enumerate(labels)
        }
        overall = rule["overall"]
        out.append(
            {
                "k": k,
                "n": len(win),
                "groups": int(np.unique(np.asarray(seq.sequence_id)[win[:, 0]]).size),
                "sigma": sigma[labels[0]],
                "sigma_if_independent": per_label[labels[0]]["sigma_if_independent"],
                **{m: overall[m] for m in ("decided_share", "accuracy", "precision", "recall")},
                "uncertain": overall["uncertain"],
                "labels": per_label,
            }
        )
    return out


# -- the sigma of a running median --------------------------------------------------------------


def parse_sigma_frames(value: Any, labels: Sequence[str]) -> dict[str, dict[int, float]]:
    """A checkpoint's ``sigma_frames`` as ``{label: {k: sigma}}`` for ``labels`` (k int >= 1,
    sigma finite and positive; anything else left out; None: empty)."""
    out: dict[str, dict[int, float]] = {}
    if not isinstance(value, Mapping):
        return out
    for label in labels:
        stored = value.get(label)
        if not isinstance(stored, Mapping):
            continue
        good = {}
        for k, s in stored.items():
            try:
                kk, ss = int(k), float(s)
            except (TypeError, ValueError):
                continue
            if kk >= 1 and math.isfinite(ss) and ss > 0:
                good[kk] = ss
        if good:
            out[label] = dict(sorted(good.items()))
    return out


@dataclass(frozen=True)
class FrameSigmas:
    """The sigma of the median of n frames, per label (label units).

    ``single``: the decision sigma of one frame (test split); ``stored``: ``{label: {k:
    sigma}}`` measured on a sequence split (a checkpoint's ``sigma_frames``).
    """

    single: Mapping[str, float]
    stored: Mapping[str, Mapping[int, float]] = field(default_factory=dict)

    def at(self, label: str, n: int) -> tuple[float, bool]:
        """(sigma of the median of ``n`` frames, whether it assumed independent frames): the
        stored sigma at the largest stored k <= n, else :func:`independent_sigma`."""
        stored = self.stored.get(label, {})
        ks = [k for k in stored if k <= n]
        if ks:
            return float(stored[max(ks)]), False
        return independent_sigma(self.single[label], n), n > 1

    def basis(self) -> str:
        """One line saying where the sigmas come from."""
        if self.stored:
            ks = sorted({k for v in self.stored.values() for k in v})
            return (
                "sigma of the median of n frames measured on a sequence split (k = "
                f"{', '.join(map(str, ks))}; the largest k <= n)"
            )
        return (
            "sigma of the median of n frames assumed 1.2533 sigma / sqrt(n) (independent "
            "frames: optimistic when frames share errors; measure it with calq-train eval "
            "--split sequence --window K --store-sigma)"
        )

    def frames_to_decide(self, label: str, margin: float) -> int | None:
        """The fewest frames whose sigma (:meth:`at`) lets a median ``margin`` away from the
        tolerance decide (``2 sigma < margin``, label units); None when no number of frames
        does (a stored sigma that levels off above ``margin / 2``, or a zero margin)."""
        if not margin > 0:
            return None
        stored = self.stored.get(label, {})
        if stored:
            hits = [n for n in range(1, max(stored) + 1) if 2.0 * self.at(label, n)[0] < margin]
            return hits[0] if hits else None
        sigma_1 = float(self.single[label])
        if 2.0 * sigma_1 < margin:
            return 1
        n = math.floor((2.0 * MEDIAN_EFFICIENCY * sigma_1 / margin) ** 2) + 1
        return max(n, 2)


# -- judging ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rule:
    """How a verdict is taken: ``tolerance`` (against ``tolerances``, {label: value}; None
    values and missing labels: the checkpoint's defaults) or ``paper`` (WODE within 2 sigma of
    0)."""

    name: str = "tolerance"
    tolerances: dict[str, float | None] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name not in RULES:
            raise CheckpointError(f"rule: expected one of {', '.join(RULES)}, got {self.name!r}")

    def resolve(self, defaults: Mapping[str, float]) -> dict[str, float]:
        """The tolerance per label of ``defaults``: the given one, else the default."""
        given = {k: t for k, t in self.tolerances.items() if t is not None}
        return {k: float(given.get(k, v)) for k, v in defaults.items()}


DEFAULT_RULE = Rule()


@dataclass(frozen=True)
class Judgement:
    """The verdict on one label: the median prediction over the frames and its sigma (label
    units), the tolerance it was judged against (None under the paper's rule) and the verdict."""

    label: str
    median: float
    sigma: float
    tolerance: float | None
    verdict: str


def judge_medians(
    medians: Mapping[str, float],
    sigmas: Mapping[str, float],
    tolerances: Mapping[str, float],
    rule: Rule,
) -> tuple[tuple[Judgement, ...], str]:
    """The judgement per label of ``medians`` with ``sigmas`` (label units) and the overall
    verdict; the paper's rule judges ``wode`` alone."""
    if rule.name == "paper":
        m, s = float(medians["wode"]), float(sigmas["wode"])
        v = paper_verdict(m, s)
        return (Judgement("wode", m, s, None, v),), v
    out = []
    for k, m in medians.items():
        t, s = float(tolerances[k]), float(sigmas[k])
        out.append(Judgement(k, float(m), s, t, tolerance_verdict(float(m), s, t)))
    return tuple(out), overall_verdict([j.verdict for j in out])


@dataclass(frozen=True)
class ToDecide:
    """What would decide an uncertain label (label units): a median below ``valid_below``
    (tolerance - 2 sigma, at this sigma) or above ``recalibrate_above`` (tolerance + 2 sigma);
    or, at this median, ``frames`` independent frames in all (None: no number of frames does,
    :meth:`FrameSigmas.frames_to_decide`), ``measured``: from a stored sigma of k frames, not
    from the independence formula."""

    label: str
    tolerance: float
    sigma: float
    valid_below: float
    recalibrate_above: float
    frames: int | None
    measured: bool = False


def to_decide(judgements: Sequence[Judgement], sigmas: FrameSigmas) -> tuple[ToDecide, ...]:
    """:class:`ToDecide` of each uncertain judgement under the tolerance rule."""
    out = []
    for j in judgements:
        if j.tolerance is None or j.verdict != UNCERTAIN:
            continue
        t, s = float(j.tolerance), float(j.sigma)
        frames = sigmas.frames_to_decide(j.label, abs(t - j.median))
        measured = bool(sigmas.stored.get(j.label))
        out.append(ToDecide(j.label, t, s, t - 2.0 * s, t + 2.0 * s, frames, measured))
    return tuple(out)


@dataclass(frozen=True)
class Estimate:
    """The judgement of the median of the ``n`` frames of a window, ``n_independent`` of them
    independent (the n of the sigma: the others repeated the view before them; 0: all ``n``);
    ``independent``: some label's sigma assumed independent frames (:meth:`FrameSigmas.at`)."""

    n: int
    judgements: tuple[Judgement, ...]
    verdict: str
    independent: bool
    n_independent: int = 0

    @property
    def independent_frames(self) -> int:
        """The independent frames of the window (the n of the sigma)."""
        return self.n_independent or self.n

    @property
    def still(self) -> bool:
        """Whether some frames repeated the view before them (a still scene)."""
        return self.independent_frames < self.n


class RunningVerdict:
    """The median per label of the frames added since the last :meth:`reset`, judged.

    The tolerance rule judges the median of n frames with :meth:`FrameSigmas.at` (n); the
    paper's rule keeps its one-frame sigma (it has no "uncertain", so it never decides early).
    """

    def __init__(
        self,
        labels: Sequence[str],
        sigmas: FrameSigmas,
        tolerances: Mapping[str, float],
        rule: Rule,
    ) -> None:
        self.labels = tuple(labels)
        self.sigmas = sigmas
        self.tolerances = dict(tolerances)
        self.rule = rule
        self._rows: list[np.ndarray] = []
        self._views = 0

    @property
    def decisive(self) -> bool:
        """Whether a verdict can end the window (the tolerance rule's valid or recalibrate)."""
        return self.rule.name == "tolerance"

    def reset(self) -> None:
        self._rows.clear()
        self._views = 0

    def add(self, values: np.ndarray, new_view: bool = True) -> Estimate:
        """Add one frame's prediction (L,) label units; the estimate over the window.
        ``new_view`` False: the frame repeats the view of the one before (a still scene), so
        it enters the median but not the n of the sigma (a window's first frame always does)."""
        row = np.asarray(values, dtype=np.float64).reshape(-1)
        if row.size != len(self.labels):
            raise ValueError(f"expected {len(self.labels)} label values, got {row.size}")
        self._rows.append(row)
        self._views += 1 if new_view or not self._views else 0
        n, views = len(self._rows), self._views  # views: the independent frames
        medians = dict(zip(self.labels, np.median(np.stack(self._rows), axis=0), strict=True))
        if self.decisive:
            at = {k: self.sigmas.at(k, views) for k in self.labels}
        else:
            at = {k: (float(self.sigmas.single[k]), False) for k in self.labels}
        sig = {k: s for k, (s, _) in at.items()}
        judgements, verdict = judge_medians(medians, sig, self.tolerances, self.rule)
        assumed = any(at[j.label][1] for j in judgements)
        return Estimate(n, judgements, verdict, assumed, views)


# -- the stream ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class StreamOptions:
    """When a running aggregation stops: at the first decision (``stop_at_decision``), never
    (False: every frame), or, ``continuous``, never but starting a new window after each
    decision; after ``max_frames`` frames at most (None: no limit)."""

    stop_at_decision: bool = True
    continuous: bool = False
    max_frames: int | None = None

    def __post_init__(self) -> None:
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"max frames: expected a positive number, got {self.max_frames}")


UNTIL_DECIDED = StreamOptions()


@dataclass(frozen=True)
class Step:
    """One frame of a stream: its position from 0 (``index``), name, prediction per label
    (label units), the first frame of the window it was judged in (``window_start``), the
    estimate over that window, whether that estimate decided (valid or recalibrate under
    the tolerance rule), and whether the frame was a new view (False: it repeated the one
    before, :meth:`RunningVerdict.add`)."""

    index: int
    name: str
    values: tuple[float, ...]
    window_start: int
    estimate: Estimate
    decided: bool
    new_view: bool = True


StreamItem = tuple[str, np.ndarray] | tuple[str, np.ndarray, bool]


def run_stream(
    items: Iterable[StreamItem], running: RunningVerdict, options: StreamOptions
) -> Iterator[Step]:
    """Judge frames ``(name, prediction (L,)[, new_view])`` as they come (``new_view``, default
    True: :meth:`RunningVerdict.add`); stop as ``options`` says. The next item is only asked
    for when the stream goes on, so a lazy ``items`` reads no frame past the decision."""
    running.reset()
    start = 0
    for i, item in enumerate(items):
        name, values = item[0], item[1]
        new_view = bool(item[2]) if len(item) > 2 else True
        estimate = running.add(values, new_view)
        decided = running.decisive and estimate.verdict != UNCERTAIN
        floats = tuple(float(v) for v in values)
        yield Step(i, name, floats, start, estimate, decided, new_view)
        if decided and options.continuous:
            running.reset()
            start = i + 1
        elif decided and options.stop_at_decision:
            return
        if options.max_frames is not None and i + 1 >= options.max_frames:
            return

"""How flat a split's primary label is on ``[0, L_hi]``: the measure of ``sampling: balanced``
(:mod:`calq_datagen.geometry.balance`) that ``calq-datagen stats`` reports for every split.

``L_hi`` is the top of the balanced range, the primary label at ``d = +range_factor d_thr``:
a balanced dataset stores it (attribute ``label_high``); for another dataset whose primary
label is ``wode`` it is computed from the shard's calibration, so that a uniform dataset of
the same recipe is measured on the same range. Values above ``L_hi`` (uniform draws reach
corners whose label exceeds it) are counted apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calq_common.errors import ShardError
from calq_datagen.geometry.wode import wode_label
from calq_datagen.shards.info import DatasetInfo

FLAT_BINS = 10


@dataclass(frozen=True)
class Flatness:
    """The primary label's histogram on ``[0, high]``.

    Attributes:
        label: the primary label (``labels[0]``).
        high: ``L_hi``, in the label's units.
        counts: samples per bin, ``len(counts)`` equal bins from 0 to ``high``.
        above: values above ``high``.
    """

    label: str
    high: float
    counts: tuple[int, ...]
    above: int

    @property
    def ratio(self) -> float:
        """Flatness, max / min bin count (1 is flat; ``inf`` when a bin is empty)."""
        lo = min(self.counts)
        return float(max(self.counts)) / lo if lo else float("inf")

    def to_dict(self) -> dict[str, Any]:
        """JSON form; ``flatness`` is ``None`` when a bin is empty."""
        ratio = self.ratio
        return {
            "label": self.label,
            "range": [0.0, self.high],
            "counts": list(self.counts),
            "above": self.above,
            "flatness": ratio if np.isfinite(ratio) else None,
        }

    def line(self) -> str:
        """One text row: the range, the extreme bin counts and the flatness (max/min, which has
        no value while a bin is empty: then how many bins are)."""
        empty = sum(1 for c in self.counts if c == 0)
        ratio = f"{self.ratio:.2f}" if not empty else f"undefined ({empty} empty bin(s))"
        return (
            f"  {self.label} on [0, {self.high:.4g}] (L_hi) in {len(self.counts)} bins: "
            f"{min(self.counts)} to {max(self.counts)} per bin, flatness max/min {ratio}"
            + (f"; {self.above} above L_hi" if self.above else "")
        )


def label_flatness(label: str, values: np.ndarray, high: float, bins: int = FLAT_BINS) -> Flatness:
    """The :class:`Flatness` of ``values`` (n,) on ``[0, high]`` (NaN left out; ``+inf``, a harm
    label without a positive disparity, counts as above)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    counts, _ = np.histogram(v[v <= high], bins=bins, range=(0.0, high))
    return Flatness(label, float(high), tuple(int(c) for c in counts), int(np.sum(v > high)))


def label_high_of(info: DatasetInfo) -> float | None:
    """``L_hi`` of a dataset (module docstring); ``None`` when neither stored nor computable
    (another primary label, or no usable calibration: the statistics do without it)."""
    if info.label_high is not None:
        return float(info.label_high)
    if info.primary != "wode" or len(info.d_thr) != 6:
        return None
    try:
        calib = info.calibration
    except ShardError:
        return None
    d_thr = np.asarray(info.d_thr, dtype=np.float64)
    return float(wode_label(calib, info.range_factor * d_thr, d_thr).wode)

"""The leak audit: how much of each label a network could read from things a drifted rig never
shows (method section 9).

On a deployed rig the stored calibration is fixed, so the left image's view, zoom and crop never
change; whatever of that varies with the disturbance in a dataset is a shortcut. Per sample the
audit measures these nuisances:

==================  =====  ==================================================================
view_rotation_deg   deg    angle of ``R1' R1*^T``: the left rectified view against the
                           undisturbed one (``R1*, P1* = stereo_rectify(C, alpha)``)
tilt/pan/roll_deg   deg    its rotation vector's components about x, y, z
focal_px            px     rectified focal length ``P1'[0, 0]``
principal_x/y_px    px     principal point ``P1'[0, 2], P1'[1, 2]``
crop_w/h_px         px     the validity crop's size in the full-size rectified image
border_fraction     1      share of the stored pixels (left and right) exactly 0 in every
                           channel
brightness          grey   mean grey value of the stored left image
==================  =====  ==================================================================

``R1', P1'`` are the shard's per-sample ``R1, P1`` (schema 2); without them they are recomputed:
drift geometry rectifies every sample with the stored calibration (``R1' = R1*``), paper
geometry with ``stereo_rectify(apply_disturbance(C, d), alpha)``, ``C`` the shard's calibration
and ``d`` the sample's disturbance. For each nuisance the audit reports its range and Spearman
r with each label; for each label the sigma of the better of two cross-validated regressors
from the nuisances alone (:mod:`.audit_models`) beside the label's spread. No leak: every
``|r| < 0.1`` and a nuisance-only sigma equal to the spread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calq_common.errors import ShardError
from calq_common.progress import Progress
from calq_datagen.analysis.audit_models import NuisanceFit, fit_nuisances
from calq_datagen.analysis.stats import label_names
from calq_datagen.geometry.calibration import StereoCalibration, rotation_angle_rad
from calq_datagen.geometry.disturbance import apply_disturbance
from calq_datagen.geometry.transforms import DEFAULT_ALPHA, stereo_rectify
from calq_datagen.shards import ShardReader, shard_paths

Array = NDArray[np.float64]

NUISANCES: dict[str, tuple[str, str]] = {
    "view_rotation_deg": ("deg", "left view rotation angle(R1' R1*^T)"),
    "tilt_deg": ("deg", "tilt (rotation about x)"),
    "pan_deg": ("deg", "pan (rotation about y)"),
    "roll_deg": ("deg", "roll (rotation about z)"),
    "focal_px": ("px", "rectified focal length P1'[0,0]"),
    "principal_x_px": ("px", "principal point x P1'[0,2]"),
    "principal_y_px": ("px", "principal point y P1'[1,2]"),
    "crop_w_px": ("px", "crop width"),
    "crop_h_px": ("px", "crop height"),
    "border_fraction": ("1", "border fraction (pixels exactly 0)"),
    "brightness": ("grey", "mean brightness of the left image"),
}
"""Nuisance name -> (unit, description), in report order."""

LEAK_R = 0.1  # |Spearman r| from which a significant correlation is a leak
LEAK_P = 1e-3  # ... significant: two-sided p below this
LEAK_SIGMA_RATIO = 0.9  # a nuisance-only sigma below this share of the spread is a leak
_IMAGE_BATCH = 32  # samples per image read


# -- nuisances (pure) -----------------------------------------------------------------------


def view_nuisances(R1: Array, P1: Array, R1_ref: Array) -> dict[str, Array]:
    """The view nuisances of the left rectified cameras.

    Args:
        R1: (n, 3, 3) rectifying rotations the samples were made with.
        P1: (n, 3, 4) their projections, pixels.
        R1_ref: (3, 3) the undisturbed rectifying rotation ``R1*``.

    Returns:
        ``view_rotation_deg, tilt_deg, pan_deg, roll_deg, focal_px, principal_x_px,
        principal_y_px``, each (n,) float64.
    """
    rel = np.asarray(R1, dtype=np.float64) @ np.asarray(R1_ref, dtype=np.float64).T
    angle = rotation_angle_rad(rel)
    skew = np.stack(
        [rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]],
        axis=-1,
    )
    norm = np.linalg.norm(skew, axis=-1, keepdims=True)
    axis = np.divide(skew, norm, out=np.zeros_like(skew), where=norm > 0)
    rotvec = np.degrees(axis * angle[:, None])
    P1 = np.asarray(P1, dtype=np.float64)
    return {
        "view_rotation_deg": np.degrees(angle),
        "tilt_deg": rotvec[:, 0],
        "pan_deg": rotvec[:, 1],
        "roll_deg": rotvec[:, 2],
        "focal_px": P1[:, 0, 0].copy(),
        "principal_x_px": P1[:, 0, 2].copy(),
        "principal_y_px": P1[:, 1, 2].copy(),
    }


def image_nuisances(left: NDArray[np.uint8], right: NDArray[np.uint8]) -> dict[str, Array]:
    """``border_fraction`` and ``brightness`` (n,) of stored pairs ``(n, H, W, C)`` uint8."""
    black = (
        (left == 0).all(axis=-1).mean(axis=(1, 2)) + (right == 0).all(axis=-1).mean(axis=(1, 2))
    ) / 2.0
    return {"border_fraction": black, "brightness": left.mean(axis=(1, 2, 3))}


def paper_rectifications(calib: StereoCalibration, d: Array, alpha: float) -> tuple[Array, Array]:
    """``(R1, P1)`` (n, 3, 3), (n, 3, 4) of ``stereo_rectify(apply_disturbance(calib, d_i))``
    for the disturbances ``d`` (n, 6), metres and radians."""
    rects = [stereo_rectify(apply_disturbance(calib, di), alpha) for di in np.asarray(d)]
    if not rects:
        return np.zeros((0, 3, 3)), np.zeros((0, 3, 4))
    return np.stack([r.R1 for r in rects]), np.stack([r.P1 for r in rects])


# -- reading --------------------------------------------------------------------------------


@dataclass(frozen=True)
class AuditData:
    """The per-sample columns of a dataset the audit works on.

    Attributes:
        path: the dataset folder or shard; ``split``: the split read (None: all).
        geometry: ``"paper"`` or ``"drift"`` (``"mixed"`` when the shards disagree).
        nuisances: name -> (n,) float64, the keys of :data:`NUISANCES`.
        labels: label name -> (n,) float64 (NaN where a shard lacks it or it is undefined).
    """

    path: Path
    split: str | None
    geometry: str
    nuisances: dict[str, Array]
    labels: dict[str, Array]

    @property
    def n(self) -> int:
        return int(next(iter(self.nuisances.values())).size) if self.nuisances else 0


def _geometry(reader: ShardReader) -> str:
    return reader.info.geometry


def _shard_rectifications(reader: ShardReader, labels: dict[str, Any]) -> tuple[Array, Array]:
    if "R1" in labels and "P1" in labels:
        return np.asarray(labels["R1"], np.float64), np.asarray(labels["P1"], np.float64)
    calib = reader.calibration
    alpha = float(reader.pipeline.get("alpha", DEFAULT_ALPHA))
    n = len(reader)
    if _geometry(reader) == "drift":
        rect = stereo_rectify(calib, alpha)
        return np.repeat(rect.R1[None], n, axis=0), np.repeat(rect.P1[None], n, axis=0)
    return paper_rectifications(calib, labels["disturbance"].reshape(n, 6), alpha)


def _image_columns(reader: ShardReader, progress: Progress | None) -> dict[str, Array]:
    parts: dict[str, list[Array]] = {"border_fraction": [], "brightness": []}
    n = len(reader)
    for a in range(0, n, _IMAGE_BATCH):
        left, right = reader.pairs(a, min(n, a + _IMAGE_BATCH))
        for k, v in image_nuisances(left, right).items():
            parts[k].append(v)
        if progress is not None:
            progress(len(left))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}


def _shard_columns(
    reader: ShardReader, progress: Progress | None
) -> tuple[dict[str, Array], dict[str, Array]]:
    labels = reader.labels()
    R1, P1 = _shard_rectifications(reader, labels)
    alpha = float(reader.pipeline.get("alpha", DEFAULT_ALPHA))
    R1_ref = stereo_rectify(reader.calibration, alpha).R1
    crop = np.asarray(labels["crop"], np.float64).reshape(-1, 4)
    nuisances = {
        **view_nuisances(R1, P1, R1_ref),
        "crop_w_px": crop[:, 2],
        "crop_h_px": crop[:, 3],
        **_image_columns(reader, progress),
    }
    names = label_names(labels, reader.info.labels)
    return nuisances, {k: np.asarray(labels[k], np.float64) for k in names}


def read_audit_data(
    path: str | Path, split: str | None = None, progress: Progress | None = None
) -> AuditData:
    """Every sample's nuisances and labels under ``path`` (a dataset folder or one shard).

    ``progress`` is called with the number of samples whose images were just read.

    Raises:
        ShardError: no such folder or shard, an unknown split, no shards, or an unreadable one.
    """
    p = Path(path)
    if not p.exists():
        raise ShardError(f"{p}: no such dataset folder or shard")
    paths = shard_paths(p, split)
    if not paths:
        where = f" in split {split!r}" if split else ""
        raise ShardError(f"{p}: no shards found{where}")
    columns: dict[str, list[Array]] = {k: [] for k in NUISANCES}
    per_shard: list[dict[str, Array]] = []
    geometries = set()
    for sp in paths:
        with ShardReader(sp) as r:
            nuisances, labels = _shard_columns(r, progress)
            geometries.add(_geometry(r))
        for k in NUISANCES:
            columns[k].append(nuisances[k])
        per_shard.append(labels)
    order = label_names({k: np.zeros(1) for s in per_shard for k in s})
    order += [k for s in per_shard for k in s if k not in order]
    counts = [v.size for v in columns["focal_px"]]
    labels_out = {
        name: np.concatenate(
            [s.get(name, np.full(c, np.nan)) for s, c in zip(per_shard, counts, strict=True)]
        )
        for name in dict.fromkeys(order)
    }
    geometry = geometries.pop() if len(geometries) == 1 else "mixed"
    return AuditData(
        p, split, geometry, {k: np.concatenate(v) for k, v in columns.items()}, labels_out
    )


# -- the report -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RankCorrelation:
    """Spearman ``r`` of a nuisance with a label over ``n`` samples, and its two-sided ``p``."""

    r: float
    p: float
    n: int


def rank_correlation(x: Array, y: Array) -> RankCorrelation | None:
    """Spearman r of ``x`` and ``y`` over the rows where both are finite (None when fewer than
    3 rows or either is constant there: r is undefined)."""
    from scipy.stats import spearmanr

    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3 or np.ptp(x[ok]) == 0 or np.ptp(y[ok]) == 0:
        return None
    res = spearmanr(x[ok], y[ok])
    return RankCorrelation(float(res.statistic), float(res.pvalue), int(ok.sum()))


@dataclass(frozen=True)
class NuisanceSummary:
    """Range of one nuisance and its Spearman r with each label (None: undefined)."""

    name: str
    minimum: float
    median: float
    maximum: float
    spearman: dict[str, RankCorrelation | None]

    @property
    def unit(self) -> str:
        return NUISANCES[self.name][0]


@dataclass(frozen=True)
class LabelAudit:
    """The nuisance-only fit of one label and its strongest rank correlation.

    Attributes:
        label: the label's name; ``fit``: the cross-validated regressors.
        strongest: the nuisance with the largest |r| (None when none is defined).
        strongest_r: that correlation.
    """

    label: str
    fit: NuisanceFit
    strongest: str | None
    strongest_r: RankCorrelation | None

    @property
    def correlated(self) -> bool:
        """The strongest correlation is a leak: significant and ``|r| >= LEAK_R``."""
        c = self.strongest_r
        return c is not None and abs(c.r) >= LEAK_R and c.p < LEAK_P

    @property
    def predicted(self) -> bool:
        """The nuisances predict the label: their sigma below ``LEAK_SIGMA_RATIO`` of the
        spread."""
        f = self.fit
        return bool(np.isfinite(f.sigma) and f.sigma < LEAK_SIGMA_RATIO * f.spread)

    @property
    def leak(self) -> bool:
        """A significant ``|r| >= LEAK_R``, or a nuisance-only sigma below
        ``LEAK_SIGMA_RATIO`` of the spread."""
        return self.correlated or self.predicted

    @property
    def verdict(self) -> str:
        """One line, its trigger first: ``leak: |r| 0.99 with brightness (...); sigma ...``
        when the correlation decides, ``leak: sigma from nuisances ...`` when the fit does."""
        f, c = self.fit, self.strongest_r
        r = "" if c is None else f"|r| {abs(c.r):.2f} with {self.strongest}"
        if not np.isfinite(f.sigma):
            return f"not enough samples to fit ({f.n})" + (f"; max {r}" if r else "")
        numbers = f"sigma from nuisances {f.sigma:.3g} vs spread {f.spread:.3g}"
        if self.correlated and c is not None:
            return f"leak: {r} (>= {LEAK_R:g}, p {c.p:.2g}); {numbers} ({f.best})"
        if self.predicted:
            below = f"below {LEAK_SIGMA_RATIO:g} x spread, {f.best}"
            return f"leak: {numbers} ({below})" + (f"; max {r}" if r else "")
        return f"no leak found ({numbers}" + (f"; max {r})" if r else ")")


@dataclass(frozen=True)
class AuditReport:
    """The audit of a dataset: its columns, each nuisance's summary, each label's fit."""

    data: AuditData
    nuisances: list[NuisanceSummary]
    labels: dict[str, LabelAudit]

    def to_dict(self) -> dict[str, Any]:
        def corr(c: RankCorrelation | None) -> dict[str, Any] | None:
            return None if c is None else {"r": c.r, "p": c.p, "n": c.n}

        def number(v: float) -> float | None:
            return None if not math.isfinite(v) else float(v)

        return {
            "path": str(self.data.path),
            "split": self.data.split,
            "geometry": self.data.geometry,
            "n": self.data.n,
            "labels": list(self.labels),
            "nuisances": {
                s.name: {
                    "unit": s.unit,
                    "description": NUISANCES[s.name][1],
                    "min": s.minimum,
                    "median": s.median,
                    "max": s.maximum,
                    "spearman": {k: corr(c) for k, c in s.spearman.items()},
                }
                for s in self.nuisances
            },
            "fits": {
                k: {
                    "n": a.fit.n,
                    "spread": number(a.fit.spread),
                    "sigma": number(a.fit.sigma),
                    "best": a.fit.best,
                    "ridge_sigma": number(a.fit.ridge_sigma),
                    "ridge_penalty": number(a.fit.ridge_penalty),
                    "knn_sigma": number(a.fit.knn_sigma),
                    "knn_k": a.fit.knn_k,
                    "strongest": a.strongest,
                    "strongest_r": corr(a.strongest_r),
                    "leak": a.leak,
                    "verdict": a.verdict,
                }
                for k, a in self.labels.items()
            },
        }


def audit_columns(data: AuditData) -> AuditReport:
    """The audit of already read columns (pure computation)."""
    if data.n == 0:
        raise ShardError(f"{data.path}: no samples to audit")
    summaries = []
    for name in NUISANCES:
        x = data.nuisances[name]
        summaries.append(
            NuisanceSummary(
                name,
                float(x.min()),
                float(np.median(x)),
                float(x.max()),
                {k: rank_correlation(x, y) for k, y in data.labels.items()},
            )
        )
    X = np.stack([data.nuisances[k] for k in NUISANCES], axis=1)
    labels = {}
    for k, y in data.labels.items():
        strongest: tuple[str | None, RankCorrelation | None] = (None, None)
        for s in summaries:
            c = s.spearman[k]
            if c is not None and (strongest[1] is None or abs(c.r) > abs(strongest[1].r)):
                strongest = (s.name, c)
        labels[k] = LabelAudit(k, fit_nuisances(X, y), *strongest)
    return AuditReport(data, summaries, labels)


def audit_dataset(
    path: str | Path, split: str | None = None, progress: Progress | None = None
) -> AuditReport:
    """Read ``path`` (a dataset folder or one shard; ``split``: only that split) and audit it."""
    return audit_columns(read_audit_data(path, split, progress))

"""The geometric estimator on every sample of a shard split: ``calq-check eval``.

Issue [2/7], "On shards": networks and the estimator are compared on identical samples. A
sample's images are the crop ``(x0, y0, w, h)`` of the full-size rectified pair, resized to the
shard's ``output_size = (ow, oh)``, rectified with that sample's ``R1, R2, P1, P2`` (drift
geometry: the stored calibration's). Output pixel ``u`` covers full-size rectified
``x = x0 - 0.5 + (u + 0.5) w / ow`` (the pixel-area convention of ``cv2.resize``, as the
generator folds it), likewise in y. So the sample's rig (:func:`sample_rig`) is its ``P1, P2``
shifted by the crop origin and scaled by ``(sx, sy) = (ow / w, oh / h)``: a point's row offset
in full-size pixels is ``sy`` times smaller than in the sample's pixels, exactly. The estimator
runs on the sample's pixels as ``calq-check estimate`` does (the matches of
:func:`~calq_check.matching.match_rows_widening`: the rows prior, matched again in a wide band
when it may have cut the rig's offsets; no reference: a drifted synthetic rig has no static
field, so the measured row field is the drift's); its misalignment (the RMS of the measured row
field, :func:`calq_check.estimate.estimate`) is divided by ``sy`` to come out in full-size
rectified pixels like the label, and the tolerance is multiplied by ``sy`` before the
estimator judges.

Written to ``OUT`` (:func:`evaluate_shards`), as ``calq-train eval`` does:

- ``metrics.json``: the regression metrics of ``misalignment_px`` (n, mse, mae, bias, sigma,
  Spearman, per bin of a quarter of the label's threshold) over the samples the estimator could
  judge, at the top level and under ``labels``; ``tolerance_rule`` with the rule's metrics of
  the estimator's own verdicts (its 95 % interval against the tolerance) per label and overall
  (decided share, accuracy, precision, recall; positive = recalibrate); ``matches`` (median,
  p10, min, max, how many samples had too few, how many were matched in the wide band);
  ``samples``, ``not_estimated``,
  ``ms_per_sample``, ``method``, ``split``, ``scene``, ``shards``, ``input_size``.
- ``metrics.csv`` and ``scatter.png`` as ``calq-train eval`` writes them.
- ``predictions.csv``: the columns of :mod:`calq_train.predictions` (``index, frame_id,
  true_misalignment_px, pred_misalignment_px``, the sequence columns on the sequence split),
  then ``low_misalignment_px, high_misalignment_px`` (the 95 % interval), ``matches``,
  ``wide_band`` (1: matched in the wide band) and ``verdict``. A sample without an estimate
  has ``nan`` as prediction.

The geometry (:func:`sample_rig`) and the metrics (:func:`shard_metrics`) are pure; only
:func:`evaluate_shards` reads shards and writes files.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calq_check.estimate import DEFAULT_TOLERANCES, MIN_MATCHES, estimate
from calq_check.geometric import RowData, RowRig
from calq_check.matching import DEFAULT_MATCHER, MatchSettings, match_rows_widening
from calq_check.verdict import overall_verdicts, rule_metrics
from calq_common.atomic import atomic_write_text
from calq_common.errors import CalqError, ConfigError, ShardError
from calq_common.progress import Progress
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.crop import Crop
from calq_datagen.geometry.harm import DEFAULT_DISPARITIES_PX
from calq_datagen.geometry.transforms import Rectification
from calq_datagen.shards import ShardReader
from calq_datagen.shards.schema import SEQUENCE_DATASETS
from calq_datagen.shards.verify import verify_splits

F64 = NDArray[np.float64]
LABEL = "misalignment_px"
SCENES = {
    "test": "new",
    "seen": "seen",
    "train": "training samples of seen",
    "drift": "new, truly drifted",
    "sequence": "new, truly drifted",
}
BIN_WIDTH = 0.25  # of the label's threshold, as calq-train eval
RULE_SOURCE = "each sample's own 95 % interval (the estimator), not a network's sigma"


# -- geometry (pure) ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SampleGeometry:
    """The rig a shard sample's images were taken in.

    Attributes:
        rig: the sample's rectified rig in the sample's pixels (its ``P1, P2`` shifted by the
            crop origin and scaled to the output size).
        sx, sy: output pixels per full-size rectified pixel, across and along the rows
            (``ow / w``, ``oh / h``); a full-size row offset ``dy`` is ``sy dy`` in the sample.
    """

    rig: RowRig
    sx: float
    sy: float


def _q_matrix(P1: F64, P2: F64) -> F64:
    """The disparity-to-depth ``Q`` of rectified projections sharing ``f, cx, cy``."""
    f, cx, cy = float(P1[0, 0]), float(P1[0, 2]), float(P1[1, 2])
    tx = float(P2[0, 3]) / f
    return np.array(
        [[1.0, 0, 0, -cx], [0, 1.0, 0, -cy], [0, 0, 0, f], [0, 0, -1.0 / tx, 0]], np.float64
    )


def sample_rig(
    calib: StereoCalibration,
    rect: Rectification,
    crop: Crop,
    output_size: tuple[int, int],
) -> SampleGeometry:
    """The rig of a sample: ``rect`` (full size, the sample's ``R1, R2, P1, P2``) seen through
    ``crop = (x0, y0, w, h)`` (full-size rectified pixels) resized to ``output_size = (ow, oh)``.

    ``P' = A P`` with ``A`` the crop shift (``x - x0``), then :meth:`RowRig.scaled` by
    ``(ow / w, oh / h)`` (pixel centres kept): a point at full-size ``(x, y)`` lands at
    ``sx (x - x0 + 0.5) - 0.5``, ``sy (y - y0 + 0.5) - 0.5``, where ``crop_and_resize`` puts it.

    Raises:
        ValueError: an empty crop or output size.
    """
    x0, y0, w, h = (int(v) for v in crop)
    ow, oh = (int(v) for v in output_size)
    if min(w, h, ow, oh) <= 0:
        raise ValueError(f"crop {tuple(crop)} and output size {output_size}: expected positive")
    A = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    P1 = A @ np.asarray(rect.P1, np.float64)
    P2 = A @ np.asarray(rect.P2, np.float64)
    shifted = Rectification(rect.R1, rect.R2, P1, P2, _q_matrix(P1, P2), (w, h), rect.alpha)
    sx, sy = ow / w, oh / h
    return SampleGeometry(RowRig.of(calib, shifted).scaled(sx, sy), sx, sy)


# -- one sample ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShardEvalOptions:
    """How :func:`evaluate_shards` runs.

    Attributes:
        split: the split (``test``, ``seen``, ``train``, ``drift``, ``sequence``).
        matcher: ``lk`` or ``sift`` (:mod:`calq_check.matching`).
        band_px: the rows prior, pixels of the shard's images (:class:`MatchSettings`; the
            wide band of :func:`~calq_check.matching.match_rows_widening` is at least this).
        tolerances: ``misalignment_px`` (full-size px) and ``depth_error`` (fraction).
        limit: the first N samples of the split only (None: all).
        verify: check the shards against the manifest first.
    """

    split: str = "drift"
    matcher: str = DEFAULT_MATCHER
    band_px: float = MatchSettings().band_px
    tolerances: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TOLERANCES))
    limit: int | None = None
    verify: bool = True


@dataclass(frozen=True)
class SampleEstimate:
    """The estimator's reading of one sample: ``misalignment_px`` and its 95 % interval in
    full-size rectified pixels (NaN without an estimate), the verdict, the match count, the
    time it took (matching and estimate), milliseconds, and whether the matches come from the
    wide band (:func:`~calq_check.matching.match_rows_widening`)."""

    value: float
    low: float
    high: float
    verdict: str
    matches: int
    ms: float
    wide: bool = False


def estimate_sample(
    left: NDArray[np.uint8],
    right: NDArray[np.uint8],
    calib: StereoCalibration,
    geometry: SampleGeometry,
    options: ShardEvalOptions,
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX,
) -> SampleEstimate:
    """Match one sample's pair, estimate without a reference, and bring the misalignment back
    to full-size pixels (module docstring). ``disparities_px`` are full-size (the shard's)."""
    t0 = time.perf_counter()
    settings = MatchSettings(matcher=options.matcher, band_px=options.band_px)
    matches, wide = match_rows_widening(left, right, settings)
    rows = RowData.of(matches, geometry.rig)
    tol = {**DEFAULT_TOLERANCES, **options.tolerances}
    tol[LABEL] = tol[LABEL] * geometry.sy
    disp = tuple(float(d) * geometry.sx for d in disparities_px)
    est = estimate([rows], calib, geometry.rig, None, tol, disp)
    ms = 1000.0 * (time.perf_counter() - t0)
    label = est.labels.get(LABEL)
    if label is None:
        return SampleEstimate(math.nan, math.nan, math.nan, est.verdict, est.matches, ms, wide)
    s = geometry.sy
    value, low, high = label.value / s, label.low / s, label.high / s
    return SampleEstimate(value, low, high, est.verdict, est.matches, ms, wide)


# -- metrics (pure) -----------------------------------------------------------------------------


def shard_metrics(
    estimates: Sequence[SampleEstimate], truth: F64, tolerance: float, threshold: float
) -> dict[str, Any]:
    """``metrics.json``'s numbers (module docstring) of the estimates and the true
    ``misalignment_px`` (n,), full-size px; ``tolerance`` the verdicts were taken against,
    ``threshold`` the label's value at ``d_thr`` (its bins are a quarter of it)."""
    from calq_train.evaluate import regression_metrics

    pred = np.array([e.value for e in estimates], np.float64)
    truth = np.asarray(truth, np.float64)
    ok = np.isfinite(pred)
    reg = regression_metrics(pred[ok], truth[ok], BIN_WIDTH * threshold)
    verdicts = np.array([e.verdict for e in estimates], dtype=str)
    needed = truth > tolerance
    rule = rule_metrics(verdicts, needed)
    counts = np.array([e.matches for e in estimates], np.int64)
    stats = {"median": math.nan, "p10": math.nan, "min": 0, "max": 0}
    if counts.size:
        stats = {
            "median": float(np.median(counts)),
            "p10": float(np.percentile(counts, 10)),
            "min": int(counts.min()),
            "max": int(counts.max()),
        }
    return {
        **reg,
        "labels": {LABEL: reg},
        "tolerance_rule": {
            "sigma_source": RULE_SOURCE,
            "labels": {LABEL: {"tolerance": float(tolerance), "sigma": None, **rule}},
            "overall": rule_metrics(overall_verdicts(verdicts[:, None]), needed),
        },
        "samples": len(estimates),
        "not_estimated": int(np.sum(~ok)),
        "matches": {
            **stats,
            "too_few": int(np.sum(counts < MIN_MATCHES)),
            "needed": MIN_MATCHES,
            "wide_band": int(sum(e.wide for e in estimates)),
        },
        "ms_per_sample": float(np.mean([e.ms for e in estimates])) if estimates else math.nan,
    }


# -- I/O ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShardSplit:
    """What the estimator needs of a split, read once: per sample (split order, ``limit``
    applied) its shard and row in it, the true label, the crop, the frame id and (sequence
    split) the sequence columns; and the dataset's calibration, output size, disparities and
    label threshold."""

    rows: list[tuple[Path, int]]
    truth: F64
    crops: NDArray[np.int64]
    frame_id: NDArray[np.str_]
    sequences: dict[str, NDArray[np.int64]] | None
    calib: StereoCalibration
    output_size: tuple[int, int]
    disparities_px: tuple[float, ...]
    threshold: float


def _shard_columns(reader: ShardReader) -> tuple[F64, NDArray[np.int64], NDArray[np.str_]]:
    labels = reader.labels()
    if LABEL not in labels:
        raise ShardError(
            f"{reader.path}: no {LABEL} label (generate with labels: [wode, {LABEL}, ...])"
        )
    if not reader.rectification():
        raise ShardError(
            f"{reader.path}: no per-sample R1, R2, P1, P2 (schema version 1), regenerate it"
        )
    return labels[LABEL], labels["crop"].astype(np.int64), labels["frame"]


def read_split(root: str | Path, split: str, limit: int | None = None) -> ShardSplit:
    """The :class:`ShardSplit` of ``split`` in the dataset folder ``root``.

    Raises:
        ShardError: no dataset there, an unknown or empty split, a shard without the label or
            the per-sample rectification.
    """
    from calq_train.data import split_index

    index = split_index(root, split)
    rows, truth, crops, frames, seq = [], [], [], [], []
    for entry in index.shards:
        with ShardReader(entry.path) as reader:
            t, c, f = _shard_columns(reader)
            info = reader.info
            rows += [(entry.path, i) for i in range(len(t))]
            truth.append(t)
            crops.append(c)
            frames.append(f)
            seq.append(reader.sequence())
    n = len(rows) if limit is None else min(limit, len(rows))
    sequences = None
    if all(seq):
        sequences = {k: np.concatenate([s[k] for s in seq])[:n] for k in SEQUENCE_DATASETS}
    return ShardSplit(
        rows=rows[:n],
        truth=np.concatenate(truth)[:n].astype(np.float64),
        crops=np.concatenate(crops)[:n],
        frame_id=np.concatenate(frames)[:n],
        sequences=sequences,
        calib=info.calibration,
        output_size=info.output_size,
        disparities_px=info.disparities_px,
        threshold=float(info.label_thresholds.get(LABEL, 1.0)),
    )


def _estimates(
    data: ShardSplit, options: ShardEvalOptions, progress: Progress | None
) -> list[SampleEstimate]:
    """The estimator on every sample of ``data``, in order, one shard open at a time."""
    out: list[SampleEstimate] = []
    for path in dict.fromkeys(p for p, _ in data.rows):
        with ShardReader(path) as reader:
            rect_all = reader.rectification()
            for k, (p, i) in enumerate(data.rows):
                if p != path:
                    continue
                R1, R2, P1, P2 = (rect_all[name][i] for name in ("R1", "R2", "P1", "P2"))
                rect = Rectification(R1, R2, P1, P2, np.eye(4), data.calib.image_size, 0.0)
                geometry = sample_rig(data.calib, rect, Crop(*data.crops[k]), data.output_size)
                left, right = reader.pair(i)
                out.append(
                    estimate_sample(left, right, data.calib, geometry, options, data.disparities_px)
                )
                if progress is not None:
                    progress(1)
    return out


def write_estimates(
    path: str | Path, data: ShardSplit, estimates: Sequence[SampleEstimate]
) -> None:
    """``predictions.csv`` (module docstring) atomically."""
    names = ["index", "frame_id", f"true_{LABEL}", f"pred_{LABEL}"]
    if data.sequences is not None:
        names += list(SEQUENCE_DATASETS)
    names += [f"low_{LABEL}", f"high_{LABEL}", "matches", "wide_band", "verdict"]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(names)
    for i, e in enumerate(estimates):
        row: list[object] = [i, data.frame_id[i], float(data.truth[i]), e.value]
        if data.sequences is not None:
            row += [int(data.sequences[k][i]) for k in SEQUENCE_DATASETS]
        writer.writerow([*row, e.low, e.high, e.matches, int(e.wide), e.verdict])
    atomic_write_text(path, buf.getvalue(), fsync=False)


def evaluate_shards(
    shards: str | Path,
    out: str | Path,
    options: ShardEvalOptions = ShardEvalOptions(),
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run the estimator on every sample of ``options.split`` of the dataset ``shards`` and
    write ``out/metrics.json``, ``metrics.csv``, ``predictions.csv`` and ``scatter.png``
    (module docstring); ``progress`` gets 1 per sample. Returns the metrics.

    Raises:
        ShardError: no dataset, an unknown or empty split, shards without what is needed.
        ConfigError: a tolerance or limit that is not a positive number.
    """
    from calq_train.evaluate import ScatterPanel, plot_scatter, write_csv, write_json

    tolerance = float({**DEFAULT_TOLERANCES, **options.tolerances}[LABEL])
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise ConfigError(f"--max-misalignment-px: expected a positive number, got {tolerance}")
    if options.limit is not None and options.limit < 1:
        raise ConfigError(f"--max-samples: expected a positive integer, got {options.limit}")
    data = read_split(shards, options.split, options.limit)
    if options.verify:
        verify_splits(shards, (options.split,))
    estimates = _estimates(data, options, progress)
    metrics = shard_metrics(estimates, data.truth, tolerance, data.threshold)
    metrics.update(
        method=f"geometric ({options.matcher}, rows prior {options.band_px:g} px, no reference)",
        split=options.split,
        scene=SCENES.get(options.split, options.split),
        shards=str(shards),
        input_size=list(data.output_size),
    )
    out_dir = Path(out)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CalqError(f"{out_dir}: cannot create the output folder ({exc.strerror})") from None
    write_json(out_dir / "metrics.json", metrics)
    write_csv(out_dir / "metrics.csv", metrics["labels"])
    write_estimates(out_dir / "predictions.csv", data, estimates)
    ok = np.isfinite([e.value for e in estimates])
    pred = np.array([e.value for e in estimates])[ok]
    title = (
        f"geometric estimator on {metrics['scene']} scenes ({options.split}): {LABEL}: "
        f"σ = {metrics['sigma']:.3g}, ρ = {metrics['spearman']:.3f}"
    )
    plot_scatter(
        [ScatterPanel(LABEL, pred, data.truth[ok], metrics["sigma"])],
        out_dir / "scatter.png",
        title,
    )
    return metrics

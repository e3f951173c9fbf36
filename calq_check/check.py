"""The on-board use: is this rig's stored calibration still good enough?

A raw (unrectified) pair is rectified with the rig's stored calibration by
:func:`calq_datagen.geometry.rectify.rectify_pair` -- the very function the generator used --
with the
output size, alpha and method the training shards were made with (kept in the checkpoint),
then brought to the network input exactly as training samples were
(:func:`calq_train.data.to_network_input`). CalQNet predicts its labels (WODE, vertical
misalignment in pixels, depth error) and :mod:`calq_check.verdict` judges each against the
user's tolerance ("tolerance" rule: recalibrate / valid / uncertain), or WODE alone by the
paper's rule ("paper": valid within 2 sigma of zero).

Over many pairs (``check --pairs``, ``monitor``: :mod:`calq_check.monitor`) the verdict is
taken on the running median prediction per label, which one odd frame cannot swing, with the
sigma of a median of n frames (:mod:`calq_check.aggregate`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calq_check.aggregate import DEFAULT_RULE, FrameSigmas, Rule, parse_sigma_frames, to_decide
from calq_check.frames import LiveFrame, check_pair_size
from calq_check.result import (
    CheckResult,
    Companion,
    FramePredictor,
    check_rule,
    ignored_tolerances,
    judge,
)
from calq_common.errors import CheckpointError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.rectify import RectificationSpec
from calq_train.archs.base import PixelModel
from calq_train.checkpoint import (
    labels_of,
    load_checkpoint,
    model_from_checkpoint,
    per_label,
    thresholds_of,
    tolerances_of,
)
from calq_train.data import to_network_input
from calq_train.distributed import resolve_device


def _positive_or_none(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


@dataclass(frozen=True)
class Predictor:
    """A loaded checkpoint ready for live pairs (a :class:`calq_check.result.FramePredictor`).

    Attributes:
        model: the network in eval mode on ``device``.
        sigmas: the decision sigma per label (test split, new scenes), label units.
        calibration: the rig calibration the training shards were made with.
        rectification: how the shards' samples were rectified: output size ``(w, h)`` of
            their images, alpha and method.
        shard_channels: channels of the shard images (1: the generator stored grayscale).
        delta_thr: the WODE normalisation of the training shards (``delta`` at every DoF's
            ``d_thr``), so that a prediction converts to another ``d_thr``; None when the
            checkpoint does not store it.
        labels, thresholds: the predicted labels in output order, and what each output is
            multiplied by to give label units.
        tolerances: the checkpoint's default tolerance per label, label units.
        sigma_frames: the sigma of the median of k frames per label, ``{label: {k: sigma}}``,
            measured on a sequence split (empty when the checkpoint stores none).
        crop: a drift-geometry dataset's fixed crop ``(x, y, w, h)`` (every live frame is cut
            with it, as the training samples were); None: each pair's own validity crop.
    """

    model: PixelModel
    sigmas: dict[str, float]
    calibration: StereoCalibration
    rectification: RectificationSpec
    shard_channels: int
    device: torch.device
    checkpoint: Path
    delta_thr: float | None = None
    labels: tuple[str, ...] = ("wode",)
    thresholds: tuple[float, ...] = (1.0,)
    tolerances: dict[str, float] = field(default_factory=dict)
    crop: tuple[int, int, int, int] | None = None
    source_kind: str | None = None
    sigma_frames: dict[str, dict[int, float]] = field(default_factory=dict)

    @property
    def frame_sigmas(self) -> FrameSigmas:
        """The sigma of a median of n frames (:class:`calq_check.aggregate.FrameSigmas`)."""
        return FrameSigmas(self.sigmas, self.sigma_frames)

    @property
    def description(self) -> str:
        """``CalQNet <checkpoint> (arch <arch>)``."""
        return f"CalQNet {self.checkpoint} (arch {self.model.spec.arch})"

    @property
    def sigma(self) -> float:
        """WODE's decision sigma (the paper's rule, and the odometry trials)."""
        if "wode" not in self.sigmas:
            raise CheckpointError(f"{self.checkpoint}: the network does not predict wode")
        return self.sigmas["wode"]

    @classmethod
    def load(cls, checkpoint: str | Path, device: str = "cpu") -> Predictor:
        """Load ``checkpoint``; CheckpointError when it lacks what ``check`` needs."""
        path = Path(checkpoint)
        ckpt = load_checkpoint(path)
        model = model_from_checkpoint(ckpt, path)
        data = ckpt["data"]
        labels = labels_of(ckpt)
        sigmas = per_label(ckpt.get("sigma"), labels) or {}
        if not all(_positive_or_none(sigmas.get(k)) for k in labels):
            raise CheckpointError(f"{path}: no decision sigma stored; run calq-train eval first")
        try:
            calib = StereoCalibration.from_json(data["calibration"], source=f"{path} [data]")
            w, h = (int(v) for v in data["output_size"])
            spec = RectificationSpec((w, h), float(data["alpha"]), str(data["method"]))
            shard_channels = int(data["image_shape"][2])
            c = data.get("crop")
            crop = None if c is None else (int(c[0]), int(c[1]), int(c[2]), int(c[3]))
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(
                f"{path}: checkpoint lacks the rectification settings ({exc})"
            ) from None
        dev = resolve_device(device)
        return cls(
            model=model.to(dev),
            sigmas={k: sigmas[k] for k in labels},
            calibration=calib,
            rectification=spec,
            shard_channels=shard_channels,
            device=dev,
            checkpoint=path,
            delta_thr=_positive_or_none(data.get("delta_thr")),
            labels=labels,
            thresholds=tuple(thresholds_of(ckpt).values()),
            tolerances=tolerances_of(ckpt),
            crop=crop,
            source_kind=data.get("source_kind"),
            sigma_frames=parse_sigma_frames(ckpt.get("sigma_frames"), labels),
        )

    def resolve_calibration(self, calib: StereoCalibration | None) -> StereoCalibration:
        """``calib`` (the rig's stored calibration) checked against the trained rig, or the
        checkpoint's own calibration when ``None``."""
        if calib is None:
            return self.calibration
        if calib.image_size != self.calibration.image_size:
            (w, h), (tw, th) = calib.image_size, self.calibration.image_size
            raise CheckpointError(
                f"{self.checkpoint}: the network was trained for a rig with {tw}x{th} images, "
                f"the calibration {calib.source or ''} is for {w}x{h}".replace("  ", " ")
            )
        return calib

    def prepare(
        self, left: np.ndarray, right: np.ndarray, calib: StereoCalibration
    ) -> tuple[np.ndarray, np.ndarray]:
        """Raw pair (H, W[, C]) uint8 -> network input pair (h, w, C) uint8."""
        from calq_datagen.geometry.crop import Crop
        from calq_datagen.geometry.rectify import plan_rectification, rectify_pair

        spec = self.rectification
        if self.crop is None:
            rect = rectify_pair(left, right, calib, spec)
        else:  # drift geometry: the dataset's fixed crop, as the generator cut the samples
            rect = plan_rectification(calib, spec, crop=Crop(*self.crop)).apply(left, right)
        c = self.model.spec.in_channels
        return (
            to_network_input(rect.left, self.model.spec.input_size, c),
            to_network_input(rect.right, self.model.spec.input_size, c),
        )

    @torch.no_grad()
    def predict_labels(
        self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]
    ) -> np.ndarray:
        """Every label of prepared pairs (each (h, w, C) uint8), (n, L) float64 in label
        units (columns in the order of :attr:`labels`)."""
        out = []
        for s in range(0, len(lefts), 16):
            batch = [
                torch.from_numpy(np.stack(x[s : s + 16])).to(self.device).permute(0, 3, 1, 2)
                for x in (lefts, rights)
            ]
            p = self.model(batch[0].float(), batch[1].float()).cpu().numpy()
            out.append(p.reshape(len(p), -1).astype(np.float64))
        if not out:
            return np.zeros((0, len(self.labels)))
        return np.concatenate(out) * np.asarray(self.thresholds)

    def predict_frame(
        self, left: np.ndarray, right: np.ndarray, calib: StereoCalibration
    ) -> tuple[np.ndarray, np.ndarray]:
        """A raw pair (H, W[, C]) uint8 rectified with ``calib`` -> (its labels (L,) in label
        units, the prepared left image (h, w, C) uint8 the network saw)."""
        x_l, x_r = self.prepare(left, right, calib)
        return self.predict_labels([x_l], [x_r])[0], x_l

    def warnings(self, used: Sequence[StereoCalibration]) -> tuple[str, ...]:
        """:func:`check_warnings` for the calibrations ``used``."""
        return check_warnings(self, used)

    def predict(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> np.ndarray:
        """WODE of prepared pairs (each (h, w, C) uint8), (n,) float64."""
        if "wode" not in self.labels:
            raise CheckpointError(f"{self.checkpoint}: the network does not predict wode")
        return self.predict_labels(lefts, rights)[:, self.labels.index("wode")]


def _same_rig(a: StereoCalibration, b: StereoCalibration) -> bool:
    """Whether two calibrations describe the same rig (intrinsics, distortion, extrinsics,
    image size) to within float round trips."""
    if a.image_size != b.image_size:
        return False
    for x, y in (
        (a.K_left, b.K_left),
        (a.K_right, b.K_right),
        (a.D_left, b.D_left),
        (a.D_right, b.D_right),
        (a.R_right_left, b.R_right_left),
        (a.T_right_left, b.T_right_left),
    ):
        u, v = np.ravel(np.asarray(x, float)), np.ravel(np.asarray(y, float))
        n = max(u.size, v.size)
        u, v = np.pad(u, (0, n - u.size)), np.pad(v, (0, n - v.size))
        if not np.allclose(u, v, rtol=1e-9, atol=1e-12):
            return False
    return True


def check_warnings(p: Predictor, used: Sequence[StereoCalibration]) -> tuple[str, ...]:
    """One line each: the checkpoint was trained on another rig calibration than one of
    ``used``, or on synthetic data only."""
    out = []
    if any(not _same_rig(c, p.calibration) for c in used):
        trained = p.calibration.source or "the stored one"
        out.append(
            f"{p.checkpoint} was trained on another calibration ({trained}) than the one "
            "given: its sigma was not measured for this rig"
        )
    if p.source_kind == "synthetic":
        out.append(
            f"{p.checkpoint} was trained on synthetic data only: its sigma was measured on "
            "synthetic scenes, not on this camera's images"
        )
    return tuple(out)


def loaded(checkpoint: str | Path | FramePredictor, device: str = "cpu") -> FramePredictor:
    """``checkpoint`` itself when it is a predictor, else the CalQNet checkpoint loaded."""
    if isinstance(checkpoint, str | Path):
        return Predictor.load(checkpoint, device)
    return checkpoint


def check_pair(
    checkpoint: str | Path | FramePredictor,
    left: str | Path,
    right: str | Path,
    calib: StereoCalibration | None = None,
    device: str = "cpu",
    rule: Rule = DEFAULT_RULE,
    companion: Companion | None = None,
) -> CheckResult:
    """Verdict on one raw pair (files) rectified with ``calib`` (default: the trained rig's).
    ``checkpoint``: a CalQNet checkpoint, or any :class:`~calq_check.result.FramePredictor`;
    ``companion``: given the pair too."""
    p = loaded(checkpoint, device)
    check_rule(p, rule)
    cal = p.resolve_calibration(calib)
    img_l, img_r = read_image(left), read_image(right)
    check_pair_size(Path(left), Path(right), img_l, img_r, cal)
    values, _ = p.predict_frame(img_l, img_r, cal)
    if companion is not None:
        companion.observe(LiveFrame(Path(left).name, img_l, img_r, cal), True)
    also = companion.labels if companion is not None else ()
    judgements, overall = judge(p, values[None, :], rule)
    return CheckResult(
        frames=((Path(left).name, tuple(float(x) for x in values)),),
        labels=p.labels,
        judgements=judgements,
        verdict=overall,
        rule=rule.name,
        calibration=cal.source,
        warnings=p.warnings([cal]) + ignored_tolerances(p.labels, rule, also),
        method=p.description,
        calibration_from="given" if calib is not None else "trained",
        to_decide=to_decide(judgements, p.frame_sigmas),
    )

"""The on-board use: is this rig's stored calibration still good enough?

A raw (unrectified) pair is rectified with the rig's stored calibration by
:func:`calq_datagen.geometry.rectify.rectify_pair` -- the very function the generator used --
with the
output size, alpha and method the training shards were made with (kept in the checkpoint),
then brought to the network input exactly as training samples were
(:func:`calq_train.data.to_network_input`). CalQNet predicts WODE and the method's rule gives
the verdict: "valid" when the prediction is below ``2 sigma``, "recalibrate" otherwise.

Over a folder of pairs (``left/`` and ``right/`` with matching file names, or a sequence source)
the verdict is taken on the median prediction, which one odd frame cannot swing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from calq_common.errors import CheckpointError, ImageError, SourceError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration
from calq_train.checkpoint import load_checkpoint, model_from_checkpoint
from calq_train.data import to_network_input
from calq_train.distributed import resolve_device
from calq_train.evaluate import verdict
from calq_train.model import CalQNet

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")


def _positive_or_none(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


@dataclass(frozen=True)
class Predictor:
    """A loaded checkpoint ready for live pairs.

    Attributes:
        model: CalQNet in eval mode on ``device``.
        sigma: the decision sigma (test split, new scenes), WODE units.
        calibration: the rig calibration the training shards were made with.
        output_size: ``(w, h)`` of the shards' rectified images, pixels.
        alpha, method: the rectification settings of the shards.
        shard_channels: channels of the shard images (1: the generator stored grayscale).
        delta_thr: the WODE normalisation of the training shards (``delta`` at every DoF's
            ``d_thr``), so that a prediction converts to another ``d_thr``; None when the
            checkpoint does not store it.
    """

    model: CalQNet
    sigma: float
    calibration: StereoCalibration
    output_size: tuple[int, int]
    alpha: float
    method: str
    shard_channels: int
    device: torch.device
    checkpoint: Path
    delta_thr: float | None = None
    source_kind: str | None = None

    @property
    def threshold(self) -> float:
        return 2.0 * self.sigma

    @classmethod
    def load(cls, checkpoint: str | Path, device: str = "cpu") -> Predictor:
        """Load ``checkpoint``; CheckpointError when it lacks what ``check`` needs."""
        path = Path(checkpoint)
        ckpt = load_checkpoint(path)
        model = model_from_checkpoint(ckpt, path)
        data = ckpt["data"]
        sigma = ckpt.get("sigma")
        if sigma is None or not math.isfinite(float(sigma)) or float(sigma) <= 0:
            raise CheckpointError(f"{path}: no decision sigma stored; run calq-train eval first")
        try:
            calib = StereoCalibration.from_json(data["calibration"], source=f"{path} [data]")
            w, h = (int(v) for v in data["output_size"])
            shard_channels = int(data["image_shape"][2])
            alpha, method = float(data["alpha"]), str(data["method"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(
                f"{path}: checkpoint lacks the rectification settings ({exc})"
            ) from None
        dev = resolve_device(device)
        return cls(
            model=model.to(dev),
            sigma=float(sigma),
            calibration=calib,
            output_size=(w, h),
            alpha=alpha,
            method=method,
            shard_channels=shard_channels,
            device=dev,
            checkpoint=path,
            delta_thr=_positive_or_none(data.get("delta_thr")),
            source_kind=data.get("source_kind"),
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
        from calq_datagen.geometry.rectify import RectificationSpec, rectify_pair

        spec = RectificationSpec(self.output_size, self.alpha, self.method)
        rect = rectify_pair(left, right, calib, spec)
        c = self.model.spec.in_channels
        return (
            to_network_input(rect.left, self.model.spec.input_size, c),
            to_network_input(rect.right, self.model.spec.input_size, c),
        )

    @torch.no_grad()
    def predict(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray]) -> np.ndarray:
        """WODE of prepared pairs (each (h, w, C) uint8), (n,) float64."""
        out = []
        for s in range(0, len(lefts), 16):
            batch = [
                torch.from_numpy(np.stack(x[s : s + 16])).to(self.device).permute(0, 3, 1, 2)
                for x in (lefts, rights)
            ]
            out.append(self.model(batch[0].float(), batch[1].float()).cpu().numpy())
        return np.concatenate(out).astype(np.float64) if out else np.zeros(0)


@dataclass(frozen=True)
class CheckResult:
    """Per-frame predictions (name, WODE), their median, and the verdict on the median."""

    frames: tuple[tuple[str, float], ...]
    sigma: float
    threshold: float
    median: float
    verdict: str
    calibration: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": [
                {"frame": n, "wode": w, "verdict": verdict(w, self.sigma)} for n, w in self.frames
            ],
            "median_wode": self.median,
            "sigma": self.sigma,
            "threshold": self.threshold,
            "verdict": self.verdict,
            "calibration": self.calibration,
            "warnings": list(self.warnings),
            **self.extra,
        }


def _check_pair_size(path_l: Path, path_r: Path, left, right, calib: StereoCalibration) -> None:
    for p, img in ((path_l, left), (path_r, right)):
        h, w = img.shape[:2]
        if (w, h) != calib.image_size:
            W, H = calib.image_size
            raise ImageError(f"{p}: image is {w}x{h}, the calibration expects {W}x{H}")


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


def _result(
    p: Predictor, names: list[str], wode: np.ndarray, used: Sequence[StereoCalibration]
) -> CheckResult:
    median = float(np.median(wode))
    return CheckResult(
        frames=tuple(zip(names, (float(v) for v in wode), strict=True)),
        sigma=p.sigma,
        threshold=p.threshold,
        median=median,
        verdict=verdict(median, p.sigma),
        calibration=used[-1].source,
        warnings=check_warnings(p, used),
    )


def check_pair(
    checkpoint: str | Path,
    left: str | Path,
    right: str | Path,
    calib: StereoCalibration | None = None,
    device: str = "cpu",
) -> CheckResult:
    """Verdict on one raw pair (files) rectified with ``calib`` (default: the trained rig's)."""
    p = Predictor.load(checkpoint, device)
    cal = p.resolve_calibration(calib)
    img_l, img_r = read_image(left), read_image(right)
    _check_pair_size(Path(left), Path(right), img_l, img_r, cal)
    x_l, x_r = p.prepare(img_l, img_r, cal)
    wode = p.predict([x_l], [x_r])
    return _result(p, [Path(left).name], wode, [cal])


def folder_pairs(root: str | Path) -> list[tuple[str, Path, Path]]:
    """``(name, left, right)`` of ``root/left/<name>`` and ``root/right/<name>`` images.

    SourceError when a folder is missing, empty, or a left image has no right partner.
    """
    root = Path(root)
    left_dir, right_dir = root / "left", root / "right"
    for d in (left_dir, right_dir):
        if not d.is_dir():
            raise SourceError(
                f"{root}: expected folders left/ and right/ with the pairs ({d.name}/ missing)"
            )
    lefts = sorted(f for f in left_dir.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES)
    if not lefts:
        raise SourceError(f"{left_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    pairs = []
    for f in lefts:
        partner = right_dir / f.name
        if not partner.is_file():
            raise SourceError(f"{f}: no right image {partner}")
        pairs.append((f.stem, f, partner))
    return pairs


def check_pairs(
    checkpoint: str | Path,
    root: str | Path,
    calib: StereoCalibration | None = None,
    source: str | None = None,
    device: str = "cpu",
    limit: int | None = None,
) -> CheckResult:
    """Verdict on the median WODE over many raw pairs.

    ``root`` is a folder with ``left/`` and ``right/`` (``source`` None), or the root of a
    sequence of kind ``source`` (``kitti``, ``euroc``, ``folder``, ``synthetic``: see
    :func:`calq_datagen.sources.open_source`), whose frames carry their own calibration unless
    ``calib`` is given. ``limit`` keeps the first frames only.
    """
    p = Predictor.load(checkpoint, device)
    names: list[str] = []
    lefts: list[np.ndarray] = []
    rights: list[np.ndarray] = []
    used = [p.resolve_calibration(calib)]
    if source is None:
        items = folder_pairs(root)[:limit]
        for name, fl, fr in items:
            img_l, img_r = read_image(fl), read_image(fr)
            _check_pair_size(fl, fr, img_l, img_r, used[0])
            x_l, x_r = p.prepare(img_l, img_r, used[0])
            names.append(name)
            lefts.append(x_l)
            rights.append(x_r)
    else:
        from calq_datagen.sources import open_source

        frames = open_source(source, Path(root)).frames()[:limit]
        if not frames:
            raise SourceError(f"{root}: source {source!r} has no frames")
        for frame in frames:
            cal = p.resolve_calibration(calib if calib is not None else frame.calibration)
            img_l, img_r = frame.load()
            _check_pair_size(frame.left_path, frame.right_path, img_l, img_r, cal)
            x_l, x_r = p.prepare(img_l, img_r, cal)
            names.append(frame.frame_id)
            lefts.append(x_l)
            rights.append(x_r)
            used.append(cal)
        used = used[1:]
    wode = p.predict(lefts, rights)
    return _result(p, names, wode, used)

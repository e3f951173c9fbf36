"""What a dataset's shards say of the recipe that made them, decoded once: :class:`DatasetInfo`.

The generator (:mod:`calq_datagen.run`) builds one :class:`DatasetInfo` per run and writes it as
every shard's root attributes (:meth:`DatasetInfo.to_attrs`); every reader (training,
``check``, the statistics) takes it back from a shard (:meth:`ShardReader.info
<calq_datagen.shards.reader.ShardReader.info>`) instead of decoding attributes itself. The
attribute table is in :mod:`calq_datagen.shards`; this module holds the only decoding of it:
:func:`decode_attrs` (JSON text, arrays, the defaults of older shards) and
:meth:`DatasetInfo.from_attrs` (types, the rectification spec from the pipeline).

Attributes are written as they always were, so that the shards of an unchanged recipe stay
byte-identical: ``labels`` as JSON text with the default separators, ``label_thresholds`` as
compact JSON, ``sampling`` and ``label_high`` only for a balanced dataset, ``drift_crop`` only
for a drift one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from calq_common.errors import CalibrationError, ShardError
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.shards.schema import DEFAULT_DISPARITIES_PX, JSON_ATTRS, LABEL_NAMES


def decode_value(value: Any) -> Any:
    """One HDF5 attribute value as Python: text, a list, a number."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def decode_attrs(raw: Mapping[str, Any], present: Callable[[str], bool]) -> dict[str, Any]:
    """A shard's root attributes as Python values (``raw``: HDF5's, by name).

    Arrays become lists, scalars Python; ``labels`` (list) and ``label_thresholds`` (dict) are
    decoded from JSON, the other JSON strings (``pipeline``, ``calibration``) stay ``str``.
    Defaults where a shard lacks them (version 1): ``geometry`` ``"paper"``, ``labels`` the label
    datasets ``present`` says the shard holds (``wode`` first), ``label_thresholds``
    ``{"wode": 1.0}``; and ``sampling`` ``"uniform"`` (written only by balanced datasets).
    """
    attrs = {k: decode_value(raw[k]) for k in sorted(raw)}
    for key in JSON_ATTRS:
        if isinstance(attrs.get(key), str):
            attrs[key] = json.loads(attrs[key])
    attrs.setdefault("geometry", "paper")
    attrs.setdefault("labels", [k for k in LABEL_NAMES if k == "wode" or present(k)])
    attrs.setdefault("label_thresholds", {"wode": 1.0})
    attrs.setdefault("sampling", "uniform")
    return attrs


def _thresholds(value: Any, where: str | Path) -> dict[str, float]:
    """``label_thresholds`` as ``{label: float}`` (JSON text or a mapping); ``wode`` 1.0 when
    absent (WODE is ``delta / delta_thr``)."""
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except ValueError:
            raise ShardError(f"{where}: label_thresholds is not valid JSON") from None
    if value is None:
        value = {}
    if not isinstance(value, Mapping):
        raise ShardError(f"{where}: label_thresholds must map labels to numbers, got {value!r}")
    out: dict[str, float] = {"wode": 1.0}
    for k, v in value.items():
        try:
            out[str(k)] = float(v)
        except (TypeError, ValueError):
            out[str(k)] = math.nan
    return out


def _labels(value: Any) -> tuple[str, ...]:
    """``labels`` (JSON text, a list, or one name) as a tuple; absent: ``("wode",)``."""
    if isinstance(value, str):
        value = json.loads(value) if value.strip().startswith("[") else [value]
    return tuple(str(v) for v in (value or ("wode",)))


@dataclass(frozen=True)
class DatasetInfo:
    """The recipe a dataset's samples were made with, as its shards record it.

    Attributes:
        calibration_json: the rig's true calibration as JSON (:attr:`calibration` parses it;
            the samples' labels are relative to it).
        d_thr: the 6 thresholds ``(x, y, z, alpha, beta, gamma)``, metres and radians.
        delta_thr: WODE's normaliser, ``delta`` at ``d = d_thr``.
        range_factor: ``f`` of the disturbance box ``+-f d_thr``.
        seed: the disturbance seed.
        rectification: output size ``(w, h)`` of the stored images, alpha and method.
        pipeline: the resolved pipeline config, canonical JSON (it identifies the dataset).
        image_shape: ``(H, W, C)`` of the stored images (not an attribute: the datasets').
        geometry: ``"paper"`` or ``"drift"``.
        labels: the label datasets, ``wode`` first (the exact harm labels after the asked ones).
        label_thresholds: ``{label: value at d = +d_thr in every DoF}``; ``wode`` 1.0.
        disparities_px: the harm labels' disparities, full-size rectified pixels.
        crop: a drift dataset's fixed crop ``(x, y, w, h)``; ``None`` in paper geometry.
        sampling: ``"uniform"`` or ``"balanced"``.
        label_high: a balanced dataset's ``L_hi`` (the primary label's flat range's top).
        source: where the info was read (a shard's path; messages name it).
    """

    calibration_json: str
    d_thr: tuple[float, ...]
    delta_thr: float
    range_factor: float
    seed: int
    rectification: RectificationSpec
    pipeline: str
    image_shape: tuple[int, int, int]
    geometry: str = "paper"
    labels: tuple[str, ...] = ("wode",)
    label_thresholds: Mapping[str, float] = field(default_factory=lambda: {"wode": 1.0})
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX
    crop: tuple[int, int, int, int] | None = None
    sampling: str = "uniform"
    label_high: float | None = None
    source: str = field(default="", compare=False)

    @cached_property
    def calibration(self) -> StereoCalibration:
        """The rig's true calibration; ShardError when the stored JSON is not one."""
        try:
            return StereoCalibration.from_json(self.calibration_json, source=self.source)
        except CalibrationError as exc:
            raise ShardError(f"{self.source}: unusable calibration attribute ({exc})") from None

    @property
    def output_size(self) -> tuple[int, int]:
        """``(w, h)`` of the stored images."""
        return self.rectification.size_for(self.calibration)

    @property
    def primary(self) -> str:
        """``labels[0]``, the label ``sampling: balanced`` balances."""
        return self.labels[0]

    @property
    def config(self) -> dict[str, Any]:
        """The resolved pipeline config (``{}`` when the attribute is not JSON)."""
        try:
            value = json.loads(self.pipeline)
        except (TypeError, ValueError):
            return {}
        return value if isinstance(value, dict) else {}

    @property
    def pipeline_name(self) -> str | None:
        return self.config.get("name")

    @property
    def source_kind(self) -> str | None:
        """The kind of the source the frames came from (``kitti``, ``synthetic`` ...)."""
        return (self.config.get("source") or {}).get("kind")

    def thresholds_of(self, labels: Sequence[str], where: str | Path = "") -> dict[str, float]:
        """``{label: value at d = d_thr}`` of ``labels`` (a network's targets are divided by
        them); :class:`ShardError` naming ``where`` and the label when one has no positive
        value."""
        out = {}
        for label in labels:
            v = self.label_thresholds.get(label, math.nan)
            if not (math.isfinite(v) and v > 0):
                got = self.label_thresholds.get(label)
                raise ShardError(
                    f"{where}: label_thresholds has no positive value for {label!r} (got {got!r})"
                )
            out[label] = float(v)
        return out

    def to_attrs(self) -> dict[str, Any]:
        """The root attributes of the dataset's shards, less ``split`` (the writer adds
        ``schema_version`` and ``calq_version``)."""
        w, h = self.output_size
        attrs: dict[str, Any] = {
            "calibration": self.calibration_json,
            "d_thr": list(self.d_thr),
            "delta_thr": self.delta_thr,
            "range_factor": self.range_factor,
            "seed": self.seed,
            "output_size": [int(w), int(h)],
            "pipeline": self.pipeline,
            "geometry": self.geometry,
            "labels": json.dumps(list(self.labels)),
            "label_thresholds": dict(self.label_thresholds),
            "disparities_px": list(self.disparities_px),
        }
        if self.crop is not None:
            attrs["drift_crop"] = [int(v) for v in self.crop]
        if self.sampling != "uniform":
            attrs["sampling"] = self.sampling
            attrs["label_high"] = self.label_high
        return attrs

    @classmethod
    def from_attrs(
        cls,
        attrs: Mapping[str, Any],
        image_shape: tuple[int, int, int],
        where: str | Path = "",
    ) -> DatasetInfo:
        """The info of a shard's root attributes (as :func:`decode_attrs` gives them; raw JSON
        text is accepted too); :class:`ShardError` naming ``where`` when one is unusable."""
        try:
            config = json.loads(attrs.get("pipeline") or "{}")
            config = config if isinstance(config, dict) else {}
            H, W, C = (int(v) for v in image_shape)
            size = tuple(int(v) for v in attrs.get("output_size") or (W, H))
            spec = RectificationSpec(
                size,  # type: ignore[arg-type]
                float(config.get("alpha", 0.0)),
                str(config.get("method", "fast")),
            )
            crop = attrs.get("drift_crop")
            high = attrs.get("label_high")
            return cls(
                calibration_json=str(attrs["calibration"]),
                d_thr=tuple(float(v) for v in attrs.get("d_thr", ())),
                delta_thr=float(attrs["delta_thr"]),
                range_factor=float(attrs.get("range_factor", 1.5)),
                seed=int(attrs.get("seed", 0)),
                rectification=spec,
                pipeline=str(attrs.get("pipeline", "")),
                image_shape=(H, W, C),
                geometry=str(attrs.get("geometry", "paper")),
                labels=_labels(attrs.get("labels")),
                label_thresholds=_thresholds(attrs.get("label_thresholds"), where),
                disparities_px=tuple(
                    float(v) for v in attrs.get("disparities_px", DEFAULT_DISPARITIES_PX)
                ),
                crop=None if crop is None else tuple(int(v) for v in crop),  # type: ignore[arg-type]
                sampling=str(attrs.get("sampling", "uniform")),
                label_high=None if high is None else float(high),
                source=str(where),
            )
        except ShardError:
            raise
        except (CalibrationError, KeyError, TypeError, ValueError) as exc:
            raise ShardError(f"{where}: unusable shard attributes ({exc})") from None

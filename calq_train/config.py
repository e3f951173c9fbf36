"""The training config: :class:`TrainConfig` (everything that determines a run), its
validation with one-line errors naming the key, and its YAML loading.

Method section 7 sets the defaults: Adam (lr 1e-4), the learning rate halved every 20 epochs,
dropout 0.5, photometric augmentation only (a geometric one would change the label).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from calq_common.errors import ConfigError
from calq_datagen.shards.schema import TRAINABLE_LABELS
from calq_train.archs import ARCHS
from calq_train.archs.base import feature_map_size

# Options that may change when a run is resumed; anything else must match the stored config.
RESUMABLE_OVERRIDES = ("epochs", "workers", "device", "threads")
# The user's tolerance per label when neither the config nor the command line gives one:
# WODE 1 (every DoF at its d_thr), 1 px of vertical misalignment (where stereo matching
# starts to fail), 2 % depth error.
DEFAULT_TOLERANCES: dict[str, float] = {"wode": 1.0, "misalignment_px": 1.0, "depth_error": 0.02}


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation, drawn independently per image (geometric ones would change
    the label): brightness offset uniform in ``±brightness`` grey levels, contrast factor
    uniform in ``1 ± contrast`` about the image mean, Gaussian noise of ``noise_std`` grey
    levels; then clipped to 0..255."""

    enabled: bool = True
    brightness: float = 20.0
    contrast: float = 0.2
    noise_std: float = 2.0


@dataclass(frozen=True)
class DatasetSource:
    """One dataset of a fit: its folder (``manifest.json``) and its sampling weight. A sample of
    a dataset of weight ``w`` is drawn ``w`` times as often as one of a dataset of weight 1 (the
    expected share of the train split's draws is ``w n / sum(w_j n_j)``, ``n`` its train
    samples); the test split is every dataset's, unweighted."""

    shards: str
    weight: float = 1.0

    def to_dict(self) -> dict[str, Any]:
        return {"shards": self.shards, "weight": self.weight}


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a training run (see ``pipelines/train_small.yaml``).

    ``input_size`` ``(w, h)``: ``None`` trains at the shards' output size. ``grayscale``:
    convert RGB shards to one channel. ``amp`` / ``pin_memory``: ``None`` means on for CUDA.
    ``threads``: torch's intra-op threads in the training process (``None``: torch's
    default, one per core). ``max_train_samples`` / ``max_test_samples``: use an evenly
    spaced subset of the split.
    ``norm_samples``: how many train items the normalisation statistics are taken from.
    ``labels``: the regressed labels (one network output each, in this order); ``label_weights``
    ({label: weight}, missing: 1) weigh their terms of the MSE over normalised targets;
    ``tolerances`` ({label: value}, missing: :data:`DEFAULT_TOLERANCES`) are the user's limits
    that ``check`` judges against, in label units. ``datasets``: the folders to train on, each
    with its weight (:class:`DatasetSource`; ``--shards`` on the command line replaces them);
    ``max_*_samples`` apply to each of them.
    """

    epochs: int = 60
    batch_size: int = 16
    lr: float = 1e-4
    lr_step_epochs: int = 20
    lr_gamma: float = 0.5
    weight_decay: float = 0.0
    dropout: float = 0.5
    arch: str = "calqnet"
    input_size: tuple[int, int] | None = None
    grayscale: bool = False
    seed: int = 0
    workers: int = 2
    device: str = "auto"
    threads: int | None = None
    amp: bool | None = None
    pin_memory: bool | None = None
    channels_last: bool = True
    norm_samples: int = 256
    max_train_samples: int | None = None
    max_test_samples: int | None = None
    eval_batch_size: int = 64
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    labels: tuple[str, ...] = ("wode",)
    label_weights: Mapping[str, float] = field(default_factory=dict)
    tolerances: Mapping[str, float] = field(default_factory=dict)
    datasets: tuple[DatasetSource, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["input_size"] is not None:
            d["input_size"] = list(d["input_size"])
        d["labels"] = list(self.labels)
        d["label_weights"] = dict(self.label_weights)
        d["tolerances"] = dict(self.tolerances)
        d["datasets"] = [source.to_dict() for source in self.datasets]
        return d

    def weights(self) -> tuple[float, ...]:
        """The loss weight of each label, in the order of ``labels``."""
        return tuple(float(self.label_weights.get(k, 1.0)) for k in self.labels)

    def tolerance(self, label: str) -> float:
        """The user's tolerance for ``label``, in label units."""
        return float(self.tolerances.get(label, DEFAULT_TOLERANCES[label]))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "config") -> TrainConfig:
        return config_from_dict(data, where)

    def replace(self, **overrides: Any) -> TrainConfig:
        """A new config with the given (non-None) values replaced, validated."""
        d = self.to_dict()
        d.update({k: v for k, v in overrides.items() if v is not None})
        return config_from_dict(d, "override")


def parse_size(value: Any, key: str = "input_size") -> tuple[int, int]:
    """``"WxH"`` or ``[w, h]`` -> ``(w, h)``; :class:`ConfigError` naming ``key`` otherwise."""
    parts = value.lower().split("x") if isinstance(value, str) else value
    try:
        ok = isinstance(parts, list | tuple) and len(parts) == 2
        w, h = (int(v) for v in parts) if ok else (0, 0)
        ok = ok and all(not isinstance(v, bool) and float(v) == int(v) for v in parts)
    except (TypeError, ValueError):
        ok = False
    if not ok or w <= 0 or h <= 0:
        raise ConfigError(
            f"{key}: expected WxH or [w, h] with two positive integers, got {value!r}"
        )
    return (w, h)


_ANY = (lambda v: True, "")
_POS_INT = (lambda v: v >= 1, "an integer >= 1")
_NONNEG_INT = (lambda v: v >= 0, "an integer >= 0")
_NONNEG = (lambda v: math.isfinite(v) and v >= 0, "a number >= 0")
_FRACTION = (lambda v: 0 <= v < 1, "a number in [0, 1)")
_POSITIVE = (float, lambda v: math.isfinite(v) and v > 0, "a positive number", False)
# key: (type, check, what is expected, may be null)
_AUGMENT_RULES: dict[str, tuple[type, Callable[[Any], bool], str, bool]] = {
    "enabled": (bool, _ANY[0], "true or false", False),
    "brightness": (float, *_NONNEG, False),
    "contrast": (float, *_FRACTION, False),
    "noise_std": (float, *_NONNEG, False),
}
_RULES: dict[str, tuple[type, Callable[[Any], bool], str, bool]] = {
    "epochs": (int, *_POS_INT, False),
    "batch_size": (int, *_POS_INT, False),
    "lr": (float, lambda v: math.isfinite(v) and v > 0, "a positive number", False),
    "lr_step_epochs": (int, *_POS_INT, False),
    "lr_gamma": (float, lambda v: 0 < v <= 1, "a number in (0, 1]", False),
    "weight_decay": (float, *_NONNEG, False),
    "dropout": (float, *_FRACTION, False),
    "arch": (str, lambda v: v in ARCHS, f"one of {', '.join(ARCHS)}", False),
    "grayscale": (bool, _ANY[0], "true or false", False),
    "seed": (int, *_NONNEG_INT, False),
    "workers": (int, *_NONNEG_INT, False),
    "device": (
        str,
        lambda v: v in ("auto", "cpu", "cuda") or v.startswith("cuda:"),
        "auto, cpu, cuda or cuda:N",
        False,
    ),
    "threads": (int, _POS_INT[0], "an integer >= 1 or null", True),
    "amp": (bool, _ANY[0], "true, false or null", True),
    "pin_memory": (bool, _ANY[0], "true, false or null", True),
    "channels_last": (bool, _ANY[0], "true or false", False),
    "norm_samples": (int, *_POS_INT, False),
    "max_train_samples": (int, _POS_INT[0], "an integer >= 1 or null", True),
    "max_test_samples": (int, _POS_INT[0], "an integer >= 1 or null", True),
    "eval_batch_size": (int, *_POS_INT, False),
}


def _checked(where: str, key: str, value: Any, rule: tuple) -> Any:
    kind, ok, what, nullable = rule
    if value is None and nullable:
        return None
    good = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, good = float(value), True
    if not good or not ok(value):
        raise ConfigError(f"{where}: {key}: expected {what}, got {value!r}")
    return value


def _known_keys(where: str, data: Any, known: list[str], prefix: str = "") -> None:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: {prefix.rstrip('.') or 'config'}: expected a mapping")
    for key in data:
        if key not in known:
            raise ConfigError(
                f"{where}: unknown key '{prefix}{key}'; expected one of {', '.join(known)}"
            )


def config_from_dict(data: Mapping[str, Any], where: str = "config") -> TrainConfig:
    """Validate a mapping of training options (the :class:`TrainConfig` fields, ``augment``
    nested); an unknown key or a bad value is a ConfigError naming it."""
    _known_keys(where, data, [f.name for f in fields(TrainConfig)])
    aug = data.get("augment") or {}
    if isinstance(aug, AugmentConfig):
        aug = asdict(aug)
    _known_keys(where, aug, list(_AUGMENT_RULES), "augment.")
    defaults, aug_defaults = TrainConfig(), AugmentConfig()
    augment = AugmentConfig(
        **{
            k: _checked(where, f"augment.{k}", aug.get(k, getattr(aug_defaults, k)), rule)
            for k, rule in _AUGMENT_RULES.items()
        }
    )
    values = {
        k: _checked(where, k, data.get(k, getattr(defaults, k)), rule) for k, rule in _RULES.items()
    }
    size = data.get("input_size")
    if size is not None:
        try:
            size = parse_size(size)
            feature_map_size(size)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    labels = _labels(where, data.get("labels", list(defaults.labels)))
    return TrainConfig(
        input_size=size,
        augment=augment,
        labels=labels,
        label_weights=_per_label(where, "label_weights", data.get("label_weights"), labels),
        tolerances=_per_label(where, "tolerances", data.get("tolerances"), labels),
        datasets=_datasets(where, data.get("datasets")),
        **values,
    )


def _datasets(where: str, value: Any) -> tuple[DatasetSource, ...]:
    """``datasets``: a list of ``{shards: PATH, weight: W}`` (weight optional, 1.0)."""
    if value is None:
        return ()
    if not isinstance(value, list | tuple):
        raise ConfigError(f"{where}: datasets: expected a list of {{shards: PATH, weight: W}}")
    out = []
    for i, entry in enumerate(value):
        if isinstance(entry, DatasetSource):
            entry = entry.to_dict()
        key = f"datasets[{i}]"
        _known_keys(where, entry, ["shards", "weight"], f"{key}.")
        shards = entry.get("shards")
        if not isinstance(shards, str | Path) or not str(shards):
            raise ConfigError(f"{where}: {key}.shards: expected a folder, got {shards!r}")
        weight = _checked(where, f"{key}.weight", entry.get("weight", 1.0), _POSITIVE)
        out.append(DatasetSource(str(shards), weight))
    return tuple(out)


def parse_dataset(text: str, key: str = "--shards") -> DatasetSource:
    """``PATH`` or ``PATH:WEIGHT`` -> :class:`DatasetSource`. The text after the last colon is
    the weight when it reads as a number (a positive one, or a ConfigError naming ``key``);
    otherwise the whole text is the folder (a folder named ``x:3`` is written ``x:3:1``)."""
    path, sep, tail = text.rpartition(":")
    try:
        weight = float(tail) if sep and path else None
    except ValueError:
        weight = None
    if weight is None:
        return DatasetSource(text)
    if not (math.isfinite(weight) and weight > 0):
        raise ConfigError(f"{key}: {text}: expected a positive weight after the colon, got {tail}")
    return DatasetSource(path, weight)


def _labels(where: str, value: Any) -> tuple[str, ...]:
    ok = isinstance(value, list | tuple) and len(value) > 0
    ok = ok and all(isinstance(v, str) and v in TRAINABLE_LABELS for v in value)
    if not ok or len(set(value)) != len(value):
        raise ConfigError(
            f"{where}: labels: expected a non-empty list of distinct labels out of "
            f"{', '.join(TRAINABLE_LABELS)}, got {value!r}"
        )
    return tuple(value)


def _per_label(where: str, key: str, value: Any, labels: Sequence[str]) -> dict[str, float]:
    """A ``{label: positive number}`` mapping whose labels are among ``labels``."""
    _known_keys(where, value if value is not None else {}, list(labels), f"{key}.")
    out = {}
    for label, v in (value or {}).items():
        out[label] = _checked(where, f"{key}.{label}", v, _POSITIVE)
    return out


def load_config(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML file (``None``: the defaults) and non-None overrides."""
    data: dict[str, Any] = {}
    where = "config"
    if path is not None:
        p = Path(path)
        where = str(p)
        try:
            loaded = yaml.safe_load(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: training config not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read the training config ({exc})") from None
        except yaml.YAMLError:
            raise ConfigError(f"{p}: not valid YAML") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{p}: expected a YAML mapping of training options")
        data = loaded or {}
    for key, value in (overrides or {}).items():
        if value is not None:
            data[key] = value
    return config_from_dict(data, where)


def config_diff(stored: TrainConfig, new: TrainConfig) -> list[str]:
    """The options in which ``new`` differs from ``stored``, other than the resumable ones and
    ``datasets`` (a resumed fit checks its data by the manifests, wherever the folders are)."""
    da, db = stored.to_dict(), new.to_dict()
    skip = (*RESUMABLE_OVERRIDES, "datasets")
    return [k for k in da if k not in skip and da.get(k) != db.get(k)]

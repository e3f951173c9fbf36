"""Pipeline config: ``pipelines/<name>.yaml`` -> a typed, frozen :class:`PipelineConfig`.

YAML exists only here, at the edge. Every key is known: an unknown key is a
:class:`ConfigError` naming it, and a bad value is one naming the key and what was expected.
``${DATA_ROOT}`` in a path is replaced by the ``data_root`` argument (``--data-root``) or the
``DATA_ROOT`` environment variable.

A pipeline file, with the defaults of the optional keys::

    name: kitti_0926                # required
    source:
      kind: kitti                   # kitti | euroc | folder | rosbag | synthetic (required)
      root: ${DATA_ROOT}            # required
      drives: [2011_09_26_drive_*]  # kitti: names or globs (default: all)
      sequences: [MH_01_easy]       # euroc: sequence folders (default: all)
      cameras: ["02", "03"]         # kitti camera pair
      prefer: extract               # kitti: extract (raw) or sync (rectified)
      tolerance_ns: 0               # euroc, rosbag: timestamp pairing tolerance
      bags: [MH_01_easy.bag]        # rosbag: bag names or globs in root (default: all)
      left_topic: /cam0/image_raw   # rosbag: image topics (default: detected)
      right_topic: /cam1/image_raw
      every: 1                      # rosbag: keep every N-th pair
      frames: 60                    # synthetic: frames to render
      seed: 0                       # synthetic: scene seed
      image_size: [1392, 512]       # synthetic: render size; folder: size for the calibration
      name: my_rig                  # folder: the sequence name (frame id prefix)
      calibration: null             # a calibration file (folder, synthetic: required / the
                                    # rig; kitti, euroc: replaces the one next to the images)
      units: m                      # folder: the unit of the calibration file's T (m|cm|mm)
    d_thr: 0.05                     # scalar or 6 numbers (x, y, z, alpha, beta, gamma), m / rad
    range_factor: 1.5
    samples_per_frame: 8            # train and test samples per frame (required)
    seen_samples_per_frame: 0       # fresh disturbances of training frames; 0: no seen split
    output_size: [696, 256]         # [w, h]; null: the raw image size
    alpha: 0.0                      # rectification alpha
    split: {ratio: 0.8, seed: 0}    # or {test_sequences: [...]}
    samples_per_shard: 256
    compression: none               # none | lzf | blosc-lz4
    seed: 0                         # disturbance seed: sample k draws from default_rng([seed, k])
    labels: [wode]                  # or [wode, e_epi]
    method: fast                    # fast | reference
    max_frames: null                # use only the first N frames of the source

The canonical JSON of the resolved config (:meth:`PipelineConfig.to_json`) and its SHA-256
(:meth:`PipelineConfig.config_hash`) identify a dataset.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from calq_common.errors import ConfigError

SOURCE_KINDS = ("kitti", "euroc", "folder", "rosbag", "synthetic")
COMPRESSIONS = ("none", "lzf", "blosc-lz4")
LABEL_SETS = (("wode",), ("wode", "e_epi"))
METHODS = ("fast", "reference")
PREFER = ("extract", "sync")
CALIBRATION_UNITS = ("m", "cm", "mm")
KIND_OPTIONS: dict[str, tuple[str, ...]] = {
    "kitti": ("drives", "cameras", "prefer"),
    "euroc": ("sequences", "tolerance_ns"),
    "folder": ("calibration", "image_size", "name", "units"),
    "rosbag": ("bags", "left_topic", "right_topic", "tolerance_ns", "every", "calibration"),
    "synthetic": ("frames", "seed", "image_size", "calibration"),
}
PIPELINES_DIR = Path(__file__).resolve().parents[2] / "pipelines"
_VAR = re.compile(r"\$\{([^}]*)\}")
_OPTIONAL_SOURCE_KEYS = ("bags", "left_topic", "right_topic", "every", "units")
GEOMETRIES = ("paper", "drift")
_OPTIONAL_KEYS = {"geometry": "paper", "drift_split": None}  # left out of the JSON when default


@dataclass(frozen=True)
class SourceConfig:
    """Where the frames come from (see :func:`calq_datagen.sources.open_source`).

    ``calibration`` is passed to the folder and synthetic sources; for KITTI and EuRoC it
    replaces the calibration found next to the images.
    """

    kind: str
    root: str
    drives: tuple[str, ...] | None = None
    sequences: tuple[str, ...] | None = None
    cameras: tuple[str, str] | None = None
    prefer: str | None = None
    tolerance_ns: int | None = None
    frames: int | None = None
    seed: int | None = None
    image_size: tuple[int, int] | None = None
    name: str | None = None
    calibration: str | None = None
    bags: tuple[str, ...] | None = None
    left_topic: str | None = None
    right_topic: str | None = None
    every: int | None = None
    units: str | None = None

    def options(self) -> dict[str, Any]:
        """Keyword options for ``open_source(kind, root, **options)``: the keys that are set
        and that the kind takes (``calibration`` of KITTI / EuRoC is applied by the generator)."""
        out = {k: getattr(self, k) for k in KIND_OPTIONS[self.kind] if getattr(self, k) is not None}
        for k in ("drives", "sequences", "cameras", "image_size", "bags"):
            if k in out:
                out[k] = list(out[k])
        return out


@dataclass(frozen=True)
class SplitConfig:
    """The frame split: seeded random by ``ratio``, or by sequence when ``test_sequences``."""

    ratio: float = 0.8
    seed: int = 0
    test_sequences: tuple[str, ...] | None = None


@dataclass(frozen=True)
class DriftSplitConfig:
    """The ``drift`` split: each test frame with its right camera truly drifted (synthetic)."""

    samples_per_frame: int


@dataclass(frozen=True)
class PipelineConfig:
    """A resolved pipeline; see the module docstring for the meaning of each field."""

    name: str
    source: SourceConfig
    d_thr: float | tuple[float, ...]
    samples_per_frame: int
    range_factor: float = 1.5
    seen_samples_per_frame: int = 0
    output_size: tuple[int, int] | None = None
    alpha: float = 0.0
    split: SplitConfig = field(default_factory=SplitConfig)
    samples_per_shard: int = 256
    compression: str = "none"
    seed: int = 0
    labels: tuple[str, ...] = ("wode",)
    method: str = "fast"
    max_frames: int | None = None
    geometry: str = "paper"
    drift_split: DriftSplitConfig | None = None

    @property
    def d_thr_vector(self) -> tuple[float, ...]:
        """``d_thr`` as 6 numbers ``(x, y, z, alpha, beta, gamma)``, metres and radians."""
        if isinstance(self.d_thr, tuple):
            return self.d_thr
        return (float(self.d_thr),) * 6

    @property
    def with_e_epi(self) -> bool:
        return "e_epi" in self.labels

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists); source keys added after the first
        release (the rosbag keys, ``units``) only when set, so that older configs (and their
        hashes) are what they were."""
        d = json.loads(json.dumps(asdict(self)))
        for key in _OPTIONAL_SOURCE_KEYS:
            if d["source"][key] is None:
                del d["source"][key]
        for key, default in _OPTIONAL_KEYS.items():
            if d[key] == default:
                del d[key]
        return d

    def to_json(self) -> str:
        """The canonical JSON: sorted keys, no whitespace; the input of :meth:`config_hash`."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def config_hash(self) -> str:
        """Hex SHA-256 of :meth:`to_json`."""
        return hashlib.sha256(self.to_json().encode("utf-8")).hexdigest()

    def replace(self, **overrides: Any) -> PipelineConfig:
        """A new config with top-level values replaced (validated like a file's values)."""
        return from_dict({**self.to_dict(), **overrides}, where="override")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PipelineConfig:
        return from_dict(data, where="config")


# -- value checks ---------------------------------------------------------------------------


class _Checker:
    """Builds errors of the form ``<where>: <key>: expected <what>, got <value>``."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, key: str, expected: str, value: Any) -> ConfigError:
        return ConfigError(f"{self.where}: {key}: expected {expected}, got {value!r}")

    def keys(self, data: Any, known: tuple[str, ...], required: tuple[str, ...], prefix: str):
        name = prefix.rstrip(".") or "pipeline"
        if not isinstance(data, Mapping):
            raise self.fail(name, "a mapping of keys", data)
        for key in data:
            if key not in known:
                raise ConfigError(
                    f"{self.where}: unknown key {prefix}{key!r}; expected one of {', '.join(known)}"
                )
        for key in required:
            if data.get(key) is None:
                raise ConfigError(f"{self.where}: missing required key {prefix}{key}")

    def integer(self, key: str, value: Any, minimum: int | None = None) -> int:
        ok = isinstance(value, int) and not isinstance(value, bool)
        if not ok or (minimum is not None and value < minimum):
            what = "an integer" if minimum is None else f"an integer >= {minimum}"
            raise self.fail(key, what, value)
        return int(value)

    def number(self, key: str, value: Any, *, positive: bool = False, lo=None, hi=None) -> float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        ok = ok and math.isfinite(value)
        ok = ok and (not positive or value > 0)
        ok = ok and (lo is None or value >= lo) and (hi is None or value <= hi)
        if not ok:
            what = "a positive number" if positive else "a number"
            if lo is not None and hi is not None:
                what = f"a number in [{lo}, {hi}]"
            raise self.fail(key, what, value)
        return float(value)

    def choice(self, key: str, value: Any, choices: tuple[str, ...]) -> str:
        if value not in choices:
            raise self.fail(key, f"one of {', '.join(choices)}", value)
        return str(value)

    def string(self, key: str, value: Any) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(key, "a non-empty string", value)
        return value

    def strings(self, key: str, value: Any) -> tuple[str, ...]:
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not value:
            raise self.fail(key, "a non-empty list of strings", value)
        return tuple(self.string(key, v) for v in value)


def _substitute(c: _Checker, key: str, value: str, data_root: str | None) -> str:
    def one(match: re.Match[str]) -> str:
        name = match.group(1)
        if name != "DATA_ROOT":
            raise ConfigError(
                f"{c.where}: {key}: unknown variable ${{{name}}}; only ${{DATA_ROOT}}"
            )
        root = data_root if data_root is not None else os.environ.get("DATA_ROOT")
        if not root:
            raise ConfigError(
                f"{c.where}: {key} uses ${{DATA_ROOT}} but no data root was given "
                "(pass --data-root DIR, or DATA_ROOT=DIR to make)"
            )
        return str(root).rstrip("/") or "/"

    return _VAR.sub(one, value)


def _source(c: _Checker, data: Any, data_root: str | None) -> SourceConfig:
    known = tuple(f.name for f in SourceConfig.__dataclass_fields__.values())
    c.keys(data, known, ("kind", "root"), "source.")
    kind = c.choice("source.kind", data["kind"], SOURCE_KINDS)
    allowed = (*KIND_OPTIONS[kind], "calibration")
    for key, value in data.items():
        if key not in ("kind", "root") and value is not None and key not in allowed:
            raise ConfigError(
                f"{c.where}: source.{key}: not an option of a {kind} source (expected some of "
                f"{', '.join(allowed)})"
            )
    root = _substitute(c, "source.root", c.string("source.root", data["root"]), data_root)
    opt: dict[str, Any] = {}
    for key in ("drives", "sequences", "bags"):
        if data.get(key) is not None:
            opt[key] = c.strings(f"source.{key}", data[key])
    if data.get("cameras") is not None:
        cams = data["cameras"]
        if isinstance(cams, str):
            cams = [p.strip() for p in cams.split(",")]
        ok = isinstance(cams, list | tuple) and len(cams) == 2
        ok = ok and all(str(v).isdigit() for v in cams)
        if not ok:
            raise c.fail("source.cameras", 'two camera numbers like ["02", "03"]', data["cameras"])
        opt["cameras"] = tuple(str(v).zfill(2) for v in cams)
    if data.get("prefer") is not None:
        opt["prefer"] = c.choice("source.prefer", data["prefer"], PREFER)
    if data.get("tolerance_ns") is not None:
        opt["tolerance_ns"] = c.integer("source.tolerance_ns", data["tolerance_ns"], 0)
    if data.get("frames") is not None:
        opt["frames"] = c.integer("source.frames", data["frames"], 1)
    if data.get("seed") is not None:
        opt["seed"] = c.integer("source.seed", data["seed"], 0)
    if data.get("image_size") is not None:
        opt["image_size"] = _size(c, "source.image_size", data["image_size"])
    for key in ("name", "left_topic", "right_topic"):
        if data.get(key) is not None:
            opt[key] = c.string(f"source.{key}", data[key])
    if data.get("every") is not None:
        opt["every"] = c.integer("source.every", data["every"], 1)
    if data.get("calibration") is not None:
        path = c.string("source.calibration", data["calibration"])
        opt["calibration"] = _substitute(c, "source.calibration", path, data_root)
    if data.get("units") is not None:
        opt["units"] = c.choice("source.units", data["units"], CALIBRATION_UNITS)
    return SourceConfig(kind=kind, root=root, **opt)


def _d_thr(c: _Checker, value: Any) -> float | tuple[float, ...]:
    expected = "a positive number or a list of 6 positive numbers"
    if isinstance(value, list | tuple):
        if len(value) != 6:
            raise c.fail("d_thr", expected, value)
        try:
            return tuple(c.number("d_thr", v, positive=True) for v in value)
        except ConfigError:
            raise c.fail("d_thr", expected, value) from None
    try:
        return c.number("d_thr", value, positive=True)
    except ConfigError:
        raise c.fail("d_thr", expected, value) from None


def _size(c: _Checker, key: str, value: Any) -> tuple[int, int]:
    expected = "[w, h] (or WxH), two positive integers"
    if isinstance(value, str):
        try:
            value = [int(v) for v in value.lower().split("x")]
        except ValueError:
            raise c.fail(key, expected, value) from None
    ok = isinstance(value, list | tuple) and len(value) == 2
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value)
    if not ok:
        raise c.fail(key, expected, value)
    return (int(value[0]), int(value[1]))


def _output_size(c: _Checker, value: Any) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        return _size(c, "output_size", value)
    except ConfigError:
        raise c.fail(
            "output_size", "[w, h] (or WxH), two positive integers, or null", value
        ) from None


def _split(c: _Checker, value: Any) -> SplitConfig:
    if value is None:
        return SplitConfig()
    c.keys(value, ("ratio", "seed", "test_sequences"), (), "split.")
    ratio = c.number("split.ratio", value.get("ratio", 0.8), lo=0.0, hi=1.0)
    seed = c.integer("split.seed", value.get("seed", 0), 0)
    tests = value.get("test_sequences")
    if tests is not None:
        tests = c.strings("split.test_sequences", tests)
    return SplitConfig(ratio=ratio, seed=seed, test_sequences=tests)


def from_dict(
    data: Mapping[str, Any], where: str = "config", data_root: str | None = None
) -> PipelineConfig:
    """Validate a parsed pipeline mapping into a :class:`PipelineConfig`.

    Raises :class:`ConfigError` for an unknown key (naming it) or a bad value (naming the key and
    what was expected). ``where`` prefixes every message (the file name).
    """
    c = _Checker(where)
    known = tuple(f.name for f in PipelineConfig.__dataclass_fields__.values())
    c.keys(data, known, ("name", "source", "d_thr", "samples_per_frame"), "")
    labels = c.strings("labels", data.get("labels", ["wode"]))
    if labels not in LABEL_SETS:
        raise c.fail("labels", "[wode] or [wode, e_epi]", list(labels))
    max_frames = data.get("max_frames")
    source = _source(c, data["source"], data_root)
    drift_split = data.get("drift_split")
    if drift_split is not None:
        c.keys(drift_split, ("samples_per_frame",), ("samples_per_frame",), "drift_split.")
        n = c.integer("drift_split.samples_per_frame", drift_split["samples_per_frame"], 0)
        drift_split = DriftSplitConfig(n)
        if source.kind != "synthetic":
            raise c.fail("drift_split", "a synthetic source (it renders drifted rigs)", source.kind)
    return PipelineConfig(
        name=c.string("name", data["name"]),
        source=source,
        d_thr=_d_thr(c, data["d_thr"]),
        range_factor=c.number("range_factor", data.get("range_factor", 1.5), positive=True),
        samples_per_frame=c.integer("samples_per_frame", data["samples_per_frame"], 1),
        seen_samples_per_frame=c.integer(
            "seen_samples_per_frame", data.get("seen_samples_per_frame", 0), 0
        ),
        output_size=_output_size(c, data.get("output_size")),
        alpha=c.number("alpha", data.get("alpha", 0.0), lo=-1.0, hi=1.0),
        split=_split(c, data.get("split")),
        samples_per_shard=c.integer("samples_per_shard", data.get("samples_per_shard", 256), 1),
        compression=c.choice("compression", data.get("compression", "none"), COMPRESSIONS),
        seed=c.integer("seed", data.get("seed", 0), 0),
        labels=labels,
        method=c.choice("method", data.get("method", "fast"), METHODS),
        max_frames=None if max_frames is None else c.integer("max_frames", max_frames, 1),
        geometry=c.choice("geometry", data.get("geometry", "paper"), GEOMETRIES),
        drift_split=drift_split,
    )


def find_pipeline(name_or_path: str | Path) -> Path:
    """A pipeline file: the path itself, else ``pipelines/<name>.yaml`` (cwd, then the repo)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == "" and len(p.parts) == 1:
        for folder in (Path("pipelines"), PIPELINES_DIR):
            candidate = folder / f"{p.name}.yaml"
            if candidate.is_file():
                return candidate
    raise ConfigError(f"{p}: pipeline file not found (a YAML path or a name in pipelines/)")


def load_config(
    path: str | Path,
    *,
    data_root: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> PipelineConfig:
    """Load and validate a pipeline YAML file.

    Args:
        path: a YAML file, or a name in ``pipelines/``.
        data_root: substituted for ``${DATA_ROOT}`` (else the environment's ``DATA_ROOT``).
        overrides: top-level keys that replace the file's values (command-line options); ``None``
            values are ignored. They are validated like file values and enter the config hash.
    """
    p = find_pipeline(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read the pipeline file ({exc})") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{p}: not valid YAML{line}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a YAML mapping of pipeline keys")
    for key, value in (overrides or {}).items():
        if value is not None:
            data[key] = list(value) if isinstance(value, tuple) else value
    root = None if data_root is None else str(data_root)
    return from_dict(data, where=str(p), data_root=root)

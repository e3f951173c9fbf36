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
      units: m                      # folder, and kitti / euroc with a calibration file: the
                                    # unit of that file's T (m|cm|mm)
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
    labels: [wode]                  # wode first, then any of misalignment_px, depth_error, e_epi
    method: fast                    # fast | reference
    max_frames: null                # use only the first N frames of the source
    geometry: paper                 # paper (re-rectification) | drift (method section 9)
    disparities_px: [8, 16, 32, 64] # the harm labels' disparities, full-size rectified pixels
    depth: null                     # drift geometry: exact | sgbm | folder (default: exact on
                                    # the synthetic source, sgbm otherwise)
    depth_folder: null              # depth: folder: per frame a 16-bit PNG of the raw right
                                    # camera's inverse depth, round(16384 / Z[m]), 0 = unknown
    drift_split: null               # synthetic source: {samples_per_frame: N}, the test frames
                                    # rendered with the right camera truly drifted
    sequence_split: null            # synthetic source: {groups: G, frames: K (10)}, G runs of K
                                    # consecutive unseen frames sharing one true drift each
    sampling: uniform               # uniform (the paper's) | balanced: train and seen draws
                                    # whose primary label (labels[0]) is flat on [0, L_hi]

Keys added after the first release (``geometry``, ``disparities_px``, ``sampling`` at their
defaults, and the unset ``depth``, ``depth_folder``, ``drift_split``, ``sequence_split``) are left
out of the config JSON, so that older configs keep their hashes.

The canonical JSON of the resolved config (:meth:`PipelineConfig.to_json`) and its SHA-256
(:meth:`PipelineConfig.config_hash`) identify a dataset.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from calq_common.errors import ConfigError
from calq_datagen.recipes import pipelines_dir, recipe_file, with_variant
from calq_datagen.run.validate import (
    Validator,
    d_thr_value,
    disparities_value,
    labels_value,
    output_size_value,
    size_value,
    substitute,
)
from calq_datagen.shards.schema import (
    COMPRESSIONS,
    DEFAULT_DISPARITIES_PX,
    DEPTH_MODES,
    GEOMETRIES,
    HARM_LABELS,
    LABELS,
    SAMPLINGS,
)
from calq_datagen.sources import SOURCE_KINDS

DEFAULT_SEQUENCE_FRAMES = 10
METHODS = ("fast", "reference")
PREFER = ("extract", "sync")
CALIBRATION_UNITS = ("m", "cm", "mm")
KIND_OPTIONS: dict[str, tuple[str, ...]] = {
    "kitti": ("drives", "cameras", "prefer"),
    "kitti_odometry": ("sequences",),
    "euroc": ("sequences", "tolerance_ns"),
    "folder": ("calibration", "image_size", "name", "units", "cameras"),
    "rosbag": ("bags", "left_topic", "right_topic", "tolerance_ns", "every", "calibration"),
    "synthetic": ("frames", "seed", "image_size", "calibration"),
}
PIPELINES_DIR = pipelines_dir()  # pipelines/ of a checkout, calq_datagen.pipelines installed
_OPTIONAL_SOURCE_KEYS = ("bags", "left_topic", "right_topic", "every", "units")
_OPTIONAL_KEYS: dict[str, Any] = {
    "geometry": "paper",
    "disparities_px": list(DEFAULT_DISPARITIES_PX),
    "depth": None,
    "depth_folder": None,
    "drift_split": None,
    "sequence_split": None,
    "sampling": "uniform",
}  # left out of the config JSON at these values (their defaults)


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
    """The ``drift`` split (synthetic source): test frames rendered with the right camera truly
    drifted and rectified with the stored calibration; ``samples_per_frame`` per test frame."""

    samples_per_frame: int


@dataclass(frozen=True)
class SequenceSplitConfig:
    """The ``sequence`` split (synthetic source): ``groups`` runs of ``frames`` consecutive
    frames of the drive past the rendered sequence, each run sharing one true drift."""

    groups: int
    frames: int = DEFAULT_SEQUENCE_FRAMES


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
    disparities_px: tuple[float, ...] = DEFAULT_DISPARITIES_PX
    depth: str | None = None
    depth_folder: str | None = None
    drift_split: DriftSplitConfig | None = None
    sequence_split: SequenceSplitConfig | None = None
    sampling: str = "uniform"

    @property
    def d_thr_vector(self) -> tuple[float, ...]:
        """``d_thr`` as 6 numbers ``(x, y, z, alpha, beta, gamma)``, metres and radians."""
        if isinstance(self.d_thr, tuple):
            return self.d_thr
        return (float(self.d_thr),) * 6

    @property
    def with_e_epi(self) -> bool:
        return "e_epi" in self.labels

    @property
    def harm_labels(self) -> tuple[str, ...]:
        """The harm labels asked for (``misalignment_px``, ``depth_error``), in ``labels`` order."""
        return tuple(k for k in self.labels if k in HARM_LABELS)

    @property
    def depth_mode(self) -> str:
        """``depth``, else its default: ``exact`` on the synthetic source, ``sgbm`` otherwise."""
        if self.depth is not None:
            return self.depth
        return "exact" if self.source.kind == "synthetic" else "sgbm"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists); source keys added after the first
        release (the rosbag keys, ``units``) only when set, and the keys of wave 2 only away from
        their defaults, so that older configs (and their hashes) are what they were."""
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


def _folder_names(c: Validator, data: Any) -> Any:
    """A folder source's ``left:`` / ``right:`` (its two image folders) as ``cameras``."""
    if not isinstance(data, Mapping) or data.get("kind") != "folder":
        return data
    if "cameras" in data:
        raise ConfigError(f"{c.where}: source.cameras: a folder source names left: and right:")
    names = {side: data.get(side, side) for side in ("left", "right")}
    for side, name in names.items():
        c.string(f"source.{side}", name)
    rest = {k: v for k, v in data.items() if k not in ("left", "right")}
    if names != {"left": "left", "right": "right"}:
        rest["cameras"] = (names["left"], names["right"])
    return rest


def _source(c: Validator, data: Any, data_root: str | None) -> SourceConfig:
    known = tuple(f.name for f in SourceConfig.__dataclass_fields__.values())
    data = _folder_names(c, data)
    c.keys(data, known, ("kind", "root"), "source.")
    kind = c.choice("source.kind", data["kind"], SOURCE_KINDS)
    # a KITTI / EuRoC source may replace its calibration with a file, in that file's units
    extra = ("calibration", "units") if kind in ("kitti", "euroc") else ("calibration",)
    allowed = tuple(dict.fromkeys((*KIND_OPTIONS[kind], *extra)))
    for key, value in data.items():
        if key not in ("kind", "root") and value is not None and key not in allowed:
            raise ConfigError(
                f"{c.where}: source.{key}: not an option of a {kind} source (expected some of "
                f"{', '.join(allowed)})"
            )
    root = substitute(c, "source.root", c.string("source.root", data["root"]), data_root)
    opt: dict[str, Any] = {}
    for key in ("drives", "sequences", "bags"):
        if data.get(key) is not None:
            opt[key] = c.strings(f"source.{key}", data[key])
    if kind == "folder" and data.get("cameras") is not None:
        opt["cameras"] = tuple(data["cameras"])
    elif data.get("cameras") is not None:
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
        opt["image_size"] = size_value(c, "source.image_size", data["image_size"])
    for key in ("name", "left_topic", "right_topic"):
        if data.get(key) is not None:
            opt[key] = c.string(f"source.{key}", data[key])
    if data.get("every") is not None:
        opt["every"] = c.integer("source.every", data["every"], 1)
    if data.get("calibration") is not None:
        path = c.string("source.calibration", data["calibration"])
        opt["calibration"] = substitute(c, "source.calibration", path, data_root)
    if data.get("units") is not None:
        opt["units"] = c.choice("source.units", data["units"], CALIBRATION_UNITS)
    return SourceConfig(kind=kind, root=root, **opt)


def _split(c: Validator, value: Any) -> SplitConfig:
    if value is None:
        return SplitConfig()
    c.keys(value, ("ratio", "seed", "test_sequences"), (), "split.")
    ratio = c.number("split.ratio", value.get("ratio", 0.8), lo=0.0, hi=1.0)
    seed = c.integer("split.seed", value.get("seed", 0), 0)
    tests = value.get("test_sequences")
    if tests is not None:
        tests = c.strings("split.test_sequences", tests)
    return SplitConfig(ratio=ratio, seed=seed, test_sequences=tests)


def _depth(
    c: Validator, data: Mapping[str, Any], source: SourceConfig, data_root: str | None
) -> tuple[str | None, str | None]:
    """``depth`` and ``depth_folder``: exact only on the synthetic source; a folder iff folder."""
    depth = data.get("depth")
    if depth is not None:
        depth = c.choice("depth", depth, DEPTH_MODES)
    if depth == "exact" and source.kind != "synthetic":
        raise c.fail("depth", "sgbm or folder (exact needs the synthetic source)", depth)
    folder = data.get("depth_folder")
    if folder is not None:
        path = c.string("depth_folder", folder)
        folder = substitute(c, "depth_folder", path, data_root)
    if (depth == "folder") != (folder is not None):
        raise ConfigError(
            f"{c.where}: depth_folder: expected a folder exactly when depth is folder, got "
            f"depth {depth!r} and depth_folder {folder!r}"
        )
    return depth, folder


def _drift_split(c: Validator, value: Any, source: SourceConfig) -> DriftSplitConfig | None:
    if value is None:
        return None
    c.keys(value, ("samples_per_frame",), ("samples_per_frame",), "drift_split.")
    if source.kind != "synthetic":
        raise c.fail(
            "drift_split", f"no drift split on a {source.kind} source (synthetic only)", value
        )
    n = c.integer("drift_split.samples_per_frame", value["samples_per_frame"], 1)
    return DriftSplitConfig(samples_per_frame=n)


def _sequence_split(c: Validator, value: Any, source: SourceConfig) -> SequenceSplitConfig | None:
    if value is None:
        return None
    c.keys(value, ("groups", "frames"), ("groups",), "sequence_split.")
    if source.kind != "synthetic":
        raise c.fail(
            "sequence_split", f"no sequence split on a {source.kind} source (synthetic only)", value
        )
    groups = c.integer("sequence_split.groups", value["groups"], 1)
    frames = c.integer("sequence_split.frames", value.get("frames", DEFAULT_SEQUENCE_FRAMES), 1)
    return SequenceSplitConfig(groups=groups, frames=frames)


def from_dict(
    data: Mapping[str, Any], where: str = "config", data_root: str | None = None
) -> PipelineConfig:
    """Validate a parsed pipeline mapping into a :class:`PipelineConfig`.

    Raises :class:`ConfigError` for an unknown key (naming it) or a bad value (naming the key and
    what was expected). ``where`` prefixes every message (the file name).
    """
    c = Validator(where)
    known = tuple(f.name for f in PipelineConfig.__dataclass_fields__.values())
    c.keys(data, known, ("name", "source", "d_thr", "samples_per_frame"), "")
    labels = labels_value(c, data.get("labels", ["wode"]), LABELS)
    max_frames = data.get("max_frames")
    source = _source(c, data["source"], data_root)
    geometry = c.choice("geometry", data.get("geometry", "paper"), GEOMETRIES)
    depth, depth_folder = _depth(c, data, source, data_root)
    return PipelineConfig(
        name=c.string("name", data["name"]),
        source=source,
        d_thr=d_thr_value(c, data["d_thr"]),
        range_factor=c.number("range_factor", data.get("range_factor", 1.5), positive=True),
        samples_per_frame=c.integer("samples_per_frame", data["samples_per_frame"], 1),
        seen_samples_per_frame=c.integer(
            "seen_samples_per_frame", data.get("seen_samples_per_frame", 0), 0
        ),
        output_size=output_size_value(c, data.get("output_size")),
        alpha=c.number("alpha", data.get("alpha", 0.0), lo=-1.0, hi=1.0),
        split=_split(c, data.get("split")),
        samples_per_shard=c.integer("samples_per_shard", data.get("samples_per_shard", 256), 1),
        compression=c.choice("compression", data.get("compression", "none"), COMPRESSIONS),
        seed=c.integer("seed", data.get("seed", 0), 0),
        labels=labels,
        method=c.choice("method", data.get("method", "fast"), METHODS),
        max_frames=None if max_frames is None else c.integer("max_frames", max_frames, 1),
        geometry=geometry,
        disparities_px=disparities_value(c, data.get("disparities_px", DEFAULT_DISPARITIES_PX)),
        depth=depth,
        depth_folder=depth_folder,
        drift_split=_drift_split(c, data.get("drift_split"), source),
        sequence_split=_sequence_split(c, data.get("sequence_split"), source),
        sampling=c.choice("sampling", data.get("sampling", "uniform"), SAMPLINGS),
    )


def find_pipeline(name_or_path: str | Path) -> Path:
    """A pipeline file: the path itself, else ``pipelines/<name>.yaml`` (cwd, then the repo)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix == "" and len(p.parts) == 1:
        for folder in (Path("pipelines"), PIPELINES_DIR):
            for stem in dict.fromkeys((p.name, recipe_file(p.name))):  # EuRoC: euroc.yaml
                if (candidate := folder / f"{stem}.yaml").is_file():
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
    data = with_variant(str(path), data) if p.stem != Path(path).stem else data
    for key, value in (overrides or {}).items():
        if value is not None:
            data[key] = list(value) if isinstance(value, tuple) else value
    root = None if data_root is None else str(data_root)
    return from_dict(data, where=str(p), data_root=root)

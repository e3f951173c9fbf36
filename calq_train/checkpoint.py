"""CalQNet checkpoints: the atomic save, the checked load, the model and the data fields.

A checkpoint is a ``torch.save`` dict marked ``format: calq-train-checkpoint`` (version 1)
holding the weights (``model``), ``model_spec``, ``normalisation``, the training ``config``,
``data`` (what the shards were and how their pairs were rectified, so that ``check`` can
prepare a live pair exactly like the samples: :func:`rectify_settings`), the ``epoch``, and
the optimiser, scheduler, scaler and RNG states that ``fit --resume`` continues from.

Per label (in the order of the network's outputs): ``labels``, ``label_thresholds`` and
``sigma`` (the decision sigma on the test split, label units) and ``tolerances`` (the user's
defaults for ``check``), each ``{label: value}``. A checkpoint without ``labels`` is a WODE
checkpoint, and its ``sigma`` a single number: :func:`labels_of`, :func:`per_label` read both.

Beside each checkpoint ``X.pt`` lies ``X.pt.sha256`` (``sha256sum`` format): the SHA-256 of the
file, committed with it as one unit (:mod:`calq_common.commit`). :func:`load_checkpoint`
compares the two (or, while a killed writer's commit is pending, the hash its journal lists),
so a flipped bit anywhere in the weights is caught before the network is used.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.commit import (
    commit_files,
    committed_path,
    pending_sha256,
    sha256_bytes,
    sha256_file,
)
from calq_common.errors import CheckpointError, ConfigError
from calq_common.lock import folder_lock
from calq_datagen.shards import DatasetInfo
from calq_train.archs.base import ModelSpec, PixelModel
from calq_train.config import DEFAULT_TOLERANCES, TrainConfig, config_from_dict
from calq_train.data import Normalisation
from calq_train.model import build_from_spec

CHECKPOINT_FORMAT = "calq-train-checkpoint"
CHECKPOINT_VERSION = 1
REQUIRED_KEYS = ("model", "model_spec", "normalisation", "config", "data", "epoch")


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to ``path`` atomically (temporary sibling, fsync, rename)."""
    p = Path(path)
    try:
        with atomic_path(p) as tmp:
            torch.save(obj, tmp)
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot write checkpoint ({exc.strerror or exc})") from exc


def checksum_path(path: str | Path) -> Path:
    """``X.pt.sha256`` beside the checkpoint ``X.pt``."""
    p = Path(path)
    return p.with_name(p.name + ".sha256")


def checkpoint_bytes(obj: Any) -> bytes:
    """The bytes ``torch.save`` writes for ``obj``."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def checksum_text(name: str, digest: str) -> str:
    """The checksum file's line (``sha256sum`` format) of the file ``name``."""
    return f"{digest}  {name}\n"


def write_checksum(path: str | Path) -> None:
    """Write ``path``'s SHA-256 to its checksum file (atomically)."""
    p = Path(path)
    try:
        atomic_write_text(checksum_path(p), checksum_text(p.name, sha256_file(p)))
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot write its checksum ({exc.strerror or exc})") from exc


def stored_checksum(path: str | Path) -> str | None:
    """The SHA-256 that ``path``'s checksum file records; None when there is none.
    CheckpointError when it is unreadable."""
    side = checksum_path(path)
    if not side.is_file():
        return None
    try:
        return side.read_text(encoding="utf-8").split()[0]
    except (OSError, IndexError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{side}: unreadable checksum file ({exc})") from None


def verify_checksum(path: str | Path) -> None:
    """CheckpointError when ``path`` differs from its checksum file (none: nothing to check)
    and from the hash a pending commit lists for it."""
    p = Path(path)
    stored = stored_checksum(p)
    if stored is None:
        return
    try:
        actual = sha256_file(p)
    except OSError as exc:
        raise CheckpointError(f"{p}: unreadable checkpoint ({exc.strerror or exc})") from None
    if actual not in (stored, pending_sha256(p.parent, p.name)):
        raise CheckpointError(
            f"{p}: damaged checkpoint, its SHA-256 differs from {checksum_path(p).name} (if a "
            "fit was killed while writing it, fit --resume repairs it)"
        )


def save_checkpoint(obj: Any, path: str | Path) -> None:
    """Write the checkpoint ``obj`` to ``path`` and its checksum file, as one unit, holding
    the folder's lock (a fit running there: LockError; no other writer can be mid-commit)."""
    p = Path(path)
    data = checkpoint_bytes(obj)
    digest = sha256_bytes(data)
    files = [(p.name, data), (checksum_path(p).name, checksum_text(p.name, digest).encode())]
    try:
        with folder_lock(p.parent, "checkpoint folder"):
            commit_files(p.parent, files)
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot write checkpoint ({exc.strerror or exc})") from exc


def load_checkpoint(path: str | Path, *, verify: bool = True) -> dict[str, Any]:
    """Load and check a checkpoint written by :func:`fit`; CheckpointError if it is not one,
    or (``verify``) when it differs from its checksum file."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: checkpoint not found")
    if verify:
        verify_checksum(p)
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not a checkpoint
        kind = type(exc).__name__
        raise CheckpointError(
            f"{p}: not a CalQNet checkpoint (unreadable by torch: {kind})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not a CalQNet checkpoint (no {CHECKPOINT_FORMAT!r} marker)")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {ckpt.get('format_version')!r}, "
            f"expected {CHECKPOINT_VERSION}"
        )
    for key in REQUIRED_KEYS:
        if key not in ckpt:
            raise CheckpointError(f"{p}: checkpoint lacks {key!r}")
    return ckpt


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint") -> PixelModel:
    """The network of a loaded checkpoint (its ``model_spec`` names the arch; one without is
    a calqnet), in eval mode on CPU."""
    stored = ckpt["model_spec"]
    arch = stored.get("arch", "calqnet") if isinstance(stored, dict) else "calqnet"
    try:
        spec = ModelSpec.from_dict(ckpt["model_spec"])
        norm = Normalisation.from_dict(ckpt["normalisation"])
        model = build_from_spec(spec, norm.mean, norm.std)
        model.load_state_dict(ckpt["model"])
    except (KeyError, TypeError, RuntimeError, ConfigError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path}: model weights do not fit {arch} ({first})") from None
    return model.eval()


def labels_of(ckpt: Mapping[str, Any]) -> tuple[str, ...]:
    """The labels a checkpoint's network predicts, in output order (none stored: wode)."""
    return tuple(ckpt.get("labels") or ("wode",))


def per_label(value: Any, labels: tuple[str, ...]) -> dict[str, float] | None:
    """A stored per-label value as ``{label: float}``: a mapping as it is, a single number
    (an old WODE checkpoint's sigma) for the one label; None when nothing is stored."""
    if value is None:
        return None
    if isinstance(value, Mapping):
        return {str(k): float(v) for k, v in value.items()}
    return {labels[0]: float(value)}


def thresholds_of(ckpt: Mapping[str, Any]) -> dict[str, float]:
    """``{label: threshold}`` the network's outputs are multiplied by (none stored: 1.0)."""
    stored = ckpt.get("label_thresholds") or {}
    return {k: float(stored.get(k, 1.0)) for k in labels_of(ckpt)}


def tolerances_of(
    ckpt: Mapping[str, Any], overrides: Mapping[str, float | None] | None = None
) -> dict[str, float]:
    """The user's tolerance per label of the checkpoint (label units): ``overrides`` (None
    values ignored), else the stored ``tolerances``, else :data:`DEFAULT_TOLERANCES`."""
    stored = ckpt.get("tolerances") or {}
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    out = {}
    for k in labels_of(ckpt):
        out[k] = float(given.get(k, stored.get(k, DEFAULT_TOLERANCES.get(k, math.nan))))
        if not (math.isfinite(out[k]) and out[k] > 0):
            raise ConfigError(f"tolerance of {k}: expected a positive number, got {out[k]}")
    return out


def update_checkpoint(path: str | Path, **values: Any) -> None:
    """Set top-level metadata of a checkpoint file in place, atomically."""
    ckpt = load_checkpoint(path)
    ckpt.update(values)
    save_checkpoint(ckpt, path)


def resume_config(run_dir: str | Path) -> TrainConfig | None:
    """The config stored in ``run_dir/last.pt`` (the base for ``fit --resume``; None when there
    is none). Read from the committed bytes, even those a killed fit left staged, and not
    verified: ``fit --resume`` repairs the run and checks it before it continues."""
    path = committed_path(Path(run_dir), "last.pt")
    if not path.is_file():
        return None
    return config_from_dict(load_checkpoint(path, verify=False)["config"], "last.pt")


def rectify_settings(info: DatasetInfo) -> dict[str, Any]:
    """What ``check`` needs of the training shards to prepare a live pair exactly like the
    samples, as the checkpoint stores it: calibration JSON, output size ``[w, h]``,
    rectification alpha and method, d_thr, and the geometry with a drift dataset's fixed
    crop."""
    spec = info.rectification
    return {
        "calibration": info.calibration_json,
        "output_size": list(info.output_size),
        "alpha": spec.alpha,
        "method": spec.method,
        "image_shape": list(info.image_shape),
        "d_thr": list(info.d_thr),
        "delta_thr": info.delta_thr,
        "pipeline_name": info.pipeline_name,
        "geometry": info.geometry,
        "crop": None if info.crop is None else list(info.crop),
        "source_kind": info.source_kind,
    }


def datasets_of(ckpt: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The datasets a checkpoint was trained on (:mod:`calq_train.datasets`): its
    ``data["datasets"]``, or, for a checkpoint of before it (one dataset), ``data`` itself
    with weight 1."""
    data = ckpt.get("data") or {}
    stored = data.get("datasets")
    if stored:
        return [dict(d) for d in stored]
    return [{**{k: v for k, v in data.items() if k != "datasets"}, "weight": 1.0}]

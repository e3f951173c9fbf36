"""CalQNet checkpoints: the atomic save, the checked load, the model and the data fields.

A checkpoint is a ``torch.save`` dict marked ``format: calq-train-checkpoint`` (version 1)
holding the weights (``model``), ``model_spec``, ``normalisation``, the training ``config``,
``data`` (what the shards were and how their pairs were rectified, so that ``check`` can
prepare a live pair exactly like the samples: :func:`rectify_settings`), the ``epoch``, and
the optimiser, scheduler, scaler and RNG states that ``fit --resume`` continues from.

Beside each checkpoint ``X.pt`` lies ``X.pt.sha256`` (``sha256sum`` format): the SHA-256 of the
file, written after it. :func:`load_checkpoint` compares the two, so a flipped bit anywhere in
the weights is caught before the network is used.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from calq_common.atomic import atomic_path, atomic_write_text
from calq_common.errors import CheckpointError, ConfigError
from calq_train.config import TrainConfig, config_from_dict
from calq_train.data import Normalisation
from calq_train.model import CalQNet, ModelSpec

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


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


def write_checksum(path: str | Path) -> None:
    """Write ``path``'s SHA-256 to its checksum file (atomically)."""
    p = Path(path)
    try:
        atomic_write_text(checksum_path(p), f"{_file_sha256(p)}  {p.name}\n")
    except OSError as exc:
        raise CheckpointError(f"{p}: cannot write its checksum ({exc.strerror or exc})") from exc


def verify_checksum(path: str | Path) -> None:
    """CheckpointError when ``path`` differs from its checksum file (none: nothing to check)."""
    p = Path(path)
    side = checksum_path(p)
    if not side.is_file():
        return
    try:
        stored = side.read_text(encoding="utf-8").split()[0]
        actual = _file_sha256(p)
    except (OSError, IndexError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{side}: unreadable checksum file ({exc})") from None
    if stored != actual:
        raise CheckpointError(
            f"{p}: damaged checkpoint, its SHA-256 differs from {side.name} (if a fit was "
            "killed while writing it, fit --resume repairs it)"
        )


def save_checkpoint(obj: Any, path: str | Path) -> None:
    """:func:`atomic_torch_save`, then the checksum file beside it."""
    atomic_torch_save(obj, path)
    write_checksum(path)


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


def model_from_checkpoint(ckpt: dict[str, Any], path: str | Path = "checkpoint") -> CalQNet:
    """The CalQNet of a loaded checkpoint, in eval mode on CPU."""
    try:
        spec = ModelSpec.from_dict(ckpt["model_spec"])
        norm = Normalisation.from_dict(ckpt["normalisation"])
        model = CalQNet(spec, norm.mean, norm.std)
        model.load_state_dict(ckpt["model"])
    except (KeyError, TypeError, RuntimeError, ConfigError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"{path}: model weights do not fit CalQNet ({first})") from None
    return model.eval()


def update_checkpoint(path: str | Path, **values: Any) -> None:
    """Set top-level metadata of a checkpoint file in place, atomically."""
    ckpt = load_checkpoint(path)
    ckpt.update(values)
    save_checkpoint(ckpt, path)


def resume_config(run_dir: str | Path) -> TrainConfig:
    """The config stored in ``run_dir/last.pt`` (the base for ``fit --resume``)."""
    return config_from_dict(load_checkpoint(Path(run_dir) / "last.pt")["config"], "last.pt")


def rectify_settings(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """The shard attributes ``check`` needs to prepare a live pair exactly like the samples:
    calibration JSON, output size ``[w, h]``, rectification alpha and method, d_thr."""
    try:
        pipeline = json.loads(attrs.get("pipeline", "{}"))
    except (TypeError, ValueError):
        pipeline = {}
    H, W, C = attrs["image_shape"]
    return {
        "calibration": attrs["calibration"],
        "output_size": list(attrs.get("output_size") or [W, H]),
        "alpha": float(pipeline.get("alpha", 0.0)),
        "method": str(pipeline.get("method", "fast")),
        "image_shape": [int(H), int(W), int(C)],
        "d_thr": list(attrs.get("d_thr", [])),
        "delta_thr": attrs.get("delta_thr"),
        "pipeline_name": pipeline.get("name"),
        "source_kind": (pipeline.get("source") or {}).get("kind"),
    }

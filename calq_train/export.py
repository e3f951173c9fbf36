"""Exporting a trained network (any ``arch``) to TorchScript or ONNX, checked against PyTorch.

The exported model takes ``left`` and ``right`` float32 (B, C, H, W) in pixel units (0..255),
normalises them itself (the statistics are baked in) and returns ``outputs`` (B, n_outputs),
one column per label of the checkpoint (``wode`` first). The batch size is free. The ONNX
graph of ``left-only`` has the one input ``left`` (the exporter drops the unused ``right``). After
writing, the file is loaded back (TorchScript by torch, ONNX by onnxruntime) and its output on
a fixed random pair must match PyTorch's within ``tolerance`` (1e-4).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from calq_common.atomic import atomic_path
from calq_common.errors import CheckpointError, ConfigError
from calq_train.archs.base import PixelModel
from calq_train.checkpoint import load_checkpoint, model_from_checkpoint

FORMATS = ("torchscript", "onnx")
TOLERANCE = 1e-4


@dataclass(frozen=True)
class ExportResult:
    """The written file, its format, and the largest |exported - PyTorch| on the check pair."""

    path: Path
    format: str
    max_abs_diff: float


def example_inputs(model: PixelModel, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """A fixed random pair (B, C, H, W) float32 in pixel units for tracing and checking."""
    w, h = model.spec.input_size
    g = torch.Generator().manual_seed(seed)
    shape = (batch, model.spec.in_channels, h, w)
    return tuple(torch.rand(shape, generator=g) * 255.0 for _ in range(2))


def _export_torchscript(
    model: PixelModel, inputs: tuple[torch.Tensor, ...], tmp: Path
) -> np.ndarray:
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(model, inputs, check_trace=False)
        traced.save(str(tmp))
        loaded = torch.jit.load(str(tmp), map_location="cpu")
    with torch.no_grad():
        # Another batch size than the trace's: the batch axis must stay free.
        check = tuple(torch.cat([x, x.flip(0)]) for x in inputs)
        return loaded(*check).numpy()


def _export_onnx(model: PixelModel, inputs: tuple[torch.Tensor, ...], tmp: Path) -> np.ndarray:
    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise ConfigError(
            "format onnx needs onnxruntime to check the export (pip install calq[onnx])"
        ) from exc
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            inputs,
            str(tmp),
            input_names=["left", "right"],
            output_names=["outputs"],
            dynamic_axes={"left": {0: "batch"}, "right": {0: "batch"}, "outputs": {0: "batch"}},
            opset_version=17,
            dynamo=False,
        )
    session = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
    left, right = (torch.cat([x, x.flip(0)]).numpy() for x in inputs)
    check = {"left": left, "right": right}
    # left-only ignores `right`, and the exporter drops an unused input from the graph.
    feed = {i.name: check[i.name] for i in session.get_inputs()}
    return session.run(["outputs"], feed)[0]


def export_model(
    checkpoint: str | Path, fmt: str, out: str | Path, tolerance: float = TOLERANCE
) -> ExportResult:
    """Write the checkpoint's model as ``fmt`` to ``out`` and check it against PyTorch.

    Raises ConfigError for an unknown format, CheckpointError when the checkpoint is not one
    or the exported model's output differs by more than ``tolerance``; nothing is left under
    ``out`` in either case.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    ckpt = load_checkpoint(checkpoint)
    return export_network(model_from_checkpoint(ckpt, checkpoint), fmt, out, tolerance)


def export_network(
    model: PixelModel, fmt: str, out: str | Path, tolerance: float = TOLERANCE
) -> ExportResult:
    """Write ``model`` (any arch, put in eval mode in float32) as ``fmt`` to ``out`` and check
    it against PyTorch; the errors of :func:`export_model`."""
    if fmt not in FORMATS:
        raise ConfigError(f"format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    model = model.float().eval()
    inputs = example_inputs(model)
    with torch.no_grad():
        reference = model(*(torch.cat([x, x.flip(0)]) for x in inputs)).numpy()
    path = Path(out)
    if not path.parent.is_dir():
        raise CheckpointError(f"{path.parent}: output folder not found")
    with atomic_path(path) as tmp:  # checked before it takes the final name
        if fmt == "torchscript":
            got = _export_torchscript(model, inputs, tmp)
        else:
            got = _export_onnx(model, inputs, tmp)
        diff = float(np.max(np.abs(np.asarray(got, dtype=np.float64) - reference)))
        if not diff <= tolerance:
            raise CheckpointError(
                f"{path}: exported {fmt} model differs from PyTorch by {diff:.3g} "
                f"(more than {tolerance:g})"
            )
    return ExportResult(path, fmt, diff)

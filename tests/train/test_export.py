"""Export to TorchScript and ONNX: the exported model reproduces PyTorch within 1e-4."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from train_support import trained_run

from calq_common.errors import CheckpointError, ConfigError
from calq_train.checkpoint import load_checkpoint, model_from_checkpoint
from calq_train.export import TOLERANCE, export_model


def _fresh_pair(batch: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(42)
    return tuple(torch.rand((batch, 1, 128, 128), generator=g) * 255 for _ in range(2))


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.load: still supported
def test_torchscript_round_trip(tmp_path_factory, tmp_path):
    ckpt = trained_run(tmp_path_factory) / "best.pt"
    r = export_model(ckpt, "torchscript", tmp_path / "calqnet.pt")
    assert r.max_abs_diff <= TOLERANCE and r.path.is_file()
    model = model_from_checkpoint(load_checkpoint(ckpt))
    scripted = torch.jit.load(str(r.path))
    left, right = _fresh_pair()
    with torch.no_grad():
        np.testing.assert_allclose(scripted(left, right), model(left, right), atol=1e-4)


def test_onnx_round_trip(tmp_path_factory, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    ckpt = trained_run(tmp_path_factory) / "best.pt"
    r = export_model(ckpt, "onnx", tmp_path / "calqnet.onnx")
    assert r.max_abs_diff <= TOLERANCE
    model = model_from_checkpoint(load_checkpoint(ckpt))
    session = ort.InferenceSession(str(r.path), providers=["CPUExecutionProvider"])
    left, right = _fresh_pair(batch=5)
    (got,) = session.run(["outputs"], {"left": left.numpy(), "right": right.numpy()})
    assert got.shape == (5, 1)
    with torch.no_grad():
        np.testing.assert_allclose(got, model(left, right).numpy(), atol=1e-4)
    assert not list(tmp_path.glob("*.tmp-*"))


def test_export_errors(tmp_path_factory, tmp_path):
    ckpt = trained_run(tmp_path_factory) / "best.pt"
    with pytest.raises(ConfigError, match="format"):
        export_model(ckpt, "tflite", tmp_path / "x")
    with pytest.raises(CheckpointError, match="output folder not found"):
        export_model(ckpt, "torchscript", tmp_path / "missing" / "x.pt")
    bad = tmp_path / "bad.pt"
    bad.write_text("no")
    with pytest.raises(CheckpointError, match="not a CalQNet checkpoint"):
        export_model(bad, "onnx", tmp_path / "x.onnx")

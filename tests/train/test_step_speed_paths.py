"""The speed paths of a training step (issue 27 section 2): the ``threads`` option is applied
for a fit and restored after it, channels-last memory gives the outputs and gradients of the
contiguous layout, prediction runs without autograd, and the fused Adam makes the update of
the foreach one. Behaviour only; the timings are bench/training_speed.py's."""

from __future__ import annotations

import pytest
import torch
from train_support import write_shards

from calq_common.errors import ConfigError
from calq_train.config import RESUMABLE_OVERRIDES, TrainConfig, config_diff, load_config
from calq_train.data import ShardDataset
from calq_train.fit import fit, intra_op_threads
from calq_train.loader import LoaderSpec, make_loader
from calq_train.loop import make_optimizer, predict
from calq_train.model import build_model


def test_threads_key_is_optional_validated_and_resumable():
    assert TrainConfig().threads is None
    assert load_config(None, {"threads": 1}).threads == 1
    with pytest.raises(ConfigError, match="threads"):
        load_config(None, {"threads": 0})
    assert "threads" in RESUMABLE_OVERRIDES
    assert config_diff(TrainConfig(), TrainConfig().replace(threads=1)) == []


def test_intra_op_threads_set_for_the_block_and_restored():
    before = torch.get_num_threads()
    with intra_op_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with intra_op_threads(None):
        assert torch.get_num_threads() == before


def test_fit_runs_with_the_threads_it_was_given(tmp_path, monkeypatch):
    root = write_shards(tmp_path / "data", {"train": 4, "test": 2}, seed=3)
    seen: list[int] = []
    import calq_train.fit as fit_module

    real = fit_module.train_epoch

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(fit_module, "train_epoch", spy)
    before = torch.get_num_threads()
    config = load_config(None, {"batch_size": 2, "workers": 0, "epochs": 1, "threads": 1})
    fit(root, tmp_path / "run", config, log=lambda s: None)
    assert seen == [1]
    assert torch.get_num_threads() == before


def test_channels_last_matches_contiguous_outputs_and_gradients():
    torch.manual_seed(0)
    model = build_model("calqnet", (128, 128))
    other = build_model("calqnet", (128, 128))
    other.load_state_dict(model.state_dict())
    other = other.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    model.eval()
    other.eval()
    x = torch.rand(2, 3, 128, 128) * 255
    x_cl = x.contiguous(memory_format=torch.channels_last)
    a = model(x, x.flip(0))
    b = other(x_cl, x_cl.flip(0))
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    a.sum().backward()
    b.sum().backward()
    for pa, pb in zip(model.parameters(), other.parameters(), strict=True):
        assert pa.grad is not None and pb.grad is not None
        scale = float(pa.grad.abs().max()) + 1e-12
        assert float((pa.grad - pb.grad).abs().max()) <= 1e-4 * scale


def test_predict_runs_without_autograd(tmp_path):
    root = write_shards(tmp_path / "data", {"train": 2, "test": 3}, seed=4)
    dataset = ShardDataset(root, "test")
    loader = make_loader(dataset, LoaderSpec(2, workers=0))
    model = build_model("calqnet", dataset.input_size, in_channels=dataset.channels)
    grads: list[bool] = []
    model.register_forward_hook(lambda m, i, out: grads.append(out.requires_grad))
    pos, pred, truth = predict(model, loader, torch.device("cpu"))
    assert pos.tolist() == [0, 1, 2] and pred.shape == truth.shape == (3, 1)
    assert grads and not any(grads)
    assert model.training  # restored


def test_fused_adam_makes_the_foreach_update():
    torch.manual_seed(0)
    a = build_model("calqnet", (128, 128))
    b = build_model("calqnet", (128, 128))
    b.load_state_dict(a.state_dict())
    opt_a, opt_b = (
        make_optimizer(a.parameters(), 1e-3),
        make_optimizer(b.parameters(), 1e-3, fused=True),
    )
    for _ in range(3):
        for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
            g = torch.randn_like(pa)
            pa.grad, pb.grad = g.clone(), g.clone()
        opt_a.step()
        opt_b.step()
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)

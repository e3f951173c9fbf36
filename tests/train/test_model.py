"""CalQNet: shapes, parameter counts, initialisation, the input-size limit, the spec."""

from __future__ import annotations

import math

import pytest
import torch

from calq_common.errors import ConfigError
from calq_train.archs import check_spec
from calq_train.archs.base import BACKBONE_FILTERS, ModelSpec, feature_map_size
from calq_train.archs.calqnet import CalQNet
from calq_train.model import build_from_spec, describe, parameter_count


def _expected_parameters(input_size: tuple[int, int], channels: int) -> int:
    """Count by hand: 7 blocks of two 3x3 convs, then 2F -> 512 -> 128 -> 1."""
    n, c_in = 0, channels
    for c_out in BACKBONE_FILTERS:
        n += (9 * c_in + 1) * c_out + (9 * c_out + 1) * c_out
        c_in = c_out
    fw, fh = input_size[0] // 128, input_size[1] // 128
    f = 2 * 128 * fw * fh
    return n + (f + 1) * 512 + (512 + 1) * 128 + (128 + 1) * 1


def test_smoke_forward_shape():
    model = CalQNet(ModelSpec((128, 128), 1)).eval()
    x = torch.rand(3, 1, 128, 128) * 255
    y = model(x, x.flip(0))
    assert y.shape == (3, 1)
    assert torch.isfinite(y).all()


@pytest.mark.parametrize(
    ("size", "channels", "golden"),
    [((696, 256), 3, 2_291_361), ((128, 128), 1, 1_111_137), ((348, 128), 3, 1_242_785)],
)
def test_parameter_count_golden(size, channels, golden):
    model = CalQNet(ModelSpec(size, channels))
    assert parameter_count(model) == golden == _expected_parameters(size, channels)
    assert f"{golden:,} parameters" in describe(model)


@pytest.mark.parametrize(
    ("size", "fmap"), [((696, 256), (5, 2)), ((1392, 512), (10, 4)), ((255, 128), (1, 1))]
)
def test_feature_map_size(size, fmap):
    assert feature_map_size(size) == fmap
    model = CalQNet(ModelSpec(size, 1))
    assert model.feature_size == 128 * fmap[0] * fmap[1]
    x = torch.zeros(1, 1, size[1], size[0])
    assert model.backbone(x).shape == (1, 128, fmap[1], fmap[0])


@pytest.mark.parametrize("size", [(127, 256), (696, 100), (64, 64)])
def test_input_too_small_is_a_config_error(size):
    spec = ModelSpec(size, 3)
    with pytest.raises(ConfigError, match="too small"):
        check_spec(spec)
    with pytest.raises(ConfigError, match="too small"):
        build_from_spec(spec)
    with pytest.raises(ConfigError, match="too small"):
        CalQNet(spec)
    with pytest.raises(ConfigError, match=f"{size[0]}x{size[1]}"):
        feature_map_size(size)


def test_xavier_uniform_init_and_zero_bias():
    torch.manual_seed(0)
    model = CalQNet(ModelSpec((128, 128), 3))
    layers = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d | torch.nn.Linear)]
    assert len(layers) == 14 + 3
    for m in layers:
        fan_in = m.weight[0].numel()
        fan_out = m.weight.shape[0] * m.weight[0, 0].numel()
        bound = math.sqrt(6.0 / (fan_in + fan_out))
        assert m.weight.abs().max() <= bound + 1e-7
        assert m.weight.abs().max() > 0.8 * bound  # really uniform over the bound, not smaller
        assert torch.all(m.bias == 0)


def test_branches_share_weights():
    """One backbone: swapping the images only permutes the concatenated features."""
    torch.manual_seed(0)
    model = CalQNet(ModelSpec((128, 128), 1)).eval()
    a, b = torch.rand(2, 1, 128, 128) * 255, torch.rand(2, 1, 128, 128) * 255
    fa, fb = model.features(a), model.features(b)
    with torch.no_grad():
        y = model(a, b)
        direct = model.head(torch.cat([fa, fb], dim=1))
    assert torch.allclose(y, direct, atol=1e-6)
    assert sum(isinstance(m, torch.nn.Conv2d) for m in model.modules()) == 14


def test_normalisation_is_inside_the_network():
    torch.manual_seed(0)
    ref = CalQNet(ModelSpec((128, 128), 1), mean=[0.0], std=[1.0]).eval()
    shifted = CalQNet(ModelSpec((128, 128), 1), mean=[100.0], std=[2.0]).eval()
    shifted.load_state_dict({**ref.state_dict(), "mean": shifted.mean, "std": shifted.std})
    x = torch.rand(2, 1, 128, 128) * 50
    with torch.no_grad():
        assert torch.allclose(shifted(x * 2 + 100, x * 2 + 100), ref(x, x), atol=1e-5)
    with pytest.raises(ConfigError, match="normalisation"):
        CalQNet(ModelSpec((128, 128), 3), mean=[0.0], std=[1.0])


def test_spec_round_trip_and_bad_channels():
    spec = ModelSpec((348, 128), 3, 0.25, "correlation", 3)
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    with pytest.raises(ConfigError, match="in_channels"):
        ModelSpec((128, 128), 2)
    with pytest.raises(ConfigError, match="n_outputs"):
        ModelSpec((128, 128), 1, n_outputs=0)


def test_a_spec_stored_before_arch_is_a_one_output_calqnet():
    spec = ModelSpec.from_dict({"input_size": [348, 128], "in_channels": 3, "dropout": 0.5})
    assert spec == ModelSpec((348, 128), 3, 0.5, "calqnet", 1)


def test_more_outputs_change_only_the_last_layer():
    """``n_outputs`` widens the last dense layer; the one-output weights keep their names
    and shapes (checkpoints written before multi-label outputs still load)."""
    one = CalQNet(ModelSpec((128, 128), 1)).state_dict()
    three = CalQNet(ModelSpec((128, 128), 1, n_outputs=3)).state_dict()
    assert one.keys() == three.keys()
    changed = {k for k in one if one[k].shape != three[k].shape}
    assert changed == {"head.5.weight", "head.5.bias"} and one["head.5.weight"].shape == (1, 128)
    assert three["head.5.weight"].shape == (3, 128)

"""Every ``arch``: shapes, a few training steps, export round trips, checkpoints, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_cli_train import assert_one_line_error, run_cli
from torch.nn import functional
from train_support import shifted_pair, trained_run, write_shards

from calq_check.check import check_pair
from calq_common.errors import ConfigError
from calq_common.images import write_image
from calq_train.archs import ARCHS
from calq_train.archs.calqnet import CalQNet
from calq_train.archs.correlation import correlation_volume
from calq_train.checkpoint import atomic_torch_save, load_checkpoint, model_from_checkpoint
from calq_train.config import load_config
from calq_train.distributed import Runtime
from calq_train.export import TOLERANCE, export_model, export_network
from calq_train.loop import TrainStep, train_step
from calq_train.model import build_model, parameter_count

SIZE = (128, 128)  # the smallest input of the paper backbone (7 max-pools)


def _pair(batch: int, channels: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shape = (batch, channels, SIZE[1], SIZE[0])
    return torch.rand(shape, generator=g) * 255, torch.rand(shape, generator=g) * 255


@pytest.mark.parametrize("arch", ARCHS)
def test_every_arch_maps_a_pair_batch_to_one_output_per_label(arch):
    torch.manual_seed(0)
    model = build_model(arch, SIZE, n_outputs=3, in_channels=1).eval()
    left, right = _pair(2)
    with torch.no_grad():
        y = model(left, right)
    assert y.shape == (2, 3) and torch.isfinite(y).all()
    assert model.spec.arch == arch and parameter_count(model) > 0


def test_unknown_arch_is_one_clear_error_naming_the_accepted_ones():
    with pytest.raises(ConfigError, match="arch: expected one of calqnet, left-only, corr"):
        build_model("resnet", SIZE)
    with pytest.raises(ConfigError, match="'siamese'"):
        load_config(None, {"arch": "siamese"})


def test_left_only_is_blind_to_the_right_image_and_early_fusion_is_not():
    torch.manual_seed(0)
    left, right = _pair(2)
    for arch, blind in (("left-only", True), ("early-fusion", False), ("correlation", False)):
        model = build_model(arch, SIZE, in_channels=1).eval()
        with torch.no_grad():
            same = torch.equal(model(left, right), model(left, right.flip(0)))
        assert same == blind, arch


@pytest.mark.parametrize("arch", ARCHS)
def test_every_arch_learns_a_fixed_batch(arch):
    """A few Adam steps through the training step of ``fit`` lower the loss."""
    torch.manual_seed(0)
    model = build_model(arch, SIZE, in_channels=1, dropout=0.0)
    rt = Runtime(torch.device("cpu"), 0, 1, False, False)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    step = TrainStep(model, optimizer, torch.amp.GradScaler("cuda", enabled=False), rt)
    left, right = _pair(4)
    y = torch.tensor([0.0, 0.5, 1.0, 1.5])
    losses = [float(train_step(step, left, right, y).detach()) for _ in range(6)]
    assert losses[-1] < 0.9 * losses[0], losses


def test_correlation_volume_is_the_dot_product_at_each_offset():
    torch.manual_seed(0)
    left, right = torch.randn(2, 3, 6, 11), torch.randn(2, 3, 6, 11)
    disparities = range(-2, 4)
    vol = correlation_volume(left, right, 2, disparities)
    assert vol.shape == (2, 5 * 6, 6, 11)
    padded = functional.pad(
        right, (3, 2, 2, 2)
    )  # columns x - d for d in -2..3, rows y + dy for |dy| <= 2
    for v, dy in enumerate(range(-2, 3)):
        for k, d in enumerate(disparities):
            expected = (left * padded[:, :, 2 + dy : 8 + dy, 3 - d : 14 - d]).sum(dim=1)
            torch.testing.assert_close(vol[:, v * 6 + k], expected)


def test_correlation_sees_a_vertical_shift_at_its_offset():
    """Right = left shifted 4 feature rows down: the volume peaks at dy = +4 and d = 0."""
    torch.manual_seed(0)
    feat = functional.normalize(torch.randn(1, 8, 20, 30), dim=1)
    right = torch.zeros_like(feat)
    right[:, :, 4:] = feat[:, :, :-4]
    vol = correlation_volume(feat[:, :, :12], right[:, :, :12], 8, range(-4, 14))
    mean = vol[0, :, :8, 5:25].mean(dim=(1, 2)).view(17, 18)  # rows whose match is inside
    dy, k = divmod(int(mean.argmax()), 18)
    assert (dy - 8, k - 4) == (4, 0) and float(mean.max()) == pytest.approx(1.0, abs=1e-5)


def test_centred_correlation_features_ignore_a_channel_offset():
    """The centred network's matching features are those of the backbone less each channel's
    mean over the image: a constant added to a channel of the backbone output changes nothing
    (the plain network's cosine is dominated by such offsets)."""
    torch.manual_seed(0)
    x = torch.rand(2, 3, 64, 96) * 255
    plain = build_model("correlation", (96, 64)).eval()
    centred = build_model("correlation-centred", (96, 64)).eval()
    centred.load_state_dict(plain.state_dict())
    last = centred.backbone[-1]
    with torch.no_grad():
        before = centred.features(x)
        plain_before = plain.features(x)
        offset = 5.0 * torch.arange(last.out_channels, dtype=torch.float32)
        for net in (centred, plain):
            net.backbone[-1].bias += offset
        # the offset cancels to float32 rounding of its own size (the order of the mean's sums
        # differs by CPU): a few units in the last place of the largest offset, not of 0
        atol = 8 * torch.finfo(torch.float32).eps * float(offset.max())
        torch.testing.assert_close(centred.features(x), before, atol=atol, rtol=1e-4)
        assert (plain.features(x) - plain_before).abs().max() > 0.1
    assert before.shape == (2, 32, 16, 24)


def _checkpoint_of(arch: str, tmp_path_factory, tmp_path) -> tuple:
    """The tiny trained run's best.pt with a fresh ``arch`` network in place of its model."""
    ckpt = load_checkpoint(trained_run(tmp_path_factory) / "best.pt")
    torch.manual_seed(1)
    spec = ckpt["model_spec"]
    model = build_model(arch, tuple(spec["input_size"]), in_channels=spec["in_channels"])
    ckpt.update(model_spec=model.spec.to_dict(), arch=arch, model=model.state_dict())
    ckpt["config"] = {**ckpt["config"], "arch": arch}
    path = tmp_path / f"{arch}.pt"
    atomic_torch_save(ckpt, path)
    return path, model.eval()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # torch.jit.load: still supported
@pytest.mark.parametrize("arch", ARCHS)
def test_every_arch_checkpoint_rebuilds_exports_and_checks(arch, tmp_path_factory, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    path, model = _checkpoint_of(arch, tmp_path_factory, tmp_path)
    loaded = model_from_checkpoint(load_checkpoint(path))
    assert type(loaded) is type(model) and loaded.spec == model.spec
    left, right = _pair(3, seed=5)
    with torch.no_grad():
        reference = model(left, right).numpy()
        np.testing.assert_array_equal(loaded(left, right).numpy(), reference)
    scripted = torch.jit.load(str(export_model(path, "torchscript", tmp_path / "m.pt").path))
    np.testing.assert_allclose(scripted(left, right).detach().numpy(), reference, atol=TOLERANCE)
    onnx = export_model(path, "onnx", tmp_path / "m.onnx")
    session = ort.InferenceSession(str(onnx.path), providers=["CPUExecutionProvider"])
    feed = {"left": left.numpy(), "right": right.numpy()}
    names = [i.name for i in session.get_inputs()]
    assert names == (["left"] if arch == "left-only" else ["left", "right"])
    (got,) = session.run(["outputs"], {n: feed[n] for n in names})
    np.testing.assert_allclose(got, reference, atol=TOLERANCE)
    rng = np.random.default_rng(3)
    raw = shifted_pair(rng, SIZE, 1, 2)
    files = [tmp_path / "l.png", tmp_path / "r.png"]
    for f, img in zip(files, raw, strict=True):
        write_image(f, img)
    result = check_pair(path, *files, None, "cpu")
    assert result.verdict in ("valid", "recalibrate", "uncertain")
    assert all(np.isfinite(j.median) for j in result.judgements)


def test_export_network_checks_many_outputs(tmp_path):
    torch.manual_seed(0)
    model = build_model("correlation", SIZE, n_outputs=2, in_channels=1)
    r = export_network(model, "onnx", tmp_path / "c.onnx")
    assert r.max_abs_diff <= TOLERANCE


def test_a_checkpoint_without_arch_is_a_calqnet(tmp_path_factory, tmp_path):
    ckpt = load_checkpoint(trained_run(tmp_path_factory) / "best.pt")
    ckpt.pop("arch", None)
    ckpt["model_spec"] = {k: v for k, v in ckpt["model_spec"].items() if k != "arch"}
    ckpt["config"] = {k: v for k, v in ckpt["config"].items() if k != "arch"}
    atomic_torch_save(ckpt, tmp_path / "old.pt")
    assert isinstance(model_from_checkpoint(load_checkpoint(tmp_path / "old.pt")), CalQNet)


def test_fit_arch_on_the_command_line(capsys, tmp_path):
    root = write_shards(tmp_path / "shards", {"train": 8, "test": 4}, seed=5)
    out = tmp_path / "run"
    common = ["fit", "--shards", root, "--out", out, "--batch-size", 4, "--workers", 0]
    code, stdout, err = run_cli(capsys, *common, "--epochs", 1, "--arch", "correlation")
    assert code == 0, err
    assert "correlation: input 128x128x1" in stdout and "best epoch 1" in stdout
    ckpt = load_checkpoint(out / "best.pt")
    assert ckpt["arch"] == ckpt["model_spec"]["arch"] == ckpt["config"]["arch"] == "correlation"
    code, _, err = run_cli(capsys, *common, "--epochs", 1, "--arch", "transformer")
    assert_one_line_error(code, err, "arch: expected one of calqnet, left-only", "transformer")
    code, _, err = run_cli(capsys, *common, "--epochs", 2, "--resume", "--arch", "calqnet")
    assert_one_line_error(code, err, "resume must keep the stored config; differs in arch")

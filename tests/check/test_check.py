"""``check``: live KITTI raw pairs prepared exactly like the generator's samples, verdicts."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT, KITTI_ROOT
from train_support import kitti_run

from calq_check.aggregate import Rule, StreamOptions
from calq_check.check import Predictor, check_pair
from calq_check.frames import folder_pairs
from calq_check.monitor import StreamSource, check_pairs
from calq_check.verdict import paper_verdict, tolerance_verdict
from calq_common.errors import CheckpointError, ImageError, SourceError
from calq_common.images import read_image
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.sample import make_sample
from calq_train.checkpoint import update_checkpoint

FRAMES = [f"00000000{n:02d}.png" for n in range(5, 10)]


def _raw(name: str) -> tuple:
    return (
        KITTI_EXTRACT / "image_02" / "data" / name,
        KITTI_EXTRACT / "image_03" / "data" / name,
    )


@pytest.fixture(scope="module")
def run(shared_data, tmp_path_factory):
    return kitti_run(tmp_path_factory)


def test_predictor_takes_the_settings_of_the_shards(run):
    p = Predictor.load(run / "best.pt")
    assert p.rectification == RectificationSpec((348, 128), 0.0, "fast")
    assert p.calibration == load_calibration(KITTI_CALIB)
    assert p.shard_channels == 3 and p.model.spec.input_size == (348, 128)
    assert p.sigma > 0 and p.sigmas == {"wode": p.sigma} and p.labels == ("wode",)


def test_live_pair_is_prepared_like_a_zero_disturbance_sample(run):
    p = Predictor.load(run / "best.pt")
    calib = load_calibration(KITTI_CALIB)
    left, right = (read_image(f) for f in _raw(FRAMES[0]))
    x_l, x_r = p.prepare(left, right, calib)
    sample = make_sample(left, right, calib, np.zeros(6), 0.05, RectificationSpec((348, 128)))
    np.testing.assert_array_equal(x_l, sample.left)
    np.testing.assert_array_equal(x_r, sample.right)


def test_a_drift_checkpoint_cuts_live_pairs_with_the_fixed_crop(run):
    """A drift-geometry dataset cuts every sample with one fixed crop (its ``drift_crop``):
    check must prepare live pairs with that crop, not with each pair's own validity crop."""
    import dataclasses

    from calq_datagen.geometry.drift_sample import make_drift_sample, plan_drift
    from calq_datagen.shards import DatasetInfo
    from calq_train.checkpoint import rectify_settings

    p = Predictor.load(run / "best.pt")
    calib = load_calibration(KITTI_CALIB)
    dplan = plan_drift(calib, RectificationSpec((348, 128)), 0.05, 1.5)
    attrs = {"calibration": calib.to_json(), "delta_thr": 1.0, "geometry": "drift"}
    info = DatasetInfo.from_attrs({**attrs, "drift_crop": list(dplan.crop)}, (128, 348, 3))
    settings = rectify_settings(info)
    assert settings["geometry"] == "drift" and settings["crop"] == list(dplan.crop)
    assert settings["output_size"] == [348, 128] and settings["image_shape"] == [128, 348, 3]
    assert rectify_settings(DatasetInfo.from_attrs(attrs, (128, 348, 3)))["crop"] is None
    drift = dataclasses.replace(p, crop=tuple(settings["crop"]))
    left, right = (read_image(f) for f in _raw(FRAMES[0]))
    x_l, _ = drift.prepare(left, right, calib)
    zero = make_drift_sample(dplan, left, right, np.zeros(6), np.zeros((512, 1392), np.float32))
    np.testing.assert_array_equal(x_l, zero.left)
    assert x_l.shape == p.prepare(left, right, calib)[0].shape
    assert not np.array_equal(x_l, p.prepare(left, right, calib)[0])  # another crop


def test_check_one_pair(run):
    paper = Rule("paper")
    result = check_pair(
        run / "best.pt", *_raw(FRAMES[0]), load_calibration(KITTI_CALIB), rule=paper
    )
    assert len(result.frames) == 1
    (name, (wode,)), (j,) = result.frames[0], result.judgements
    assert name == FRAMES[0] and np.isfinite(wode) and j.median == wode and j.tolerance is None
    sigma = j.sigma
    assert (
        result.verdict
        == paper_verdict(wode, sigma)
        == ("valid" if wode < 2 * sigma else "recalibrate")
    )
    default = check_pair(run / "best.pt", *_raw(FRAMES[0]))  # the trained rig's calibration
    (t,) = default.judgements
    assert t.median == pytest.approx(wode, abs=1e-6) and t.tolerance == 1.0
    assert default.verdict == tolerance_verdict(t.median, t.sigma, 1.0) == t.verdict


def test_check_a_folder_and_a_source(run, tmp_path):
    for side, cam in (("left", "image_02"), ("right", "image_03")):
        (tmp_path / side).mkdir()
        for name in FRAMES:
            shutil.copy(KITTI_EXTRACT / cam / "data" / name, tmp_path / side / name)
    every = StreamOptions(stop_at_decision=False)
    folder = check_pairs(run / "best.pt", StreamSource(tmp_path), options=every)
    values = np.array([w for _, (w,) in folder.frames])
    (j,) = folder.judgements
    assert len(values) == 5 and j.median == pytest.approx(float(np.median(values)))
    assert folder.verdict == tolerance_verdict(j.median, j.sigma, 1.0)
    single = check_pair(run / "best.pt", *_raw(FRAMES[2]))
    assert values[2] == pytest.approx(single.judgements[0].median, abs=1e-6)
    first3 = StreamOptions(stop_at_decision=False, max_frames=3)
    source = check_pairs(run / "best.pt", StreamSource(KITTI_ROOT, "kitti"), options=first3)
    assert [n.split("/")[-1] for n, _ in source.frames] == [f[:-4] for f in FRAMES[:3]]
    np.testing.assert_allclose([w for _, (w,) in source.frames], values[:3], atol=1e-6)
    assert source.to_dict()["labels"]["wode"]["verdict"] in ("valid", "recalibrate", "uncertain")


def test_errors(run, tmp_path):
    euroc = EUROC_V101 / "mav0" / "cam0" / "data" / "1403715274312143104.png"
    left, _ = _raw(FRAMES[0])
    with pytest.raises(ImageError, match=r"1403715274312143104.png: image is 752x480, .* 1392x512"):
        check_pair(run / "best.pt", left, euroc)
    with pytest.raises(CheckpointError, match="trained for a rig with 1392x512"):
        check_pair(run / "best.pt", left, left, load_calibration(EUROC_V101))
    (tmp_path / "left").mkdir()
    with pytest.raises(SourceError, match="right/ missing"):
        folder_pairs(tmp_path)
    no_sigma = tmp_path / "no_sigma.pt"
    shutil.copy(run / "best.pt", no_sigma)
    update_checkpoint(no_sigma, sigma=None)
    with pytest.raises(CheckpointError, match="no decision sigma"):
        Predictor.load(no_sigma)

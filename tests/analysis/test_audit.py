"""The leak audit on hand-made shard sets whose leaks are known: a label equal to a nuisance is
found, a label independent of the nuisances is not; version-1 shards (geometry recomputed)
and version-2 ones (per-sample R1, P1 and the harm labels stored); the CLI."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from train_support import pinhole_calibration

from calq_common.errors import ShardError
from calq_datagen.analysis.audit import (
    NUISANCES,
    audit_columns,
    audit_dataset,
    image_nuisances,
    paper_rectifications,
    read_audit_data,
    view_nuisances,
)
from calq_datagen.analysis.audit_models import fit_nuisances, poly2
from calq_datagen.cli import main
from calq_datagen.geometry.disturbance import rotation_xyz
from calq_datagen.geometry.transforms import stereo_rectify
from calq_datagen.shards import SampleRecord, ShardLayout, ShardReader, ShardWriter, shard_name

H, W = 16, 32
SIZE = (640, 320)  # raw size of the pinhole rig, so that rectification is non-trivial
N = 240
V2_DATASETS = ("R1", "R2", "P1", "P2", "misalignment_px", "depth_error")


def _attrs(split: str) -> dict:
    return {
        "calibration": pinhole_calibration(SIZE).to_json(),
        "d_thr": [0.05] * 6,
        "delta_thr": 1.0,
        "range_factor": 1.5,
        "seed": 0,
        "split": split,
        "output_size": [W, H],
        "pipeline": {"name": "audit-test", "alpha": 0.0},
    }


def _write(root, wode, brightness, d, split="train", per_shard=100):
    """Shards of ``len(wode)`` samples: flat grey images of ``brightness`` (with a black
    border column), disturbances ``d`` (n, 6)."""
    paths = []
    for k, a in enumerate(range(0, len(wode), per_shard)):
        idx = range(a, min(len(wode), a + per_shard))
        path = root / split / shard_name(k)
        layout = ShardLayout((H, W, 3))
        with ShardWriter(path, layout, capacity=len(idx), attrs=_attrs(split)) as w:
            for i in idx:
                img = np.full((H, W, 3), int(brightness[i]), np.uint8)
                img[:, 0] = 0
                w.append(
                    SampleRecord(
                        left=img,
                        right=img,
                        wode=float(wode[i]),
                        delta=float(wode[i]),
                        disturbance=d[i],
                        weights=np.zeros(6),
                        crop=(0, 0, SIZE[0], SIZE[1]),
                        frame=f"f{i}",
                        sample_index=i,
                    )
                )
        paths.append(path)
    return paths


def _inputs(seed=0, n=N):
    rng = np.random.default_rng(seed)
    d = rng.uniform(-0.075, 0.075, (n, 6))
    brightness = rng.integers(40, 200, n)
    return rng, d, brightness


def test_view_nuisances_of_a_known_rotation():
    R_ref = rotation_xyz(0.01, -0.02, 0.03)
    rel = rotation_xyz(np.radians(2.0), 0.0, 0.0)
    P1 = np.array([[700.0, 0, 300, 0], [0, 700, 150, 0], [0, 0, 1, 0]])
    v = view_nuisances(np.stack([rel @ R_ref, R_ref]), np.stack([P1, P1]), R_ref)
    np.testing.assert_allclose(v["view_rotation_deg"], [2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(v["tilt_deg"], [2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(v["pan_deg"], [0.0, 0.0], atol=1e-9)
    assert v["focal_px"].tolist() == [700.0, 700.0]
    assert v["principal_y_px"].tolist() == [150.0, 150.0]


def test_image_nuisances():
    left = np.full((2, 4, 5, 3), 100, np.uint8)
    left[0, :, 0] = 0  # one black column of five
    left[1, 0, 0, 0] = 0  # one channel of one pixel: not border
    right = np.full_like(left, 50)
    v = image_nuisances(left, right)
    np.testing.assert_allclose(v["border_fraction"], [0.1, 0.0])
    np.testing.assert_allclose(v["brightness"], [80.0, 100 - 100 / 60])


def test_paper_rectifications_match_stereo_rectify():
    calib = pinhole_calibration(SIZE)
    R1, P1 = paper_rectifications(calib, np.zeros((2, 6)), 0.0)
    rect = stereo_rectify(calib, 0.0)
    np.testing.assert_allclose(R1[1], rect.R1)
    np.testing.assert_allclose(P1[0], rect.P1)


def test_fit_recovers_a_function_and_not_noise():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(300, 4))
    assert poly2(X).shape == (300, 4 + 10)
    f = fit_nuisances(X, X[:, 0] * X[:, 1] + 0.05 * rng.normal(size=300))
    assert f.best == "ridge" and f.sigma < 0.2 * f.spread
    g = fit_nuisances(X, rng.normal(size=300))
    assert g.sigma > 0.95 * g.spread
    h = fit_nuisances(X[:6], X[:6, 0])
    assert h.n == 6 and np.isnan(h.sigma)


def test_a_label_equal_to_the_brightness_is_a_leak(tmp_path):
    _, d, brightness = _inputs()
    _write(tmp_path, brightness / 100.0, brightness, d)
    report = audit_dataset(tmp_path)
    wode = report.labels["wode"]
    bright = next(s for s in report.nuisances if s.name == "brightness")
    assert bright.spearman["wode"].r > 0.99
    assert wode.strongest == "brightness" and wode.leak
    assert wode.fit.sigma < 0.2 * wode.fit.spread
    assert wode.correlated and wode.verdict.startswith("leak: |r| 1.00 with brightness (>= 0.1")


def test_a_label_equal_to_the_focal_length_is_a_leak(tmp_path):
    """Version 1: R1', P1' recomputed from the stored disturbance (paper geometry)."""
    _, d, brightness = _inputs(1)
    _, P1 = paper_rectifications(pinhole_calibration(SIZE), d, 0.0)
    _write(tmp_path, P1[:, 0, 0] / 1000.0, brightness, d)
    report = audit_dataset(tmp_path)
    focal = next(s for s in report.nuisances if s.name == "focal_px")
    assert focal.spearman["wode"].r == pytest.approx(1.0)
    assert report.labels["wode"].leak
    assert report.labels["wode"].fit.sigma < 0.3 * report.labels["wode"].fit.spread
    view = next(s for s in report.nuisances if s.name == "view_rotation_deg")
    assert 0.5 < view.median < 15.0  # disturbances of up to 0.075 rad tilt the view


def test_independent_labels_show_no_leak(tmp_path):
    rng, d, brightness = _inputs(2, n=400)
    _write(tmp_path, rng.uniform(0, 2, 400), brightness, d)
    report = audit_dataset(tmp_path)
    wode = report.labels["wode"]
    assert not wode.leak, wode.verdict
    assert wode.verdict.startswith("no leak found")
    assert wode.fit.sigma > 0.9 * wode.fit.spread
    assert all(c is None or abs(c.r) < 0.2 for s in report.nuisances for c in s.spearman.values())
    border = next(s for s in report.nuisances if s.name == "border_fraction")
    assert border.minimum == border.maximum == pytest.approx(1 / W)


def _add_v2(path, R1, P1, misalignment, geometry="paper"):
    """Add schema-2 datasets and attrs to a shard written by today's writer."""
    n = len(misalignment)
    with h5py.File(path, "r+") as f:
        for name, value in (("R1", R1), ("R2", R1), ("P1", P1), ("P2", P1)):
            if name not in f:
                f.create_dataset(name, data=value)
        for name, value in (("misalignment_px", misalignment), ("depth_error", np.zeros(n))):
            if name not in f:
                f.create_dataset(name, data=np.asarray(value, np.float64))
        f.attrs["geometry"] = geometry
        f.attrs["labels"] = json.dumps(["wode", "misalignment_px", "depth_error"])


@pytest.fixture
def v2_reader(monkeypatch):
    """Today's reader returns no schema-2 datasets: let it return them as the new one does."""
    labels = ShardReader.labels

    def with_v2(self):
        out = labels(self)
        f = self._h5()
        for name in V2_DATASETS:
            if name in f and name not in out:
                out[name] = f[name][()]
        return out

    monkeypatch.setattr(ShardReader, "labels", with_v2)


def test_version2_uses_the_stored_rectification_and_harm_labels(tmp_path, v2_reader):
    rng, d, brightness = _inputs(4)
    focal = rng.uniform(600, 900, N)
    R1 = np.stack([rotation_xyz(0.0, float(b), 0.0) for b in rng.uniform(-0.1, 0.1, N)])
    P1 = np.zeros((N, 3, 4))
    P1[:, 0, 0], P1[:, 1, 1], P1[:, 2, 2] = focal, focal, 1.0
    paths = _write(tmp_path, rng.uniform(0, 2, N), brightness, d)
    for k, path in enumerate(paths):
        sl = slice(100 * k, 100 * k + 100)
        _add_v2(path, R1[sl], P1[sl], focal[sl] / 100.0)
    data = read_audit_data(tmp_path)
    np.testing.assert_allclose(data.nuisances["focal_px"], focal)
    assert list(data.labels) == ["wode", "misalignment_px", "depth_error"]
    report = audit_columns(data)
    assert report.labels["misalignment_px"].leak
    assert report.labels["misalignment_px"].strongest == "focal_px"
    assert not report.labels["wode"].leak
    zero = report.labels["depth_error"]
    assert zero.strongest is None and zero.fit.spread == 0.0


def test_drift_geometry_without_stored_rectification_has_a_fixed_view(tmp_path, v2_reader):
    rng, d, brightness = _inputs(5)
    paths = _write(tmp_path, rng.uniform(0, 2, N), brightness, d)
    for path in paths:
        with h5py.File(path, "r+") as f:
            f.attrs["geometry"] = "drift"
    data = read_audit_data(tmp_path)
    assert data.geometry == "drift"
    assert np.ptp(data.nuisances["focal_px"]) == 0
    np.testing.assert_allclose(data.nuisances["view_rotation_deg"], 0.0, atol=1e-9)
    report = audit_columns(data)
    focal = next(s for s in report.nuisances if s.name == "focal_px")
    assert focal.spearman["wode"] is None


def test_split_selection_and_errors(tmp_path):
    rng, d, brightness = _inputs(6, n=40)
    _write(tmp_path, rng.uniform(0, 2, 30), brightness, d, split="train")
    _write(tmp_path, rng.uniform(0, 2, 10), brightness, d, split="test")
    assert read_audit_data(tmp_path).n == 40
    assert read_audit_data(tmp_path, "test").n == 10
    with pytest.raises(ShardError, match="unknown split"):
        read_audit_data(tmp_path, "nope")
    with pytest.raises(ShardError, match="no shards found in split 'seen'"):
        read_audit_data(tmp_path, "seen")
    with pytest.raises(ShardError, match="no such dataset folder"):
        read_audit_data(tmp_path / "missing")


def _run(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def test_cli_text_json_and_plot(tmp_path, capsys):
    _, d, brightness = _inputs(7)
    _write(tmp_path / "ds", brightness / 100.0, brightness, d)
    code, out, _ = _run(capsys, "audit", "--shards", tmp_path / "ds", "--plot", tmp_path / "a.png")
    assert code == 0
    assert "view_rotation_deg" in out and "r wode" in out
    lines = out.splitlines()
    assert lines[1].startswith("wode: leak: |r| 1.00 with brightness")  # the verdict first
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, _ = _run(capsys, "audit", "--shards", tmp_path / "ds", "--json", "--split", "train")
    doc = json.loads(out)
    assert code == 0 and doc["n"] == N and doc["split"] == "train"
    assert set(doc["nuisances"]) == set(NUISANCES)
    assert doc["nuisances"]["brightness"]["spearman"]["wode"]["r"] > 0.99
    assert doc["nuisances"]["focal_px"]["median"] > 0
    assert doc["fits"]["wode"]["leak"] is True


@pytest.mark.parametrize(
    "where, extra, message",
    [
        ("missing", (), "no such dataset folder"),
        ("empty", (), "no shards found"),
        ("ds", ("--split", "bogus"), "'bogus' is not one of 'train'"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, capsys, where, extra, message):
    (tmp_path / "empty").mkdir()
    _, d, brightness = _inputs(8, n=12)
    _write(tmp_path / "ds", np.zeros(12), brightness, d)
    code, out, err = _run(capsys, "audit", "--shards", tmp_path / where, *extra)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err


def test_the_verdict_names_its_trigger_first():
    from calq_datagen.analysis.audit import LabelAudit, RankCorrelation
    from calq_datagen.analysis.audit_models import NuisanceFit

    fit = NuisanceFit(n=200, spread=1.0, ridge_sigma=0.5, knn_sigma=0.6, ridge_penalty=1, knn_k=5)
    weak = RankCorrelation(r=0.05, p=0.4, n=200)
    by_fit = LabelAudit("wode", fit, "crop_scale", weak)
    assert by_fit.predicted and not by_fit.correlated
    assert by_fit.verdict == (
        "leak: sigma from nuisances 0.5 vs spread 1 (below 0.9 x spread, ridge); "
        "max |r| 0.05 with crop_scale"
    )
    loose = NuisanceFit(
        n=200, spread=1.0, ridge_sigma=0.99, knn_sigma=1.0, ridge_penalty=1, knn_k=5
    )
    strong = RankCorrelation(r=-0.4, p=1e-9, n=200)
    by_r = LabelAudit("wode", loose, "brightness", strong)
    assert by_r.correlated and not by_r.predicted
    assert by_r.verdict.startswith("leak: |r| 0.40 with brightness (>= 0.1, p 1e-09); sigma")
    none = LabelAudit("wode", loose, "brightness", weak)
    assert none.verdict.startswith("no leak found (sigma from nuisances 0.99")

"""Per-DoF sweeps: grid, result, CSV, figures, correlation; the behaviour on the real pairs."""

from __future__ import annotations

import io

import numpy as np
import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT
from scipy.stats import spearmanr

from calq_common.errors import ConfigError, ImageError
from calq_datagen.analysis.correlation import TableError, correlate, read_table
from calq_datagen.analysis.sweep import (
    CSV_COLUMNS,
    DOF_NAMES,
    SweepResult,
    SweepSpec,
    sweep,
    sweep_grid,
)
from calq_datagen.analysis.sweep_io import save_sweep, sweep_figures, write_sweep_csv

STEPS = 7  # a reduced sweep: +-1.5, +-1, +-0.5, 0 times d_thr


# -- the grid ------------------------------------------------------------------------------


def test_grid_is_symmetric_and_holds_zero():
    g = sweep_grid(31, 1.5)
    assert g.shape == (31,)
    assert g[0] == -1.5 and g[-1] == 1.5 and g[15] == 0.0
    assert np.all(np.diff(g) > 0)
    np.testing.assert_allclose(g, -g[::-1], atol=1e-15)
    np.testing.assert_allclose(sweep_grid(5, 1.0), [-1, -0.5, 0, 0.5, 1])


@pytest.mark.parametrize("steps", [0, 1, 2, 4, 30, 3.5])
def test_grid_rejects_steps_without_zero(steps):
    with pytest.raises(ConfigError, match="steps"):
        sweep_grid(steps, 1.5)


@pytest.mark.parametrize("factor", [0.0, -1.0, float("nan"), float("inf")])
def test_grid_rejects_bad_range(factor):
    with pytest.raises(ConfigError, match="range"):
        sweep_grid(5, factor)


# -- a synthetic result: CSV and figures without computing anything --------------------------


def _synthetic_result(steps: int = 5, nan_at_edges: bool = True) -> SweepResult:
    g = sweep_grid(steps, 1.5)
    d_thr = np.full(6, 0.05)
    dof, d, wode, e_epi, matches = [], [], [], [], []
    for i, name in enumerate(DOF_NAMES):
        for v in g:
            dof.append(name)
            d.append(v * d_thr[i])
            wode.append(abs(v) * (i + 1) / 6)
            e_epi.append(0.3 + abs(v) * i)
            matches.append(int(900 - 100 * abs(v) * i))
    e = np.array(e_epi)
    if nan_at_edges:
        e[[5 * steps - 1, 4 * steps]] = np.nan  # gamma and alpha at the extremes
    return SweepResult(
        dof=tuple(dof),
        d=np.array(d),
        wode=np.array(wode),
        e_epi=e,
        matches=np.array(matches),
        d_thr=d_thr,
        range_factor=1.5,
        output_size=(696, 256),
    )


def test_result_curves_and_rows():
    r = _synthetic_result()
    assert len(r) == 30 and r.steps == 5
    c = r.curve("beta")
    assert c.unit == "rad" and c.dof == "beta"
    np.testing.assert_allclose(c.d_norm, [-1.5, -0.75, 0, 0.75, 1.5])
    assert r.curve("y").unit == "m"
    rows = r.rows()
    assert len(rows) == 30 and set(rows[0]) == set(CSV_COLUMNS)
    with pytest.raises(KeyError, match="theta"):
        r.curve("theta")


def test_csv_schema_and_round_trip():
    r = _synthetic_result()
    buf = io.StringIO()
    write_sweep_csv(r, buf)
    lines = buf.getvalue().splitlines()
    assert lines[0] == "dof,d,wode,e_epi,matches"
    assert len(lines) == 1 + 6 * 5
    buf.seek(0)
    table = read_table(buf)
    assert list(table) == list(CSV_COLUMNS)
    assert table["dof"] == list(r.dof)
    np.testing.assert_array_equal(np.array(table["d"], float), r.d)  # exact (repr)
    np.testing.assert_array_equal(np.array(table["wode"], float), r.wode)
    e = np.array(table["e_epi"], float)
    np.testing.assert_array_equal(np.isnan(e), np.isnan(r.e_epi))
    assert sum(cell == "nan" for cell in table["e_epi"]) == 2
    np.testing.assert_array_equal(np.array(table["matches"], int), r.matches)


def _legend_texts(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def test_figures_have_units_legends_and_nan_marks():
    r = _synthetic_result()
    figs = sweep_figures(r, title="synthetic")
    assert set(figs) == {"wode", "e_epi", "matches"}
    for key, fig in figs.items():
        trans, rot = fig.axes[:2]
        assert trans.get_xlabel().endswith("(m)") and rot.get_xlabel().endswith("(rad)")
        ylabel = trans.get_ylabel()
        unit = {"wode": "dimensionless", "e_epi": "px at 696x256", "matches": "count"}[key]
        assert unit in ylabel
        names_t = [t.split()[0] for t in _legend_texts(trans)]
        names_r = [t.split()[0] for t in _legend_texts(rot)]
        assert names_t[:3] == ["x", "y", "z"]
        assert names_r[:3] == ["alpha", "beta", "gamma"]
        # The normalised top axis d_i / d_thr.
        tops = [t for ax in (trans, rot) for t in ax.child_axes if "d_thr" in t.get_xlabel()]
        assert len(tops) == 2
        assert fig.get_suptitle().endswith("synthetic")
    e_trans, e_rot = figs["e_epi"].axes[:2]
    assert e_trans.get_yscale() == "log"
    # Rotation panel: the two NaN steps are drawn as crosses, with a legend entry.
    assert any("NaN" in t for t in _legend_texts(e_rot))
    crosses = [ln for ln in e_rot.get_lines() if ln.get_marker() == "x"]
    assert sum(len(ln.get_xdata()) for ln in crosses) == 2
    # Six curves per figure, one colour each.
    colours = [ln.get_color() for ax in figs["wode"].axes[:2] for ln in ax.get_lines()]
    assert len({c for c in colours if c != "0.5"}) == 6


def test_figures_survive_all_nan():
    r = _synthetic_result()
    r = SweepResult(**{**r.__dict__, "e_epi": np.full(len(r), np.nan)})
    figs = sweep_figures(r)
    assert figs["e_epi"].axes[0].get_yscale() == "linear"


def test_save_writes_all_files_atomically(tmp_path):
    out = tmp_path / "a" / "b"
    paths = save_sweep(_synthetic_result(), out)
    assert set(paths) == {"csv", "wode", "e_epi", "matches"}
    for key, path in paths.items():
        assert path.parent == out and path.stat().st_size > 0
        if key != "csv":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == [
        "e_epi.png",
        "matches.png",
        "sweep.csv",
        "wode.png",
    ]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ConfigError, match="output folder"):
        save_sweep(_synthetic_result(), blocker)


# -- correlate -------------------------------------------------------------------------------


def _csv(tmp_path, text: str, name: str = "t.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_correlate_golden_and_nan_rows(tmp_path):
    p = _csv(tmp_path, "a,b,c\n1,5,x\n2,6,x\n3,7,x\n4,8,x\n5,7,x\n6,nan,x\n,3,x\n")
    c = correlate(p, "a", "b")
    assert c.n == 5 and c.dropped == 2
    ref = spearmanr([1, 2, 3, 4, 5], [5, 6, 7, 8, 7])
    assert c.rho == pytest.approx(0.8207826816681233) == pytest.approx(ref.statistic)
    assert c.p_value == pytest.approx(ref.pvalue)
    assert c.to_dict()["n"] == 5
    assert correlate(p, "b", "a").rho == pytest.approx(c.rho)


def test_correlate_perfect_ranks(tmp_path):
    p = tmp_path / "bom.csv"
    p.write_bytes("\ufeffu,v,w\n1,10,-1\n2,20,-4\n3,35,-9\n4,36,-16\n".encode())
    assert correlate(p, "u", "v").rho == pytest.approx(1.0)
    assert correlate(p, "u", "w").rho == pytest.approx(-1.0)


def test_correlate_errors(tmp_path):
    with pytest.raises(TableError, match="not found"):
        correlate(tmp_path / "missing.csv", "a", "b")
    p = _csv(tmp_path, "wode,e_epi\n1,2\n2,3\n3,1\n")
    with pytest.raises(TableError, match=r"no column 'drift'; available columns: wode, e_epi"):
        correlate(p, "wode", "drift")
    few = _csv(tmp_path, "a,b\n1,2\n2,nan\n3,4\n", "few.csv")
    with pytest.raises(TableError, match="2 rows with finite 'a' and 'b', expected at least 3"):
        correlate(few, "a", "b")
    word = _csv(tmp_path, "dof,d\nx,1\ny,2\nz,3\n", "word.csv")
    with pytest.raises(TableError, match=r"column 'dof', row 2: expected a number, got 'x'"):
        correlate(word, "dof", "d")
    const = _csv(tmp_path, "a,b\n1,2\n2,2\n3,2\n", "const.csv")
    with pytest.raises(TableError, match="'b' is constant"):
        correlate(const, "a", "b")
    ragged = _csv(tmp_path, "a,b\n1,2\n2\n", "ragged.csv")
    with pytest.raises(TableError, match="row 3 has 1 fields, expected 2"):
        correlate(ragged, "a", "b")
    twice = _csv(tmp_path, "a,b,a\n1,2,3\n", "twice.csv")
    with pytest.raises(TableError, match="repeated column name"):
        correlate(twice, "a", "b")
    empty = _csv(tmp_path, "", "empty.csv")
    with pytest.raises(TableError, match="empty CSV"):
        correlate(empty, "a", "b")
    with pytest.raises(TableError, match="found a folder"):
        correlate(tmp_path, "a", "b")
    binary = tmp_path / "bin.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(TableError, match="not a readable UTF-8"):
        correlate(binary, "a", "b")


# -- the sweep on real pairs -----------------------------------------------------------------


def _kitti_pair():
    from calq_common.images import read_image
    from calq_datagen.formats import load_calibration

    frame = "0000000005.png"
    left = read_image(KITTI_EXTRACT / "image_02" / "data" / frame)
    right = read_image(KITTI_EXTRACT / "image_03" / "data" / frame)
    return left, right, load_calibration(KITTI_CALIB)


def _euroc_pair():
    from calq_common.images import read_image
    from calq_datagen.formats import load_calibration

    ts = "1403715274312143104.png"
    cam = EUROC_V101 / "mav0"
    left = read_image(cam / "cam0" / "data" / ts)
    right = read_image(cam / "cam1" / "data" / ts)
    return left, right, load_calibration(EUROC_V101)


@pytest.fixture(scope="module")
def kitti_sweep(shared_data) -> SweepResult:
    left, right, calib = _kitti_pair()
    # Half size keeps SIFT fast; two workers exercise the parallel path.
    return sweep(left, right, calib, 0.05, SweepSpec(STEPS, output_size=(696, 256)), workers=2)


@pytest.fixture(scope="module")
def euroc_sweep(shared_data) -> SweepResult:
    left, right, calib = _euroc_pair()
    return sweep(left, right, calib, 0.025, SweepSpec(STEPS), workers=1)


@pytest.fixture(params=["kitti", "euroc"])
def real_sweep(request, kitti_sweep, euroc_sweep) -> SweepResult:
    return {"kitti": kitti_sweep, "euroc": euroc_sweep}[request.param]


def test_real_sweep_shape(real_sweep):
    r = real_sweep
    assert len(r) == 6 * STEPS and r.steps == STEPS
    assert r.dof == tuple(n for n in DOF_NAMES for _ in range(STEPS))
    for name in DOF_NAMES:
        c = r.curve(name)
        np.testing.assert_allclose(c.d_norm, sweep_grid(STEPS, 1.5), atol=1e-12)
        assert c.d[STEPS // 2] == 0.0
    zero = r.d == 0.0
    assert zero.sum() == 6
    for column in (r.wode, r.e_epi, r.matches):  # d = 0 is evaluated once and shared
        assert len(set(column[zero].tolist())) == 1
    assert r.matches.dtype == np.int64 and np.all(r.matches >= 0)
    assert r.seconds > 0 and r.cpu_seconds > 0
    with pytest.raises(ValueError):
        r.e_epi[0] = 0.0  # the result is immutable


def test_true_calibration_e_epi_is_sub_half_pixel(real_sweep):
    r = real_sweep
    zero = r.d == 0.0
    assert np.all(r.wode[zero] == 0.0)
    assert np.all(r.e_epi[zero] <= 0.5)


def test_wode_is_monotone_in_abs_d(real_sweep):
    for name in DOF_NAMES:
        c = real_sweep.curve(name)
        mid = STEPS // 2
        right_side, left_side = c.wode[mid:], c.wode[: mid + 1][::-1]  # both outward from 0
        assert np.all(np.diff(right_side) > 0), name
        assert np.all(np.diff(left_side) > 0), name


def _grows(c, factor: float) -> bool:
    """e_epi rises with |d| (rank correlation) and ends ``factor`` times above d = 0."""
    ok = np.isfinite(c.e_epi)
    rho = spearmanr(np.abs(c.d[ok]), c.e_epi[ok]).statistic
    e0 = c.e_epi[STEPS // 2]
    return bool(rho > 0.8 and c.e_epi[0] > factor * e0 and c.e_epi[-1] > factor * e0)


@pytest.mark.parametrize("name", ["y", "alpha", "beta", "gamma"])
def test_e_epi_grows_with_rotations_and_vertical_translation(real_sweep, name):
    # Rotations and the translation across the baseline in the image plane turn the rows.
    assert _grows(real_sweep.curve(name), 3.0), name


def test_e_epi_ignores_the_baseline_direction(real_sweep):
    # A translation along the baseline (x) leaves the rectified rows where they are.
    c = real_sweep.curve("x")
    assert np.nanmax(c.e_epi) < 1.0


def test_e_epi_grows_with_z(real_sweep):
    # z tilts the baseline towards the optical axis: a common yaw of both rectified cameras,
    # whose row error grows with disparity and image height; weaker than y, but it grows.
    assert _grows(real_sweep.curve("z"), 1.8)


def test_kitti_e_epi_barely_sees_z_although_wode_weighs_it_like_y(kitti_sweep):
    y, z = kitti_sweep.curve("y"), kitti_sweep.curve("z")
    np.testing.assert_allclose(z.wode, y.wode, rtol=0.02)  # WODE: alike
    assert np.all(z.e_epi[[0, -1]] < 0.35 * y.e_epi[[0, -1]])  # e_epi: z far below y


@pytest.mark.parametrize("dataset", ["kitti", "euroc"])
def test_matches_fall_as_the_disturbance_grows(kitti_sweep, euroc_sweep, dataset):
    r = {"kitti": kitti_sweep, "euroc": euroc_sweep}[dataset]
    # Pooled over the six DoFs, fewer matches survive the larger the disturbance ...
    d_norm = np.abs(r.d) / r.d_thr[[DOF_NAMES.index(n) for n in r.dof]]
    assert spearmanr(d_norm, r.matches).statistic < -0.25
    at_zero = r.matches[r.d == 0.0][0]
    assert np.mean(r.matches[d_norm == d_norm.max()]) < 0.95 * at_zero
    # ... and clearly so where the rectification is warped most. SIFT itself is invariant to
    # the in-plane shifts and rotations a wrong rectification causes, so for other DoFs the
    # count falls only a little (see the sweep figures).
    strongest = {"kitti": ["alpha"], "euroc": ["y", "z"]}[dataset]
    for name in strongest:
        c = r.curve(name)
        assert spearmanr(np.abs(c.d), c.matches).statistic < -0.8, name
        assert np.all(c.matches[[0, -1]] < 0.9 * at_zero), name


def test_rotation_about_x_dominates_e_epi(real_sweep):
    # alpha shifts one image vertically by about f * alpha: the largest row error of all.
    ends = {n: real_sweep.curve(n).e_epi[[0, -1]] for n in DOF_NAMES}
    by_dof = {n: float(np.nanmax(e)) if np.any(np.isfinite(e)) else 0.0 for n, e in ends.items()}
    assert max(by_dof, key=by_dof.get) == "alpha"


def test_workers_do_not_change_results(shared_data):
    left, right, calib = _kitti_pair()
    spec = SweepSpec(steps=3, range_factor=1.0, output_size=(464, 171))
    done: list[int] = []
    a = sweep(left, right, calib, 0.05, spec, workers=1, progress=done.append)
    b = sweep(left, right, calib, 0.05, spec, workers=2)
    assert done == [1] * spec.evaluations == [1] * 13
    np.testing.assert_array_equal(a.wode, b.wode)
    np.testing.assert_array_equal(a.e_epi, b.e_epi)
    np.testing.assert_array_equal(a.matches, b.matches)


def test_blank_images_give_nan_not_a_crash(shared_data):
    _, _, calib = _kitti_pair()
    blank = np.full((512, 1392, 3), 90, np.uint8)
    r = sweep(blank, blank, calib, 0.05, SweepSpec(3, output_size=(348, 128)))
    assert np.all(np.isnan(r.e_epi)) and np.all(r.matches == 0)
    assert np.all(np.isfinite(r.wode))
    sweep_figures(r)  # still plots


def test_sweep_input_errors(shared_data):
    left, right, calib = _kitti_pair()
    with pytest.raises(ImageError, match="right image: size 696x256 differs"):
        sweep(left, right[::2, ::2], calib, 0.05, SweepSpec(3))
    with pytest.raises(ConfigError, match="steps"):
        sweep(left, right, calib, 0.05, SweepSpec(4))
    with pytest.raises(ConfigError, match="workers"):
        sweep(left, right, calib, 0.05, SweepSpec(3), workers=0)
    with pytest.raises(ConfigError, match="d_thr"):
        sweep(left, right, calib, -0.05, SweepSpec(3))
    with pytest.raises(ConfigError, match="output_size"):
        sweep(left, right, calib, 0.05, SweepSpec(3, output_size=(0, 10)))

"""Issue 28, defect 2: calibration files whose rotations were rounded load, projected to the
nearest rotation, with one warning line; beyond |R^T R - I| = 0.05 they are refused as before.

The files are the shared Kalibr chain (voxblox's EuRoC camchain) written again here: rounded
to two decimals as public files are, and with the extrinsic rotation stretched to the
deviations the issue met (0.00188, 0.0261) and to one beyond the limit.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import yaml
from conftest import KALIBR_CAMCHAIN

import calq_datagen.cli.calib  # noqa: F401  (registers the calib group on cli)
from calq_common.cli import run_cli
from calq_common.errors import CalibrationError
from calq_datagen.cli import cli
from calq_datagen.formats import CalibrationWarning, load_calibration

pytestmark = pytest.mark.usefixtures("shared_data")
TRANSFORMS = (("cam0", "T_cam_imu"), ("cam1", "T_cam_imu"), ("cam1", "T_cn_cnm1"))


def _chain() -> dict:
    return yaml.safe_load(KALIBR_CAMCHAIN.read_text())


def _write(chain: dict, tmp_path) -> object:
    path = tmp_path / "camchain.yaml"
    path.write_text(yaml.safe_dump(chain))
    return path


def _stretched(R: np.ndarray, deviation: float) -> np.ndarray:
    """``R @ diag(s, 1, 1)`` with ``s^2 = 1 + deviation``: ``|R^T R - I| = deviation`` exactly
    for an orthonormal ``R``, whose nearest rotation it stays."""
    return R @ np.diag([np.sqrt(1.0 + deviation), 1.0, 1.0])


def _load(path) -> tuple[object, list[str]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        calib = load_calibration(path)
    return calib, [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]


def test_a_chain_rounded_to_two_decimals_loads_with_one_warning(tmp_path):
    chain = _chain()
    for cam, key in TRANSFORMS:
        chain[cam][key] = np.round(np.asarray(chain[cam][key]), 2).tolist()
    calib, lines = _load(_write(chain, tmp_path))
    R = calib.R_right_left
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0)
    rotation = [line for line in lines if "orthonormal" in line]
    assert len(rotation) == 1  # cam1.T_cam_imu: 0.0013 (the others round within 1e-3)
    assert "[cam1.T_cam_imu]" in rotation[0] and "= 0.0013 " in rotation[0]
    assert "projected to the nearest rotation" in rotation[0] and " deg" in rotation[0]


@pytest.mark.parametrize("deviation", [0.00188, 0.0261])
def test_the_issues_deviations_load_projected(deviation, tmp_path):
    chain = _chain()
    T = np.asarray(chain["cam1"]["T_cn_cnm1"])
    exact = np.linalg.svd(T[:3, :3])
    nearest = exact[0] @ exact[2]
    T[:3, :3] = _stretched(nearest, deviation)
    chain["cam1"]["T_cn_cnm1"] = T.tolist()
    calib, lines = _load(_write(chain, tmp_path))
    np.testing.assert_allclose(calib.R_right_left, nearest, atol=1e-12)
    (line,) = [line for line in lines if "orthonormal" in line]
    assert f"[cam1.T_cn_cnm1]: rotation not orthonormal, |R^T R - I| = {deviation:.3g} " in line
    s = np.sqrt(1.0 + deviation)
    turn = np.degrees(np.arctan((s - 1.0) / (2.0 * np.sqrt(s))))  # golden: 0.0269, 0.369 deg
    assert f"at most {turn:.3g} deg" in line


def test_several_rounded_rotations_are_one_line(tmp_path):
    chain = _chain()
    for (cam, key), deviation in zip(TRANSFORMS, (0.002, 0.003, 0.0261), strict=True):
        T = np.asarray(chain[cam][key])
        T[:3, :3] = _stretched(T[:3, :3], deviation)
        chain[cam][key] = T.tolist()
    _, lines = _load(_write(chain, tmp_path))
    (line,) = [line for line in lines if "orthonormal" in line]
    assert "3 rotations not orthonormal" in line and "largest |R^T R - I| = 0.0261" in line


def test_beyond_the_limit_is_refused_with_the_line_of_old(tmp_path, capsys):
    chain = _chain()
    T = np.asarray(chain["cam1"]["T_cn_cnm1"])
    T[:3, :3] = _stretched(T[:3, :3], 0.06)
    chain["cam1"]["T_cn_cnm1"] = T.tolist()
    path = _write(chain, tmp_path)
    with pytest.raises(
        CalibrationError,
        match=r"\[cam1\.T_cn_cnm1\]: expected an orthonormal rotation with det \+1, got "
        r"\|R\^T R - I\| = 0\.06,",
    ):
        load_calibration(path)


def test_the_cli_shows_a_rounded_chain_with_one_warning_line(tmp_path, capsys):
    chain = _chain()
    T = np.asarray(chain["cam1"]["T_cn_cnm1"])
    T[:3, :3] = _stretched(T[:3, :3], 0.0261)
    chain["cam1"]["T_cn_cnm1"] = T.tolist()
    with pytest.raises(SystemExit) as info:
        run_cli(cli, ["calib", "show", str(_write(chain, tmp_path))])
    out, err = capsys.readouterr()
    assert info.value.code == 0 and out
    rotation = [line for line in err.splitlines() if "orthonormal" in line]
    assert len(rotation) == 1 and rotation[0].startswith("warning: ")
    assert "0.0261" in rotation[0]

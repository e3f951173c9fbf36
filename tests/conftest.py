"""Shared fixtures: the real data in ../shared/data, located from the repository root."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO_ROOT / ".." / "shared" / "data").resolve()
KITTI_ROOT = SHARED_DATA / "kitti"
KITTI_DATE = KITTI_ROOT / "2011_09_26"
KITTI_CALIB = KITTI_DATE / "calib_cam_to_cam.txt"
KITTI_EXTRACT = KITTI_DATE / "2011_09_26_drive_0048_extract"
KITTI_SYNC = KITTI_DATE / "2011_09_26_drive_0048_sync"
EUROC_ROOT = SHARED_DATA / "euroc"
EUROC_V101 = EUROC_ROOT / "V1_01_easy"
KALIBR_CAMCHAIN = (
    SHARED_DATA / "calib_examples" / "kalibr" / "voxblox_euroc" / "euroc_camchain.yaml"
)
OPENCV_STEREO = SHARED_DATA / "calib_examples" / "opencv" / "wafgo_elp_stereo"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real excerpts; tests that need them skip with a reason when they are absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT

"""Shared fixtures: the real data in ../shared/data, located from the repository root.

Tests name the sequences they mean (the data folder gains sequences over time; its README lists
them) and never count what a folder happens to hold. The KITTI pipelines glob every drive of a
date (``2011_09_26_drive_*``), so the tests run them on ``KITTI_ROOT``: a folder of links to the
excerpt's calibration and to drive 0048 alone, made once per checkout (under the ignored
``data/``).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same cases on every run and machine (a failure reproduces), and no
# case fails for taking long on a slow or busy machine.
settings.register_profile("calq", derandomize=True, deadline=None)
settings.load_profile("calq")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = (REPO_ROOT / ".." / "shared" / "data").resolve()
KITTI_SHARED = SHARED_DATA / "kitti"
KITTI_DRIVE = "2011_09_26_drive_0048"  # the one drive the tests use, raw (_extract) and _sync
EUROC_ROOT = SHARED_DATA / "euroc"
EUROC_V101 = EUROC_ROOT / "V1_01_easy"
KALIBR_CAMCHAIN = (
    SHARED_DATA / "calib_examples" / "kalibr" / "voxblox_euroc" / "euroc_camchain.yaml"
)
OPENCV_STEREO = SHARED_DATA / "calib_examples" / "opencv" / "wafgo_elp_stereo"


KITTI_VIEW = "data/test-views/kitti"


def _kitti_view() -> Path:
    """``data/test-views/kitti/2011_09_26/``: links to the date's calibration files and to
    :data:`KITTI_DRIVE`'s folders, nothing else (``KITTI_VIEW`` relative to the repository root
    is the same in every checkout, so that manifests, which record their data root, are too)."""
    root = REPO_ROOT / KITTI_VIEW
    shared_date = KITTI_SHARED / "2011_09_26"
    if not shared_date.is_dir():
        return root
    date = root / shared_date.name
    date.mkdir(parents=True, exist_ok=True)
    for target in shared_date.iterdir():
        if target.is_file() or target.name.startswith(KITTI_DRIVE):
            link = date / target.name
            if link.is_symlink() and link.readlink() != target:
                link.unlink()  # a checkout moved beside another shared/
            if not link.is_symlink():
                link.symlink_to(target)
    return root


KITTI_ROOT = _kitti_view()
KITTI_DATE = KITTI_ROOT / "2011_09_26"
KITTI_CALIB = KITTI_DATE / "calib_cam_to_cam.txt"
KITTI_EXTRACT = KITTI_DATE / f"{KITTI_DRIVE}_extract"
KITTI_SYNC = KITTI_DATE / f"{KITTI_DRIVE}_sync"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real excerpts; tests that need them skip with a reason when they are absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT

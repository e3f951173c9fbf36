"""Issue 28, inputs tried by the thousand, frame sources: a small copy of each shipped layout
(KITTI drive 0048 raw, EuRoC V1_01_easy, a folder of the EuRoC pairs with a calq JSON, KITTI
odometry sequence 1 with its calib.txt and a times.txt; two frames each) in which hypothesis
mutates one file (a calibration, a timestamps file, a ``data.csv``, an image: see
tests/fuzz_support.py), deletes it, or puts a damaged copy beside it under another frame's
name. Listing the frames, and loading those whose images were touched, either works or raises
a CalqError (one line and exit 2 through the CLI); nothing else. Each test prints how many
cases it tried (``pytest -s``)."""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT, SHARED_DATA
from fuzz_support import Mutation, Tally, apply, mutations
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calq_common.errors import CalqError
from calq_datagen.formats import load_calibration, write_json
from calq_datagen.sources import open_source

pytestmark = pytest.mark.usefixtures("shared_data")
EXAMPLES = 60
ACTIONS = ("mutate", "mutate", "mutate", "delete", "beside")
KITTI_FRAMES = ("0000000005", "0000000006")


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy(src, dst)


def _kitti(root: Path) -> Path:
    date = root / "2011_09_26"
    drive = date / KITTI_EXTRACT.name
    for cam in ("02", "03"):
        for stem in KITTI_FRAMES:
            name = f"image_{cam}/data/{stem}.png"
            _link(KITTI_EXTRACT / name, drive / name)
        shutil.copy(KITTI_EXTRACT / f"image_{cam}" / "timestamps.txt", drive / f"image_{cam}")
    shutil.copy(KITTI_CALIB, date / "calib_cam_to_cam.txt")
    return root


def _euroc_stamps() -> list[str]:
    return sorted(p.stem for p in (EUROC_V101 / "mav0" / "cam0" / "data").glob("*.png"))[:2]


def _euroc(root: Path) -> Path:
    seq = root / EUROC_V101.name
    for cam in ("cam0", "cam1"):
        src, dst = EUROC_V101 / "mav0" / cam, seq / "mav0" / cam
        for t in _euroc_stamps():
            _link(src / "data" / f"{t}.png", dst / "data" / f"{t}.png")
        rows = ["#timestamp [ns],filename"] + [f"{t},{t}.png" for t in _euroc_stamps()]
        (dst / "data.csv").write_text("\n".join(rows) + "\n")
        shutil.copy(src / "sensor.yaml", dst / "sensor.yaml")
    return seq


def _folder(root: Path) -> Path:
    rig = root / "rig"
    for cam, side in (("cam0", "left"), ("cam1", "right")):
        for t in _euroc_stamps():
            _link(EUROC_V101 / "mav0" / cam / "data" / f"{t}.png", rig / side / f"{t}.png")
    write_json(rig / "calibration.json", load_calibration(EUROC_V101))
    return rig


def _kitti_odometry(root: Path) -> Path:
    src = SHARED_DATA / "kitti_odometry" / "KITTI_sequence_1"
    seq = root / src.name
    for side in ("image_l", "image_r"):
        for stem in ("000000", "000001"):
            _link(src / side / f"{stem}.png", seq / side / f"{stem}.png")
    shutil.copy(src / "calib.txt", seq / "calib.txt")
    (seq / "times.txt").write_text("0.0\n0.1\n")
    return root


LAYOUTS = {"kitti": _kitti, "euroc": _euroc, "folder": _folder, "kitti_odometry": _kitti_odometry}


def _try(kind: str, root: Path, touched: set[Path], tally: Tally) -> None:
    """List the frames of ``root``; load those whose images are in ``touched``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            frames = open_source(kind, root).frames()
            for f in frames:
                if {Path(f.left_path), Path(f.right_path)} & touched:
                    f.load()
    except CalqError as exc:
        assert str(exc).strip(), "an empty error line"
        tally.refuse(exc)
        return
    tally.loaded += 1


def _restore(path: Path, pristine: dict[Path, bytes]) -> None:
    """Put ``path`` (the file the last case touched) back as shipped, or remove it."""
    path.unlink(missing_ok=True)
    if path in pristine:
        path.write_bytes(pristine[path])


def _damage(path: Path, action: str, edits: list[Mutation], data: bytes) -> Path:
    """Apply ``action`` to ``path`` (its shipped bytes ``data``); returns the file touched."""
    if action == "delete":
        path.unlink()
        return path
    if action == "beside":  # a damaged copy named like the next frame's file
        stem = path.stem
        other = f"{int(stem) + 1:0{len(stem)}d}" if stem.isdigit() else f"{stem}_"
        path = path.with_name(other + path.suffix)
    path.unlink(missing_ok=True)  # never write through a hard link into the shared data
    path.write_bytes(apply(data, edits))
    return path


@pytest.mark.parametrize("kind", sorted(LAYOUTS))
def test_a_mutated_source_lists_or_is_one_line(kind, tmp_path):
    root = LAYOUTS[kind](tmp_path / kind)
    pristine = {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    files = list(pristine)
    tally = Tally(kind)

    @settings(
        max_examples=EXAMPLES,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(
        edits=mutations(),
        which=st.integers(0, len(files) - 1),
        action=st.sampled_from(ACTIONS),
    )
    def check(edits: list[Mutation], which: int, action: str) -> None:
        touched = _damage(files[which], action, edits, pristine[files[which]])
        try:
            _try(kind, root, {touched}, tally)
        finally:
            _restore(touched, pristine)

    check()
    print(f"{tally.line()} ({len(files)} files)")
    assert tally.cases >= EXAMPLES and tally.loaded and tally.refused

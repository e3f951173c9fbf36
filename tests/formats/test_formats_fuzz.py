"""Issue 28, inputs tried by the thousand: each calibration format's shipped example (the
copies of tests/formats/test_formats_malformed.py) mutated by hypothesis -- truncated, numbers
replaced by NaN, inf, huge, negative or wrongly typed values, numbers dropped or doubled (wrong
matrix shapes), lines dropped, doubled or swapped (missing and duplicated keys), non-UTF-8
bytes inserted. Every case loads or raises a CalqError (one line and exit 2 through the CLI);
nothing else. Each test prints how many cases it tried (``pytest -s``)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from fuzz_support import VALUES, Mutation, Tally, apply, mutations
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_formats_malformed import _TARGET, _layout

from calq_common.errors import CalqError
from calq_datagen.formats import load_calibration
from calq_datagen.geometry.calibration import StereoCalibration

pytestmark = pytest.mark.usefixtures("shared_data")
EXAMPLES = 150
DEEP = Mutation("value", 0.5, VALUES.index(b"[" * 3000))  # a list nested 3000 deep
HUGE = Mutation("value", 0.875, VALUES.index(b"-" + b"9" * 400))  # json: in image_size
FILES = {
    "kitti": ("kitti",),
    "euroc": ("euroc", "euroc0"),
    "kalibr": ("kalibr",),
    "opencv": ("opencv", "opencv_extr"),
    "json": ("json",),
}


def _example(fmt: str, root: Path) -> tuple[Path, dict[Path, bytes]]:
    """``fmt``'s example laid out under ``root``: the path to load, and the bytes of the files
    the cases mutate."""
    load_path = _layout(root, fmt)
    return load_path, {p: p.read_bytes() for p in (root / _TARGET[t] for t in FILES[fmt])}


def _try(fmt: str, load_path: Path, tally: Tally) -> None:
    kwargs = {"image_size": (1280, 720)} if fmt == "opencv" else {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            calib = load_calibration(load_path, **kwargs)
    except CalqError as exc:
        assert str(exc).strip(), "an empty error line"
        tally.refuse(exc)
        return
    assert isinstance(calib, StereoCalibration)
    tally.loaded += 1


@pytest.mark.parametrize("fmt", sorted(FILES))
def test_a_mutated_calibration_loads_or_is_one_line(fmt, tmp_path):
    load_path, pristine = _example(fmt, tmp_path)
    files = list(pristine)
    tally = Tally(fmt)

    @settings(
        max_examples=EXAMPLES,
        suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
    )
    @given(edits=mutations(), which=st.integers(0, len(files) - 1))
    @example(edits=[DEEP], which=0)  # found by this test: a RecursionError of the parsers
    @example(edits=[HUGE], which=0)  # and a JSON image size too large for a float
    def check(edits: list[Mutation], which: int) -> None:
        for path, data in pristine.items():
            path.write_bytes(data)
        files[which].write_bytes(apply(pristine[files[which]], edits))
        _try(fmt, load_path, tally)

    check()
    print(tally.line())
    assert tally.cases >= EXAMPLES and tally.loaded and tally.refused

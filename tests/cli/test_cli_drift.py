"""``calq-datagen drift`` (issue [3/7]): the pairs a drifted rig would show, judged by
``calq-check estimate --rectified`` with the calibration it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import SHARED_DATA

pytestmark = pytest.mark.usefixtures("shared_data")
SEQ = SHARED_DATA / "kitti_odometry" / "KITTI_sequence_1"


def _run(main, capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main(list(args))
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def _drift(capsys, out: Path, disturbance: str, *extra: str) -> tuple[int, str, str]:
    from calq_datagen.cli import main

    pairs = []
    for name in ("000020.png", "000021.png"):
        pairs += ["--left", str(SEQ / "image_l" / name), "--right", str(SEQ / "image_r" / name)]
    args = ["drift", "--calib", str(SEQ / "calib.txt"), *pairs, "--disturbance", disturbance]
    return _run(main, capsys, *args, "--out", str(out), "--json", *extra)


def _verdict(capsys, folder: Path) -> dict:
    from calq_check.cli import main

    args = ["estimate", "--calib", str(folder / "calibration.json"), "--rectified"]
    code, out, err = _run(main, capsys, *args, "--pairs", str(folder), "--json")
    assert code == 0, err
    return json.loads(out)


def test_a_drifted_rig_is_judged_recalibrate_and_an_undrifted_one_valid(tmp_path, capsys):
    code, out, err = _drift(capsys, tmp_path / "drifted", "0,0,0,0.002,0,0")
    assert code == 0, err
    record = json.loads(out)
    assert record["misalignment_px"] > 1.2  # 0.002 rad of pitch: about 1.4 px of rows
    assert sorted(p.name for p in (tmp_path / "drifted").iterdir()) == [
        "calibration.json",
        "drift.json",
        "left",
        "right",
    ]
    assert _verdict(capsys, tmp_path / "drifted")["verdict"] == "recalibrate"
    code, _, err = _drift(capsys, tmp_path / "still", "0,0,0,0,0,0")
    assert code == 0, err
    assert _verdict(capsys, tmp_path / "still")["verdict"] == "valid"


def test_an_existing_output_is_refused_in_one_line(tmp_path, capsys):
    (tmp_path / "out").mkdir()
    code, _, err = _drift(capsys, tmp_path / "out", "0,0,0,0.001,0,0")
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    code, _, err = _drift(capsys, tmp_path / "out", "0,0,0,0.001,0,0", "--overwrite")
    assert code == 0 and (tmp_path / "out" / "calibration.json").is_file()

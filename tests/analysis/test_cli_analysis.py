"""calq-datagen sweep / correlate: outputs, exit codes and one-line errors."""

from __future__ import annotations

import csv
import json

import pytest
from conftest import EUROC_V101, KITTI_CALIB, KITTI_EXTRACT

from calq_datagen.cli import main

FRAME = "0000000005.png"
LEFT = KITTI_EXTRACT / "image_02" / "data" / FRAME
RIGHT = KITTI_EXTRACT / "image_03" / "data" / FRAME


def _run(capsys, *args: str) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def _sweep_args(out, *extra: str) -> list[str]:
    return [
        "sweep",
        "--calib",
        str(KITTI_CALIB),
        "--left",
        str(LEFT),
        "--right",
        str(RIGHT),
        "--d-thr",
        "0.05",
        "--out",
        str(out),
        *extra,
    ]


def test_sweep_writes_csv_and_figures(shared_data, tmp_path, capsys):
    out = tmp_path / "sweep"
    code, stdout, err = _run(
        capsys, *_sweep_args(out, "--steps", "3", "--output-size", "464x171", "--workers", "1")
    )
    assert code == 0, err
    assert "18 rows (6 DoFs x 3 steps" in stdout and "464x171 px" in stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "e_epi.png",
        "matches.png",
        "sweep.csv",
        "wode.png",
    ]
    with open(out / "sweep.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["dof", "d", "wode", "e_epi", "matches"]
    assert [r["dof"] for r in rows] == [
        n for n in ("x", "y", "z", "alpha", "beta", "gamma") for _ in range(3)
    ]
    assert {float(r["d"]) for r in rows if r["dof"] == "gamma"} == {-0.075, 0.0, 0.075}
    # correlate reads what sweep wrote
    code, stdout, err = _run(capsys, "correlate", out / "sweep.csv", "--x", "wode", "--y", "e_epi")
    assert code == 0, err
    assert stdout.startswith("spearman rho(wode, e_epi) = ") and "n = 18" in stdout
    extra = ("--steps", "3", "--output-size", "232x85", "--workers", "1", "--json")
    code, stdout, err = _run(capsys, *_sweep_args(tmp_path / "j", *extra, "--no-progress"))
    doc = json.loads(stdout)
    assert code == 0 and doc["rows"] == 18 and doc["output_size"] == [232, 85], err
    assert doc["files"]["csv"] == str(tmp_path / "j" / "sweep.csv")


def test_sweep_euroc_folder_calibration(shared_data, tmp_path, capsys):
    cam = EUROC_V101 / "mav0"
    ts = "1403715274312143104.png"
    args = [
        "sweep",
        "--calib",
        EUROC_V101,
        "--left",
        cam / "cam0" / "data" / ts,
        "--right",
        cam / "cam1" / "data" / ts,
        "--d-thr",
        "0.025",
        "--steps",
        "3",
        "--range",
        "1",
        "--output-size",
        "376x240",
        "--workers",
        "1",
        "--out",
        tmp_path,
    ]
    code, stdout, err = _run(capsys, *args)
    assert code == 0, err
    assert "d_thr 0.025, range 1" in stdout
    assert (tmp_path / "sweep.csv").is_file()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (("--steps", "4"), "steps: expected an odd integer >= 3"),
        (("--range", "0"), "range: expected a positive number"),
        (("--output-size", "10"), "expected WxH"),
        (("--format", "euroc"), "EuRoC"),
    ],
)
def test_sweep_bad_options_fail_in_one_line(shared_data, tmp_path, capsys, extra, message):
    code, _, err = _run(capsys, *_sweep_args(tmp_path / "o", *extra))
    assert code == 2
    assert message in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_sweep_missing_and_mismatched_inputs(shared_data, tmp_path, capsys):
    args = _sweep_args(tmp_path / "o")
    bad = args.copy()
    bad[bad.index("--left") + 1] = str(tmp_path / "nope.png")
    code, _, err = _run(capsys, *bad)
    assert code == 2 and "nope.png: image not found" in err
    euroc_img = EUROC_V101 / "mav0" / "cam0" / "data" / "1403715274312143104.png"
    bad = args.copy()
    bad[bad.index("--right") + 1] = str(euroc_img)
    code, _, err = _run(capsys, *bad, "--steps", "3")
    assert code == 2 and "right image: size 752x480 differs" in err
    assert len(err.strip().splitlines()) == 1
    bad = args.copy()
    bad[bad.index("--calib") + 1] = str(tmp_path / "nocalib.txt")
    code, _, err = _run(capsys, *bad)
    assert code == 2 and "nocalib.txt" in err
    assert not (tmp_path / "o").exists()


def _table(tmp_path, text: str):
    p = tmp_path / "t.csv"
    p.write_text(text)
    return p


def test_correlate_text_and_json(tmp_path, capsys):
    p = _table(tmp_path, "wode,drift\n0.1,1\n0.5,3\n0.3,2\n0.9,4\n1.2,3.5\nnan,9\n")
    code, stdout, _ = _run(capsys, "correlate", p, "--x", "wode", "--y", "drift")
    assert code == 0
    assert stdout.strip() == (
        "spearman rho(wode, drift) = 0.9000, p = 0.0374, n = 5 (1 row(s) with NaN ignored)"
    )
    code, stdout, _ = _run(capsys, "correlate", p, "--x", "wode", "--y", "drift", "--json")
    assert code == 0
    d = json.loads(stdout)
    assert d["n"] == 5 and d["dropped"] == 1 and d["x"] == "wode" and d["y"] == "drift"
    assert d["rho"] == pytest.approx(0.9) and d["p_value"] == pytest.approx(0.0374, abs=1e-4)


@pytest.mark.parametrize(
    ("text", "column", "message"),
    [
        (None, "drift", "CSV file not found"),
        (
            "wode,e_epi\n1,2\n2,3\n3,4\n",
            "drift",
            "no column 'drift'; available columns: wode, e_epi",
        ),
        ("wode,drift\n1,2\n2,nan\n", "drift", "1 rows with finite 'wode' and 'drift'"),
    ],
)
def test_correlate_errors_are_one_line(tmp_path, capsys, text, column, message):
    p = tmp_path / "missing.csv" if text is None else _table(tmp_path, text)
    code, stdout, err = _run(capsys, "correlate", p, "--x", "wode", "--y", column)
    assert code == 2 and stdout == ""
    assert err.startswith("calq-datagen: error: ") and message in err
    assert len(err.strip().splitlines()) == 1

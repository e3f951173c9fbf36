"""A parked EuRoC rig with a drift: frames to the estimator's first decision (issue [3/7]).

The protocol, decided before the run, is ``docs/experiments/euroc_stream.md``: the 40 pairs of
``../shared/data/euroc_stream`` drifted by ``calq-datagen drift`` (a roll ``alpha`` or an in-plane
``gamma``, sized to a drift misalignment of 0 to 2 px), judged by ``calq-check check --pairs
--rectified`` without a reference over the 40 frames and with a reference of the undrifted
frames 0-9 over frames 10-39. ``python -m experiments.euroc_stream run`` writes
``experiments/euroc_stream_results.json``; ``... table`` prints the markdown.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
STREAM = REPO / ".." / "shared" / "data" / "euroc_stream" / "V1_01_easy" / "mav0"
WORK = Path("/tmp/calq_exp_euroc_stream")
RESULTS = REPO / "experiments" / "euroc_stream_results.json"
TARGETS_PX = (0.5, 0.8, 1.2, 1.5, 2.0)
REFERENCE_FRAMES = 10


def _tool(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def _call(args: list[str]) -> str:
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(args[:3])}: exit {done.returncode}: {done.stderr.strip()}")
    return done.stdout


def _names() -> list[str]:
    return sorted(p.name for p in (STREAM / "cam0" / "data").glob("*.png"))


def _drifted(out: Path, dof: str, value: float, names: list[str]) -> dict[str, Any]:
    """The stream drifted by ``value`` rad of ``dof`` into ``out``; its drift.json."""
    d = [0.0] * 6
    d[{"alpha": 3, "gamma": 5}[dof]] = value
    pairs: list[str] = []
    for n in names:
        pairs += ["--left", str(STREAM / "cam0" / "data" / n)]
        pairs += ["--right", str(STREAM / "cam1" / "data" / n)]
    if out.exists():
        shutil.rmtree(out)
    disturbance = ",".join(repr(x) for x in d)
    _call([_tool("calq-datagen"), "drift", "--calib", str(STREAM), *pairs,
           "--disturbance", disturbance, "--out", str(out)])  # fmt: skip
    return json.loads((out / "drift.json").read_text())


def _unit_px(dof: str, names: list[str]) -> float:
    """The drift misalignment of 0.001 rad of ``dof``, px per rad."""
    doc = _drifted(WORK / f"unit_{dof}", dof, 1e-3, names[:1])
    return float(doc["misalignment_px"]) / 1e-3


def _subset(src: Path, dst: Path, names: list[str]) -> Path:
    """A folder source of ``names`` of ``src`` (links) with its calibration.json."""
    if dst.exists():
        shutil.rmtree(dst)
    for side in ("left", "right"):
        (dst / side).mkdir(parents=True, exist_ok=True)
        for n in names:
            (dst / side / n).symlink_to((src / side / n).resolve())
    shutil.copy(src / "calibration.json", dst / "calibration.json")
    return dst


def _check(folder: Path, reference: Path | None) -> dict[str, Any]:
    args = [_tool("calq-check"), "check", "--pairs", str(folder), "--rectified", "--json"]
    if reference is not None:
        args += ["--reference", str(reference)]
    doc = json.loads(_call(args))
    decided_at = next(
        (r["index"] for r in doc["running"] if r["verdict"] in ("valid", "recalibrate")), None
    )
    last = doc["running"][-1]["misalignment_px"] if doc["running"] else None
    return {
        "verdict": doc["verdict"],
        "decided_at_frame": None if decided_at is None else decided_at + 1,
        "frames_read": doc["frames_read"],
        "frames_used": doc["frames_used"],
        "matches_first": doc["frames"][0]["matches"] if doc["frames"] else 0,
        "misalignment_px": last,
    }


def run() -> dict[str, Any]:
    names = _names()
    WORK.mkdir(parents=True, exist_ok=True)
    undrifted = WORK / "zero"
    _drifted(undrifted, "alpha", 0.0, names)
    pngs = sorted(p.name for p in (undrifted / "left").glob("*.png"))
    ref = WORK / "reference.json"
    ref_dir = _subset(undrifted, WORK / "ref_frames", pngs[:REFERENCE_FRAMES])
    _call([_tool("calq-check"), "reference", "--calib", str(ref_dir / "calibration.json"),
           "--pairs", str(ref_dir), "--rectified", "--out", str(ref)])  # fmt: skip
    out: dict[str, Any] = {"frames": len(names), "streams": []}
    for dof in ("alpha", "gamma"):
        unit = _unit_px(dof, names)
        for target in (0.0, *TARGETS_PX):
            folder = WORK / f"{dof}_{target}"
            doc = _drifted(folder, dof, target / unit, names)
            later = _subset(folder, WORK / f"{dof}_{target}_later", pngs[REFERENCE_FRAMES:])
            row = {"dof": dof, "value_rad": target / unit, "truth_px": doc["misalignment_px"]}
            row["no_reference"] = _check(folder, None)
            row["reference"] = _check(later, ref)
            out["streams"].append(row)
            print(json.dumps(row), flush=True)
    return out


def _cell(r: dict[str, Any], truth: float) -> str:
    if r["decided_at_frame"] is None:
        return f"none in {r['frames_read']} ({r['frames_used']} used)"
    right = (r["verdict"] == "recalibrate") == (truth > 1.0)
    return f"{r['verdict']} at {r['decided_at_frame']} ({'right' if right else 'wrong'})"


def _interval(r: dict[str, Any]) -> str:
    m = r["misalignment_px"]
    return "n/a" if m is None else f"{m['value']:.2f} ({m['low']:.2f}-{m['high']:.2f})"


def table(res: dict[str, Any]) -> list[str]:
    lines = [
        "| drift | truth (px) | no reference: decision | measured (95 %) | reference 0-9: "
        "decision | measured (95 %) |",
        "|---|---:|---|---|---|---|",
    ]
    for s in res["streams"]:
        a, b = s["no_reference"], s["reference"]
        lines.append(
            f"| {s['dof']} {s['value_rad']:.2e} | {s['truth_px']:.2f} | "
            f"{_cell(a, s['truth_px'])} | {_interval(a)} | {_cell(b, s['truth_px'])} | "
            f"{_interval(b)} |"
        )
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=["run", "table"])
    args = ap.parse_args()
    if args.what == "run":
        RESULTS.write_text(json.dumps(run(), indent=1) + "\n")
    print("\n".join(table(json.loads(RESULTS.read_text()))))


if __name__ == "__main__":
    main()

"""``calq-check estimate`` and ``calq-check reference``: the geometric estimator's verbs.

Each loads the calibration and the pairs, calls the estimator (:mod:`calq_check.estimate`,
:mod:`calq_check.reference`) and prints or writes; user errors are one line, exit code 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import click

from calq_check.cli import PATH, calibration_options, cli
from calq_common.cli import CALIBRATION_PARAMS
from calq_common.errors import ConfigError

_MATCHER = click.Choice(["lk", "sift"])


def _pairs(lefts: tuple[Path, ...], rights: tuple[Path, ...], folder: Path | None):
    """``(name, left, right)`` of the ``--left/--right`` pairs or of ``DIR/left``, ``DIR/right``
    paired by file name."""
    if folder is not None:
        from calq_check.frames import IMAGE_SUFFIXES

        names = {}
        for side in ("left", "right"):
            d = folder / side
            if not d.is_dir():
                raise ConfigError(f"{folder}: expected folders left/ and right/ of images")
            names[side] = {p.name: p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
        common = sorted(set(names["left"]) & set(names["right"]))
        if not common:
            raise ConfigError(f"{folder}: no image name is in both left/ and right/")
        return [(n, names["left"][n], names["right"][n]) for n in common]
    if not lefts or len(lefts) != len(rights):
        raise ConfigError("give --left L --right R pairs (as many of each) or --pairs DIR")
    return [(f"{a.name}", a, b) for a, b in zip(lefts, rights, strict=True)]


def _stored(options: dict):
    """The stored calibration of the options of :func:`calq_check.cli.calibration_options`."""
    from calq_datagen.formats import load_calibration

    path, fmt, cameras, rectified_calib, image_size, units = (
        options[name] for name in CALIBRATION_PARAMS
    )
    return load_calibration(
        path,
        format=fmt,
        cameras=cameras,
        rectified=rectified_calib,
        image_size=image_size,
        units=units,
    )


def _reader(calib, rectified: bool, matcher: str):
    from calq_check.matching import MatchSettings
    from calq_check.reference import RowReader

    return RowReader(calib, rectified=rectified, settings=MatchSettings(matcher=matcher))


def _common(f):
    f = calibration_options("The stored calibration.", required=True)(f)
    for option in reversed(
        [
            click.option("--left", "lefts", multiple=True, type=PATH, help="Left image (repeat)."),
            click.option(
                "--right", "rights", multiple=True, type=PATH, help="Right image (repeat)."
            ),
            click.option(
                "--pairs", type=PATH, help="Folder with left/ and right/, paired by name."
            ),
            click.option(
                "--rectified",
                is_flag=True,
                help="The images are already rectified with the stored calibration.",
            ),
            click.option("--matcher", type=_MATCHER, default="lk", show_default=True),
        ]
    ):
        f = option(f)
    return f


@cli.command()
@_common
@click.option("--out", required=True, type=PATH, help="The reference file to write (JSON).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
def reference(lefts, rights, pairs, rectified, matcher, out, as_json, **calibration) -> None:
    """Record the rig's static row field over frames you declare good."""
    from calq_check.geometric import LEAVE_ONE_OUT_MIN, RowData, reference_field
    from calq_check.reference import reference_document, write_reference

    cal = _stored(calibration)
    reader = _reader(cal, rectified, matcher)
    frames = _pairs(lefts, rights, pairs)
    per_frame = [reader.rows_of_files(a, b) for _, a, b in frames]
    n = len(RowData.concat(per_frame))
    if n < 100:
        raise ConfigError(
            f"only {n} matches over {len(frames)} frames: a reference needs at least 100 "
            "(more, textured frames)"
        )
    field = reference_field(per_frame, reader.rig)
    write_reference(out, reference_document(field, cal, [n for n, _, _ in frames], rectified))
    residual_px = field.scale * reader.rig.f
    if as_json:
        record = {
            "reference": str(out),
            "frames": len(frames),
            "matches": n,
            "residual_px": residual_px,
            "sigma_scale": field.sigma_scale,
            "calibration": cal.source,
        }
        click.echo(json.dumps(record))
        return
    scale = (
        f"sigma scale {field.sigma_scale:.2f} (measured on these frames)"
        if field.sigma_scale is not None
        else f"no sigma scale (it needs {LEAVE_ONE_OUT_MIN} frames or more)"
    )
    click.echo(
        f"reference {out}: {len(frames)} frames, {n} matches, residual "
        f"{residual_px:.3f} px, {scale} (calibration {cal.source})"
    )


@cli.command()
@_common
@click.option("--reference", "ref_path", type=PATH, help="A reference of `calq-check reference`.")
@click.option("--max-misalignment-px", type=float, default=1.0, show_default=True)
@click.option("--max-depth-error", type=float, default=0.02, show_default=True)
@click.option(
    "--out-calib",
    type=PATH,
    help=(
        "Write the corrected calibration (R' = dR R, T' = T + (0, t_y, t_z)) as calq JSON, and "
        "beside it in the input's format with a note of what changed: OpenCV <stem>.yml, KITTI "
        "<stem>.calib_cam_to_cam.txt (R_03, T_03), Kalibr <stem>.camchain.yaml "
        "(cam1.T_cn_cnm1), EuRoC <stem>.mav0/cam0|cam1/sensor.yaml (cam1 T_BS). A KITTI "
        "odometry calib.txt (a rectified rig, R = I in its P rows) gets the JSON alone: use it "
        "without --rectified."
    ),
)
@click.option("--plot", "plot_path", type=PATH, help="Write the matches and fields as a PNG.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
def estimate(
    lefts,
    rights,
    pairs,
    rectified,
    matcher,
    ref_path,
    max_misalignment_px,
    max_depth_error,
    out_calib,
    plot_path,
    as_json,
    **calibration,
) -> None:
    """Estimate the drift from the rows of the pairs, and judge the rig."""
    from calq_check.estimate import estimate as run_estimate
    from calq_check.reference import corrected_calibration, read_reference, write_corrected

    calib, fmt = calibration["calib_path"], calibration["fmt"]
    cal = _stored(calibration)
    reader = _reader(cal, rectified, matcher)
    field = None if ref_path is None else read_reference(ref_path, cal)
    frames = _pairs(lefts, rights, pairs)
    rows = [reader.rows_of_files(a, b) for _, a, b in frames]
    tolerances = {"misalignment_px": max_misalignment_px, "depth_error": max_depth_error}
    est = run_estimate(rows, cal, reader.rig, field, tolerances)
    doc = {"calibration": cal.source, "method": f"geometric ({matcher})", **est.to_dict()}
    if out_calib is not None:
        from calq_datagen.formats import detect_format

        fixed = corrected_calibration(cal, est)
        in_fmt = detect_format(calib) if fmt == "auto" else fmt
        written = write_corrected(out_calib, fixed, in_fmt, calib)
        doc["out_calib"] = [str(p) for p in written]
    if plot_path is not None:
        from calq_check.fieldplot import plot_rows
        from calq_check.geometric import RowData

        doc["plot"] = str(plot_rows(plot_path, RowData.concat(rows), reader.rig, est, field))
    if as_json:
        click.echo(json.dumps(doc))
        return
    click.echo(
        f"calibration {cal.source}; method {doc['method']}; reference "
        f"{ref_path if ref_path else 'none'}"
    )
    click.echo(f"{est.frames} frames, {est.matches} matches")
    for name, value in est.drift.items():
        sigma = est.sigma.get(name)
        text = "needs a reference" if value is None else f"{value:+.6g} +- {sigma:.2g} (1 sigma)"
        click.echo(f"  {name}: {text}")
    click.echo(f"verdict: {est.verdict} ({'; '.join(est.reasons)})")
    if out_calib is not None:
        click.echo(f"corrected calibration written to {', '.join(doc['out_calib'])}")

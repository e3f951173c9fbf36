"""A corrected calibration in the format of the file it was read from, beside its calq JSON.

``calq-check estimate --out-calib FILE.json`` writes the stored calibration with the estimated
drift applied (``R' = dR R``, ``T' = T + (0, t_y, t_z)``) as calq JSON, and, where calq reads
the input's format and the correction can be said in it, a copy of the input with only the
right camera's extrinsics changed and a note (what changed, by how much, from how many frames
and matches) as a comment or a key that the format's readers skip:

============== ============================================ ===================================
input          written beside ``FILE.json``                 what changes, where the note is
============== ============================================ ===================================
opencv         ``FILE.yml`` (FileStorage ``M1 .. T``)        ``R``, ``T``; key ``calq_note``
kitti          ``FILE.calib_cam_to_cam.txt``                 ``R_03``, ``T_03`` (the right
                                                             camera), the other cameras' and
                                                             the rectified lines kept; a
                                                             ``calq_note:`` line
kalibr         ``FILE.camchain.yaml``                        ``cam1.T_cn_cnm1`` (and cam1's IMU
                                                             transforms, cam2's link, so that
                                                             the others stay); a ``#`` line
euroc          ``FILE.mav0/cam0/sensor.yaml``,               cam1's ``T_BS``; a ``#`` line each
               ``FILE.mav0/cam1/sensor.yaml``
kitti_odometry nothing: JSON only (:data:`JSON_ONLY`)
rosbag, json   nothing: JSON only
============== ============================================ ===================================

Each copy reads back, with calq's reader of its format, as the JSON's calibration (to float64
rounding); every file is written atomically.
"""

from __future__ import annotations

from pathlib import Path

from calq_common.errors import CalibrationError
from calq_datagen.geometry.calibration import StereoCalibration

JSON_ONLY = {
    "kitti_odometry": (
        "a KITTI odometry calib.txt holds the projections of a rectified rig (R = I): a rotation "
        "of the right camera makes the rig unrectified, which no P rows can say (new rows would "
        "need the images warped by the re-rectifying rotations too); use the JSON, without "
        "--rectified (calq re-rectifies the images with it)"
    ),
    "rosbag": "calq does not write bags; use the JSON",
    "json": "the input is calq JSON",
}
"""The input formats whose corrected calibration is the JSON alone, and why."""


def corrected_path(json_path: str | Path, input_format: str) -> Path | None:
    """Where the copy in ``input_format`` goes beside ``json_path`` (a folder for EuRoC), or
    None for a format that gets the JSON alone."""
    p = Path(json_path)
    stem = p.name[: -len(p.suffix)] if p.suffix else p.name
    names = {
        "opencv": f"{stem}.yml",
        "kitti": f"{stem}.calib_cam_to_cam.txt",
        "kalibr": f"{stem}.camchain.yaml",
        "euroc": f"{stem}.mav0",
    }
    name = names.get(input_format)
    return None if name is None else p.with_name(name)


def write_in_input_format(
    json_path: str | Path,
    calib: StereoCalibration,
    note: str,
    input_format: str,
    source: str | Path | None,
) -> list[Path]:
    """The corrected ``calib`` in ``input_format`` beside ``json_path`` (module docstring), made
    from the input file ``source`` (all but OpenCV need it: the copy keeps what the pair does
    not hold); ``[]`` for a format that gets the JSON alone.

    Raises:
        CalibrationError: the input cannot be read again, or the file cannot be written.
    """
    target = corrected_path(json_path, input_format)
    if target is None:
        return []
    if target == Path(json_path):
        raise CalibrationError(
            f"the corrected {input_format} file would replace the JSON; name the JSON *.json",
            json_path,
        )
    if input_format == "opencv":
        from calq_datagen.formats.opencv import write_opencv

        return [write_opencv(target, calib, note)]
    if source is None:
        return []
    if input_format == "kitti":
        from calq_datagen.formats.kitti import write_kitti_corrected

        return [write_kitti_corrected(target, source, calib, note)]
    if input_format == "kalibr":
        from calq_datagen.formats import _kalibr_file
        from calq_datagen.formats.kalibr import write_kalibr_corrected

        return [write_kalibr_corrected(target, _kalibr_file(Path(source)), calib, note)]
    from calq_datagen.formats.euroc import write_euroc_corrected

    return write_euroc_corrected(target, source, calib, note)

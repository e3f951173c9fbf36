"""The geometric estimator's I/O: pairs in, rows out; references and corrected calibrations.

- :class:`RowReader` rectifies each raw pair with the stored calibration at full size (no crop,
  so that ``P1, P2`` hold) or takes pairs already rectified with it (``rectified=True``), and
  turns it into :class:`~calq_check.geometric.RowData`.
- A reference (``REF.json``) holds the rig's static row field fitted over frames the user
  declares good, the calibration's hash, the frames and the match count;
  :func:`read_reference` refuses one made for another calibration.
- :func:`write_corrected` writes the stored calibration with the estimated drift applied, in
  calq JSON and in the input's format where calq can say it there (with a note saying what was
  changed, by how much and from how many frames).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calq_check.estimate import Estimate
from calq_check.geometric import (
    RowData,
    RowField,
    RowRig,
    corrected_extrinsics,
    identity_rectification,
)
from calq_check.matching import MatchSettings, match_rows_widening
from calq_common.atomic import atomic_write_text
from calq_common.errors import CalqError, ConfigError, ImageError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.geometry.maps import rectification_maps
from calq_datagen.geometry.transforms import stereo_rectify

REFERENCE_KIND = "calq row reference"
REFERENCE_VERSION = 1


def calibration_hash(calib: StereoCalibration) -> str:
    """sha256 of the calibration's values (not its source path)."""
    return hashlib.sha256(calib.to_json(include_source=False).encode()).hexdigest()


@dataclass
class RowReader:
    """Pairs of one rig to :class:`RowData` (module docstring)."""

    calib: StereoCalibration
    rectified: bool = False
    alpha: float = 0.0
    settings: MatchSettings | None = None

    def __post_init__(self) -> None:
        if self.rectified:
            try:
                rect = identity_rectification(self.calib)
            except ValueError as exc:
                raise ConfigError(f"{self.calib.source}: {exc}") from exc
            self._maps = None
        else:
            rect = stereo_rectify(self.calib, self.alpha)
            self._maps = rectification_maps(self.calib, rect)
        self.rig = RowRig.of(self.calib, rect)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pair as rectified with the stored calibration, full size."""
        w, h = self.calib.image_size
        for name, img in (("left", left), ("right", right)):
            if img.shape[1] != w or img.shape[0] != h:
                raise ImageError(
                    f"{name} image is {img.shape[1]}x{img.shape[0]}, the calibration expects "
                    f"{w}x{h}"
                )
        if self._maps is None:
            return left, right
        (lx, ly), (rx, ry) = self._maps
        return (
            cv2.remap(left, lx, ly, cv2.INTER_LINEAR),
            cv2.remap(right, rx, ry, cv2.INTER_LINEAR),
        )

    def rows(self, left: np.ndarray, right: np.ndarray) -> RowData:
        """The rows of a pair (rectified first unless ``rectified``)."""
        return self.rows_and_band(*self.rectify(left, right))[0]

    def rows_and_band(self, left: np.ndarray, right: np.ndarray) -> tuple[RowData, bool]:
        """The rows of a pair already rectified with the stored calibration, and whether they
        were matched in the wide band (:func:`calq_check.matching.match_rows_widening`)."""
        matches, wide = match_rows_widening(left, right, self.settings)
        return RowData.of(matches, self.rig), wide

    def rows_of_files(self, left: Path, right: Path) -> RowData:
        return self.rows(read_image(left), read_image(right))


# -- references ---------------------------------------------------------------------------------


def reference_document(
    field: RowField, calib: StereoCalibration, frames: Sequence[str], rectified: bool
) -> dict[str, Any]:
    return {
        "kind": REFERENCE_KIND,
        "version": REFERENCE_VERSION,
        "calibration_sha256": calibration_hash(calib),
        "calibration": calib.source,
        "rectified": rectified,
        "frames": list(frames),
        "matches": field.matches,
        "residual_scale": field.scale,
        "field": field.to_dict(),
    }


def _writing(path: Path, what: str) -> CalqError:
    return CalqError(f"{path}: cannot write {what} (is the folder there and writable?)")


def write_reference(path: Path, document: dict[str, Any]) -> Path:
    try:
        return atomic_write_text(path, json.dumps(document, indent=1) + "\n")
    except OSError as exc:
        raise _writing(path, "the reference") from exc


def read_reference(path: Path, calib: StereoCalibration) -> RowField:
    """The static field of ``path``, checked against ``calib``.

    Raises:
        CalqError: unreadable or malformed, or recorded for another calibration.
    """
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise CalqError(f"{path}: cannot read the reference ({exc})") from exc
    if not isinstance(doc, dict) or doc.get("kind") != REFERENCE_KIND:
        raise CalqError(f"{path}: not a calq row reference (expected 'kind': '{REFERENCE_KIND}')")
    if doc.get("calibration_sha256") != calibration_hash(calib):
        raise CalqError(
            f"{path}: recorded for another calibration ({doc.get('calibration')}); record a "
            f"reference with this one ({calib.source})"
        )
    try:
        return RowField.from_dict(doc["field"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CalqError(f"{path}: malformed field ({exc})") from exc


# -- corrected calibration ----------------------------------------------------------------------


def correction_note(source: str, est: Estimate) -> str:
    """One line: what :func:`corrected_calibration` changed (the rotation ``dR`` as angles in
    degrees, the translation components seen), by what and from how many frames and matches."""
    d = np.asarray(est.d, np.float64)
    alpha, beta, gamma = np.degrees(d[3:6])
    beta_text = f"{beta:+.6f} deg" if est.reference else "0 (needs a reference)"
    seen = "alpha, beta, gamma, t_y, t_z" if est.reference else "alpha, gamma, t_y, t_z"
    return (
        f"{source} corrected by calq-check estimate ({seen} from {est.frames} "
        f"frame{'' if est.frames == 1 else 's'}, {est.matches} matches): R_new = dR R with "
        f"dR = Rz(gamma) Ry(beta) Rx(alpha), alpha "
        f"{alpha:+.6f} deg, beta {beta_text}, gamma {gamma:+.6f} deg; T_new = T + (0, t_y, t_z), "
        f"t_y {d[1]:+.6g} m, t_z {d[2]:+.6g} m; t_x unchanged: not seen by the rows"
    )


def corrected_calibration(calib: StereoCalibration, est: Estimate) -> StereoCalibration:
    """``calib`` with the estimated drift applied (``R' = dR R``, ``T' = T + t``); its source is
    :func:`correction_note`."""
    if est.d is None:
        raise CalqError(f"no corrected calibration: {'; '.join(est.reasons)}")
    R, T = corrected_extrinsics(calib, est.d)
    note = correction_note(calib.source, est)
    return dataclasses.replace(calib.with_extrinsics(R, T), source=note)


def write_corrected(
    path: Path,
    calib: StereoCalibration,
    input_format: str,
    input_path: Path | None = None,
) -> list[Path]:
    """The corrected calibration in calq JSON at ``path`` (the note is its ``source``) and,
    beside it, in the input's format where calq can say the correction in it
    (:mod:`calq_datagen.formats.corrected`: ``<stem>.yml`` for OpenCV,
    ``<stem>.calib_cam_to_cam.txt`` for KITTI, ``<stem>.camchain.yaml`` for Kalibr,
    ``<stem>.mav0/cam0|cam1/sensor.yaml`` for EuRoC, each a copy of ``input_path`` with the
    right camera's extrinsics changed and the note as a comment or key); a KITTI odometry,
    bag or JSON input gets the JSON alone. Returns the files written, the JSON first."""
    from calq_datagen.formats.corrected import write_in_input_format

    text = json.dumps({**calib.to_dict(include_source=True)}, indent=2)
    try:
        written = [atomic_write_text(path, text + "\n")]
        written += write_in_input_format(path, calib, calib.source, input_format, input_path)
    except OSError as exc:
        raise _writing(path, "the corrected calibration") from exc
    return written

"""A plain folder of stereo pairs (a user's own rig) as a frame source.

Layout::

    root/
        left/       frame_000.png, frame_001.png ...   left camera images
        right/      frame_000.png, frame_001.png ...   right camera images, same stems
        calibration.json                               or any supported calibration (below)

The two image folders may have other names (``cameras``, in a pipeline ``left: image_l`` and
``right: image_r``, or ``image_0`` / ``image_1``).

Images pair by file stem (``left/a.png`` with ``right/a.jpg``). The calibration is the file or
folder given as ``calibration`` (any format :func:`calq_datagen.formats.load_calibration`
reads: KITTI, EuRoC ``mav0/``, Kalibr camchain, OpenCV FileStorage, calq JSON); by default
``root/calibration.json`` when present, else whatever calibration ``root`` itself holds
(``calib_cam_to_cam.txt``, ``mav0/``, ``intrinsics.yml`` + ``extrinsics.yml``,
``*camchain*.yaml``). OpenCV files may lack the image size: give ``image_size`` or it is taken
from the first left image. There are no timestamps: frame ``i`` (in natural order of the stems)
gets ``i / rate_hz`` seconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from calq_common.errors import CalibrationError, ConfigError, SourceError
from calq_common.images import read_image
from calq_datagen.geometry.calibration import StereoCalibration
from calq_datagen.sources.base import Entry, SequenceLayout, SequenceSource, list_images

DEFAULT_CALIBRATION = "calibration.json"


class FolderSource(SequenceSource):
    """Frames of ``root/left`` and ``root/right`` (see the module docstring for the layout).

    Args:
        root: the folder.
        calibration: a calibration file or folder (or the two OpenCV files); relative paths are
            taken relative to ``root``. Default: see the module docstring.
        image_size: ``(width, height)`` for calibrations that do not record it.
        rate_hz: frames per second used for the timestamps.
        name: the sequence name (default: the folder's name).
        units: the length unit of the calibration file's translations (m, cm, mm).
        cameras: the names of the left and the right image folder.
    """

    kind = "folder"

    def __init__(
        self,
        root: str | Path,
        calibration: str | Path | Sequence[str | Path] | StereoCalibration | None = None,
        image_size: tuple[int, int] | None = None,
        rate_hz: float = 10.0,
        name: str | None = None,
        units: str = "m",
        cameras: tuple[str, str] | list[str] = ("left", "right"),
    ):
        super().__init__(root)
        if len(cameras) != 2 or not all(isinstance(c, str) and c for c in cameras):
            raise ConfigError(f"cameras: expected two folder names, got {cameras!r}")
        self.cameras = (str(cameras[0]), str(cameras[1]))
        self.units = units
        if not float(rate_hz) > 0:
            raise ConfigError(f"rate_hz: expected a positive number, got {rate_hz!r}")
        self.calibration = calibration
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.rate_hz = float(rate_hz)
        self.name = name or self.root.resolve().name

    def _calibration_path(self, c: str | Path | Sequence[str | Path] | None) -> Path | list[Path]:
        """The calibration file(s) of ``c`` (the given paths, or the folder's default)."""
        if c is None:
            default = self.root / DEFAULT_CALIBRATION
            return default if default.is_file() else self.root
        if isinstance(c, str | Path):
            return self._existing(c)
        return [self._existing(p) for p in c]

    def _load_calibration(self, left_dir: Path) -> StereoCalibration:
        from calq_datagen.formats import detect_format, load_calibration

        if isinstance(self.calibration, StereoCalibration):
            return self.calibration
        path = self._calibration_path(self.calibration)
        try:
            fmt = detect_format(path)
        except CalibrationError as exc:
            if self.calibration is None:
                raise SourceError(
                    f"{self.root}: no calibration found (expected {DEFAULT_CALIBRATION}, "
                    "calib_cam_to_cam.txt, mav0/, intrinsics.yml + extrinsics.yml or "
                    "*camchain*.yaml in the folder, or the calibration option)"
                ) from exc
            raise
        size = self.image_size
        if size is None and fmt == "opencv":
            first = read_image(list_images(left_dir, "left")[0])
            size = (first.shape[1], first.shape[0])
        size = size if fmt == "opencv" else None
        return load_calibration(path, format=fmt, image_size=size, units=self.units)

    def _layouts(self) -> list[SequenceLayout]:
        left, right = self.root / self.cameras[0], self.root / self.cameras[1]
        for d, side in ((left, "left"), (right, "right")):
            if not d.is_dir():
                raise SourceError(f"{d}: missing, expected the folder of the {side} images")
        calib = self._load_calibration(left)
        if self.image_size is not None and calib.image_size != self.image_size:
            raise SourceError(
                f"image_size: {self.image_size[0]}x{self.image_size[1]} differs from the "
                f"calibration's {calib.width}x{calib.height}"
            )
        return [SequenceLayout(self.name, left, right, calib, self.cameras)]

    def _timestamp(self, layout: SequenceLayout, key: object, left: Entry, index: int) -> float:
        return index / self.rate_hz

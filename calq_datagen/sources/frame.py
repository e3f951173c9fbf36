"""What the generator needs of a frame, whatever its source: :class:`StereoFrame`.

Every source's frames (:class:`~calq_datagen.sources.base.Frame` and its subclasses, such as a
ROS bag's) offer it; so do the frames the ``sequence`` split continues a drive with, and any
stand-in a test or tool passes to :func:`~calq_datagen.run.generate.generate`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from calq_datagen.geometry.calibration import StereoCalibration


class StereoFrame(Protocol):
    """One raw stereo pair of a sequence.

    Attributes:
        frame_id: stable and unique within a dataset (``<sequence>/<name>``).
        sequence: the sequence (drive) name.
        timestamp: seconds.
        left_path, right_path: the image files (the frame's identity; a ROS bag's name the bag).
        calibration: the stored calibration of these images.
    """

    @property
    def frame_id(self) -> str: ...

    @property
    def sequence(self) -> str: ...

    @property
    def timestamp(self) -> float: ...

    @property
    def left_path(self) -> Path: ...

    @property
    def right_path(self) -> Path: ...

    @property
    def calibration(self) -> StereoCalibration: ...

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """Left and right images, ``(H, W, 3)`` RGB or ``(H, W)`` gray uint8; ImageError
        naming the file when one cannot be read or has another size than the calibration's."""
        ...

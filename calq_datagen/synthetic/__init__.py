"""The embedded synthetic sequence: a procedural street rendered through a known rig.

:mod:`.street` (the world), :mod:`.texture` (noise and patterns), :mod:`.shading` (materials),
:mod:`.environment` (ground, sky, light), :mod:`.raycast` (rays and hits) and :mod:`.render`
(the pure renderer) compute; :mod:`.sequence` writes the rendered drive as a recording: a
sequence of frames in the KITTI raw layout (10 Hz timestamps, the left camera's poses), which
the sources read like any other recorded sequence. The submodules import each other, never
this package, which only gathers their public names."""

from calq_datagen.synthetic.render import (
    FRAME_RATE_HZ,
    RENDERER_VERSION,
    StereoRenderer,
    default_calibration,
    left_poses,
    scale_calibration,
)
from calq_datagen.synthetic.sequence import (
    CAMERAS,
    DATE,
    DRIVE,
    MARKER,
    POSES,
    SyntheticSequence,
    ensure_synthetic,
    pose_lines,
    read_poses,
    render_sequence,
    synthetic_status,
    timestamp_text,
)

__all__ = [
    "CAMERAS",
    "DATE",
    "DRIVE",
    "FRAME_RATE_HZ",
    "MARKER",
    "POSES",
    "RENDERER_VERSION",
    "StereoRenderer",
    "SyntheticSequence",
    "default_calibration",
    "ensure_synthetic",
    "left_poses",
    "pose_lines",
    "read_poses",
    "render_sequence",
    "scale_calibration",
    "synthetic_status",
    "timestamp_text",
]

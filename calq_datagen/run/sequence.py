"""The ``sequence`` split (synthetic source only): ``G`` groups of ``K`` consecutive frames,
each group sharing one true drift, so that a decision over ``k`` frames can be measured.

**Frames.** The synthetic street is endless and its drive is defined for every time, so the
split continues the drive past the source's frames: its frames are rendered on the fly (left
image and truly drifted right image, as the ``drift`` split renders its right images; nothing
is written to the source folder). They start at
:func:`~calq_datagen.synthetic.render.first_unseen_frame` of the source's last frame, the first
frame that shows none of the street any source frame could see (the frames right after the
last one would look at the street the last training frames saw ahead of them), and run on
consecutively: group ``g`` is frames ``start + g K .. start + g K + K - 1``, one sample each.

**Samples.** The split's global sample indices follow every other split's; sample ``k`` is
position ``p = k - offset`` of the split, group ``p // K``, position ``p % K`` in the group. The
group's drift is that of its first sample's index
(:func:`~calq_datagen.run.plan.disturbance_for`, uniform as in the test splits), so the content
does not depend on workers (:class:`~calq_datagen.run.spec.SequenceSplitLayout`). Pure
(no I/O).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

from calq_datagen.run.config import SequenceSplitConfig
from calq_datagen.run.drift import synthetic_index
from calq_datagen.sources.frame import StereoFrame
from calq_datagen.synthetic.render import FRAME_RATE_HZ, first_unseen_frame

SPLIT = "sequence"


def _frame_at(template: StereoFrame, index: int) -> StereoFrame:
    """A frame of ``template``'s drive at ``index``: its id, paths (never read: the frame is
    rendered) and timestamp continue the drive's."""
    name = f"{index:010d}"
    dt = (index - synthetic_index(template)) / FRAME_RATE_HZ
    return dataclasses.replace(  # type: ignore[type-var]  # every source's frame is a dataclass
        template,
        frame_id=f"{template.sequence}/{name}",
        timestamp=float(template.timestamp) + dt,
        left_path=Path(template.left_path).with_stem(name),
        right_path=Path(template.right_path).with_stem(name),
    )


def sequence_frames(
    frames: Sequence[StereoFrame], split: SequenceSplitConfig, source_seed: int
) -> list[StereoFrame]:
    """The ``G K`` frames of the split, in order (module docstring).

    Args:
        frames: the source's frames (synthetic, one drive).
        split: ``groups`` and ``frames`` per group.
        source_seed: the synthetic street's seed.
    """
    if not frames:
        return []
    last = max(frames, key=synthetic_index)
    start = first_unseen_frame(source_seed, synthetic_index(last))
    return [_frame_at(last, start + j) for j in range(split.groups * split.frames)]

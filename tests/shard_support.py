"""Root attributes of a hand-made unit shard (the writer's required keys), for shard tests."""

from __future__ import annotations

from typing import Any


def unit_attrs(split: str, size: tuple[int, int], **more: Any) -> dict[str, Any]:
    """The attributes a :class:`~calq_datagen.shards.ShardWriter` needs for a ``split`` shard of
    ``size`` (w, h) images; ``more`` adds or replaces keys."""
    return {
        "calibration": "{}",
        "d_thr": [0.05] * 6,
        "delta_thr": 0.01,
        "range_factor": 1.5,
        "seed": 0,
        "split": split,
        "output_size": list(size),
        "pipeline": {"name": "unit"},
        **more,
    }

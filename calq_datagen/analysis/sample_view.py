"""``calq-datagen inspect``: one sample of a dataset as a PNG, with its labels.

:func:`locate_sample` finds the shard and position of a dataset's ``index``-th sample;
:func:`inspect_sample` draws the pair side by side with horizontal guide lines (rows of a good
rectification line up across them) and returns every label of the sample.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from calq_common.atomic import atomic_path
from calq_common.errors import ShardError
from calq_datagen.analysis.stats import DOF_UNITS, agg_figure, label_names
from calq_datagen.geometry.disturbance import DOF_NAMES
from calq_datagen.shards import ShardReader, shard_paths


def locate_sample(path: str | Path, index: int, split: str | None = None) -> tuple[Path, int]:
    """Shard and position of the ``index``-th sample (dataset order: train, test, seen)."""
    if index < 0:
        raise ShardError(f"--index {index}: expected a sample index >= 0")
    seen = 0
    paths = shard_paths(path, split)
    for sp in paths:
        with ShardReader(sp) as r:
            n = len(r)
        if index < seen + n:
            return sp, index - seen
        seen += n
    where = f" in split {split}" if split else ""
    raise ShardError(f"--index {index}: {path} has only {seen} samples{where}")


def inspect_sample(
    path: str | Path, index: int, out_png: str | Path, split: str | None = None, lines: int = 12
) -> dict[str, Any]:
    """PNG of sample ``index``: left and right side by side with horizontal guide lines.

    Returns the sample's labels (frame, sample_index, wode, delta, disturbance, crop) and, in
    ``labels``, every other label present (:data:`LABEL_NAMES` order; NaN when undefined); in
    the ``sequence`` split also ``sequence_id`` and ``sequence_pos``.
    """
    shard, i = locate_sample(path, index, split)
    with ShardReader(shard) as r:
        left, right = r.pair(i)
        labels = r.labels()
        declared = r.info.labels
        sequence = r.sequence()
    info = {
        "shard": str(shard),
        "position": i,
        "frame": str(labels["frame"][i]),
        "sample_index": int(labels["sample_index"][i]),
        "wode": float(labels["wode"][i]),
        "delta": float(labels["delta"][i]),
        "disturbance": labels["disturbance"][i].tolist(),
        "crop": labels["crop"][i].tolist(),
        **{k: int(v[i]) for k, v in sequence.items()},
    }
    others = [k for k in label_names(labels, declared) if k != "wode"]
    info["labels"] = {k: float(labels[k][i]) for k in others}
    H, W, C = left.shape
    pair = np.concatenate([left, np.full((H, max(2, W // 100), C), 255, np.uint8), right], axis=1)
    fig, axes = agg_figure(1, 1, (min(16.0, 2 + pair.shape[1] / 100), 1.6 + pair.shape[0] / 100))
    ax = axes[0, 0]
    ax.imshow(pair[:, :, 0] if C == 1 else pair, cmap="gray" if C == 1 else None, vmin=0, vmax=255)
    for y in np.linspace(0, H - 1, lines + 2)[1:-1]:
        ax.axhline(y, color="lime", lw=0.6, alpha=0.8)
    d = info["disturbance"]
    dtext = ", ".join(
        f"{n} {1000 * v:+.1f} {u}" for n, v, u in zip(DOF_NAMES, d, DOF_UNITS, strict=True)
    )
    extra = "".join(f", {k} {v:.4g}" for k, v in info["labels"].items())
    ax.set_title(
        f"{info['frame']} (sample {info['sample_index']}): WODE {info['wode']:.3f}{extra}\n{dtext}",
        fontsize=9,
    )
    ax.set_axis_off()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out, fsync=False) as tmp:
        fig.savefig(tmp, dpi=100)
    return info

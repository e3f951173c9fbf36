"""``estimate --plot``: the matches' row offsets over the image and the fields fitted to them.

One figure: each match at its left position, coloured by its measured row offset
``y_r - y_l`` (pixels); the contours of the row field of the estimated drift (exact model) and,
with a reference, of the reference's static field, both at the matches' median disparity.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calq_check.estimate import Estimate
from calq_check.geometric import RowData, RowField, RowRig, predicted_rows
from calq_common.atomic import atomic_path
from calq_common.errors import CalqError


def _grid(rig: RowRig, delta: float, n: int = 60) -> tuple[np.ndarray, np.ndarray, RowData]:
    w, h = rig.rect.image_size
    xs, ys = np.meshgrid(np.linspace(0, w - 1, n), np.linspace(0, h - 1, max(n * h // w, 8)))
    x_r = xs.ravel() - delta * rig.f
    u, v = (x_r - rig.cx) / rig.f, (ys.ravel() - rig.cy) / rig.f
    d = np.full(u.shape, delta)
    return xs, ys, RowData(u, v, d, np.zeros_like(u), np.zeros(u.shape, np.int64))


def plot_rows(
    path: Path, data: RowData, rig: RowRig, est: Estimate, reference: RowField | None
) -> Path:
    """Write the figure (PNG) atomically; ``data`` are all matches of the estimate."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = rig.f
    x_l = data.u * f + rig.cx + data.delta * f
    y_l = data.v * f + rig.cy
    w, h = rig.rect.image_size
    fig, ax = plt.subplots(figsize=(10, 10 * h / w + 1.2))
    dots = ax.scatter(x_l, y_l, c=data.r * f, s=4, cmap="coolwarm", vmin=-1, vmax=1)
    fig.colorbar(dots, ax=ax, label="row offset y_r - y_l (px)", shrink=0.8)
    delta = float(np.median(data.delta)) if len(data) else 0.0
    xs, ys, grid = _grid(rig, delta)
    if est.d is not None:
        p = np.array([est.drift.get(k) or 0.0 for k in ("alpha", "beta", "gamma", "t_y", "t_z")])
        field = predicted_rows(grid, rig, p).reshape(xs.shape) * f
        cs = ax.contour(xs, ys, field, colors="k", linewidths=0.8)
        ax.clabel(cs, fontsize=7, fmt="%.2f")
    if reference is not None:
        ref = reference.evaluate(grid.u, grid.v, grid.delta).reshape(xs.shape) * f
        cr = ax.contour(xs, ys, ref, colors="g", linestyles="dashed", linewidths=0.8)
        ax.clabel(cr, fontsize=7, fmt="%.2f")
    ax.set_xlim(0, w - 1)
    ax.set_ylim(h - 1, 0)
    ax.set_aspect("equal")
    mis = est.labels.get("misalignment_px")
    title = f"{est.frames} frames, {est.matches} matches; verdict {est.verdict}"
    if mis is not None:
        title += f"; misalignment {mis.value:.3f} px (95 % {mis.low:.3f}-{mis.high:.3f})"
    ax.set_title(title + "\nblack: drift field, green dashed: reference (px, median disparity)")
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    except OSError as exc:
        raise CalqError(f"{path}: cannot write the plot ({exc.strerror})") from exc
    finally:
        plt.close(fig)
    return path

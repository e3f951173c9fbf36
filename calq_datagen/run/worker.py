"""One shard task (runs in a worker process): read each frame's images once, make its samples,
write the shard through a temporary name, record its sidecar, return the small record."""

from __future__ import annotations

import contextlib
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calq_common.errors import ImageError
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.rectify import RectificationSpec
from calq_datagen.geometry.sample import Sample, make_sample
from calq_datagen.run.frames import check_channels
from calq_datagen.run.output import ShardResult, write_sidecar
from calq_datagen.run.plan import FrameSamples, ShardJob, disturbance_for
from calq_datagen.shards import SampleRecord, ShardLayout, ShardWriter


@dataclass(frozen=True)
class RunSpec:
    """What every task needs besides its job: the sample recipe and the shard attributes."""

    out: str
    d_thr: tuple[float, ...]
    range_factor: float
    seed: int
    output_size: tuple[int, int] | None
    alpha: float
    method: str
    with_e_epi: bool
    compression: str
    image_shape: tuple[int, int, int]
    attrs: dict[str, Any]
    skip_bad: bool


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux ``clear_refs`` 5); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    """Peak resident memory of this process in MB: since the last reset (Linux ``VmHWM``), else
    over the process lifetime (``ru_maxrss``)."""
    with contextlib.suppress(OSError, ValueError), open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _make(
    left: np.ndarray, right: np.ndarray, frame: Any, k: int, spec: RunSpec, cache: dict
) -> Sample:
    """Global sample ``k`` of ``frame``; ``cache`` holds the frame's prefiltered raw images."""
    d = disturbance_for(spec.seed, k, spec.d_thr, spec.range_factor)
    return make_sample(
        left,
        right,
        frame.calibration,
        d,
        np.asarray(spec.d_thr, dtype=np.float64),
        RectificationSpec(spec.output_size, spec.alpha, spec.method),
        prefiltered=cache,
    )


def _record(frame: Any, k: int, s: Sample, with_e_epi: bool) -> SampleRecord:
    """What the shard stores of sample ``k`` (with its epipolar error when asked)."""
    extra: dict[str, float | int] = {}
    if with_e_epi:
        e = epipolar_error(s.left, s.right)
        extra = {"e_epi": e.e_epi, "matches": e.matches}
    label = s.label
    return SampleRecord(
        left=s.left,
        right=s.right,
        wode=label.wode,
        delta=label.delta,
        disturbance=s.disturbance,
        weights=label.weights,
        crop=s.crop,
        frame=str(frame.frame_id),
        sample_index=k,
        extra=extra,
    )


def _write_group(writer: ShardWriter, group: FrameSamples, spec: RunSpec) -> bool:
    """Write the samples of one frame; False when its images are bad and ``spec.skip_bad``."""
    frame, (k0, *rest) = group.frame, group.sample_indices
    try:
        left, right = frame.load()
        check_channels(frame, left, right, spec.image_shape[2])
        cache: dict = {}  # this frame's prefiltered raw images, shared by its samples
        first = _make(left, right, frame, k0, spec, cache)  # checks the image sizes
    except ImageError:
        if not spec.skip_bad:
            raise
        return False
    writer.append(_record(frame, k0, first, spec.with_e_epi))
    del first
    for k in rest:
        writer.append(_record(frame, k, _make(left, right, frame, k, spec, cache), spec.with_e_epi))
    return True


def run_shard(job: ShardJob, spec: RunSpec) -> ShardResult:
    """Make and write one shard, record its sidecar, return its record.

    Reads each frame's images once and makes its samples in order. An unreadable frame (or one
    whose size does not match its calibration) raises :class:`ImageError` naming the file, and
    the temporary shard is removed; with ``spec.skip_bad`` the frame is skipped and listed in
    the result instead.
    """
    cv2.setNumThreads(1)
    _reset_peak_rss()  # so that peak_rss_mb is this task's, not the worker's earlier work
    t0 = time.perf_counter()
    out = Path(spec.out)
    layout = ShardLayout(
        spec.image_shape,
        spec.compression,
        ("e_epi", "matches") if spec.with_e_epi else (),
    )
    writer = ShardWriter(
        out / job.path,
        layout,
        capacity=job.capacity,
        attrs={**spec.attrs, "split": job.split},
        fsync=False,  # resume re-verifies each kept shard's sha256 instead (see ShardWriter)
    )
    with writer:
        skipped = [str(g.frame.frame_id) for g in job.groups if not _write_group(writer, g, spec)]
    result = ShardResult(
        path=job.path,
        split=job.split,
        start=job.start,
        stop=job.stop,
        count=writer.count,
        sha256=str(writer.sha256),
        fingerprint=job.fingerprint,
        skipped_frames=tuple(skipped),
        seconds=time.perf_counter() - t0,
        peak_rss_mb=_peak_rss_mb(),
    )
    write_sidecar(out, job, result)
    return result

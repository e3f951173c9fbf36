"""One shard task (runs in a worker process): read each frame's images once, make its samples,
write the shard through a temporary name, record its sidecar, return the small record.

Paper geometry is made here; a task of ``geometry: drift`` (or of the ``drift`` or ``sequence``
split) takes its samples from :func:`~calq_datagen.run.drift.make_drift_samples`. Every
sample's disturbance comes from :func:`~calq_datagen.run.sampling.disturbance_of`. The recipe
is the run's :class:`~calq_datagen.run.spec.RunSpec`; every shard's root attributes are its
:class:`~calq_datagen.shards.info.DatasetInfo` (:mod:`~calq_datagen.run.info`) and the
shard's split."""

from __future__ import annotations

import contextlib
import resource
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from calq_common.errors import ImageError
from calq_datagen.geometry.drift_sample import DriftSample, drift_rig
from calq_datagen.geometry.epipolar import epipolar_error
from calq_datagen.geometry.rectify import Image
from calq_datagen.geometry.sample import FrameContext, Sample, exact_harm_labels_of, make_sample
from calq_datagen.run.drift import make_drift_samples, render_left, uses_drift
from calq_datagen.run.frames import verify_channels
from calq_datagen.run.output import ShardResult, write_sidecar
from calq_datagen.run.plan import FrameSamples, ShardJob
from calq_datagen.run.sampling import disturbance_of
from calq_datagen.run.sequence import SPLIT as SEQUENCE_SPLIT
from calq_datagen.run.spec import LabelSpec, RunSpec
from calq_datagen.shards import SampleRecord, ShardLayout, ShardWriter
from calq_datagen.sources.frame import StereoFrame
from calq_datagen.synthetic.depthmap import read_frame_inverse_depth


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


_last_frame: list[tuple[StereoFrame, tuple[Image, Image]]] = []
"""The last frame this process loaded and its images (one entry at most)."""


def load_frame(frame: StereoFrame) -> tuple[Image, Image]:
    """``frame.load()``, the images of the frame loaded last reused when ``frame`` is the same
    object: a frame whose samples span two consecutive shards of one process is decoded once.
    :func:`forget_frames` drops the entry (the in-process runner, at the end of a run)."""
    if _last_frame and _last_frame[0][0] is frame:
        return _last_frame[0][1]
    _last_frame.clear()
    images = frame.load()
    for img in images:  # shared by the samples of two shards: nothing may write into them
        if isinstance(img, np.ndarray):
            img.flags.writeable = False
    _last_frame.append((frame, images))
    return images


def forget_frames() -> None:
    """Drop the images :func:`load_frame` keeps."""
    _last_frame.clear()


def _make(
    left: Image,
    right: Image,
    frame: StereoFrame,
    k: int,
    spec: RunSpec,
    split: str,
    ctx: FrameContext,
) -> Sample:
    """Global sample ``k`` of ``frame`` of ``split``; ``ctx`` holds what the frame's samples
    share."""
    d = disturbance_of(spec, frame.calibration, split, k)
    return make_sample(
        left,
        right,
        frame.calibration,
        d,
        np.asarray(spec.d_thr, dtype=np.float64),
        spec.rectification,
        ctx,
    )


def _frame_context(frame: StereoFrame, labels: LabelSpec) -> FrameContext:
    """A fresh per-frame context: the harm labels' disparities, the rendered left depth."""
    if not labels.harm:
        return FrameContext()
    depth = read_frame_inverse_depth(frame.left_path) if labels.exact else None
    return FrameContext(disparities_px=labels.disparities_px, inv_depth_left=depth)


def _harm_extra(s: Sample | DriftSample, labels: LabelSpec) -> dict[str, float | int]:
    """The harm label values of sample ``s`` by dataset name (those of ``labels``)."""
    out: dict[str, float | int] = {}
    for source, suffix in ((s.harm, ""), (s.harm_exact, "_exact")):
        if source is not None:
            out.update({f"{k}{suffix}": float(getattr(source, k)) for k in labels.harm})
    return out


def _record(
    frame: StereoFrame, k: int, s: Sample | DriftSample, spec: RunSpec, split: str
) -> SampleRecord:
    """What the shard stores of sample ``k`` (with its epipolar error when asked, and its
    group and position in the ``sequence`` split)."""
    extra = _harm_extra(s, spec.labels)
    seq = spec.sequence if split == SEQUENCE_SPLIT else None
    if spec.with_e_epi:
        e = epipolar_error(s.left, s.right)
        extra.update({"e_epi": e.e_epi, "matches": e.matches})
    label, rect = s.label, s.rectification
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
        R1=rect.R1,
        R2=rect.R2,
        P1=rect.P1,
        P2=rect.P2,
        sequence_id=None if seq is None else seq.group_of(k),
        sequence_pos=None if seq is None else seq.position_of(k),
    )


def _load_drift_frame(
    frame: StereoFrame, spec: RunSpec, split: str
) -> tuple[Image, Image | None, FrameContext]:
    """The raw pair of a drift-path frame and its context; a ``sequence`` frame lies past the
    rendered sequence, so its left image and depth are rendered (its right one is anyway)."""
    if split != SEQUENCE_SPLIT:
        left, right = load_frame(frame)
        verify_channels(frame, left, right, spec.image_shape[2])
        return left, right, _frame_context(frame, spec.labels)
    left, inv_left = render_left(frame, spec.drift)
    labels = spec.labels
    if not labels.harm:
        return left, None, FrameContext()
    depth = inv_left if labels.exact else None
    return left, None, FrameContext(disparities_px=labels.disparities_px, inv_depth_left=depth)


def _write_drift_group(writer: ShardWriter, group: FrameSamples, spec: RunSpec, split: str) -> bool:
    """Write one frame's samples in drift geometry, or of the ``drift`` or ``sequence`` split
    (method section 9); False when its images are bad and ``spec.skip_bad``."""
    frame, (k0, *rest) = group.frame, group.sample_indices
    ds = [disturbance_of(spec, frame.calibration, split, k) for k in group.sample_indices]
    try:
        left, right, ctx = _load_drift_frame(frame, spec, split)
        samples = make_drift_samples(frame, left, right, ds, spec, split)
        first = _with_exact(next(samples), frame, ctx)  # checks the image sizes
    except ImageError:
        if not spec.skip_bad:
            raise
        return False
    writer.append(_record(frame, k0, first, spec, split))
    for k, s in zip(rest, samples, strict=True):
        writer.append(_record(frame, k, _with_exact(s, frame, ctx), spec, split))
    return True


def _with_exact(s: DriftSample, frame: StereoFrame, ctx: FrameContext) -> DriftSample:
    """``s`` with its harm labels over the scene's own depths, when the frame has them."""
    if ctx.inv_depth_left is None:
        return s
    exact = exact_harm_labels_of(
        frame.calibration,
        drift_rig(frame.calibration, s.rectification, s.disturbance),
        s.rectification,
        s.crop,
        ctx.inv_depth_left,
    )
    return replace(s, harm_exact=exact)


def _write_group(writer: ShardWriter, group: FrameSamples, spec: RunSpec, split: str) -> bool:
    """Write the samples of one frame; False when its images are bad and ``spec.skip_bad``."""
    frame, (k0, *rest) = group.frame, group.sample_indices
    try:
        left, right = load_frame(frame)
        verify_channels(frame, left, right, spec.image_shape[2])
        ctx = _frame_context(frame, spec.labels)  # shared by the frame's samples
        first = _make(left, right, frame, k0, spec, split, ctx)  # checks the image sizes
    except ImageError:
        if not spec.skip_bad:
            raise
        return False
    writer.append(_record(frame, k0, first, spec, split))
    del first
    for k in rest:
        s = _make(left, right, frame, k, spec, split, ctx)
        writer.append(_record(frame, k, s, spec, split))
    return True


@dataclass
class WrittenShard:
    """A shard whose samples are written and whose temporary file is closed, not yet committed:
    :meth:`finish` syncs nothing (see :func:`write_shard`), checksums it, renames it into place
    and records its sidecar. It may run in another thread, overlapping the next shard's work."""

    job: ShardJob
    out: Path
    writer: ShardWriter
    skipped: tuple[str, ...]
    seconds: float
    peak_rss_mb: float

    def finish(self) -> ShardResult:
        """Commit the shard (checksum, rename) and write its sidecar; its record."""
        t0 = time.perf_counter()
        sha256 = self.writer.commit()
        job = self.job
        result = ShardResult(
            path=job.path,
            split=job.split,
            start=job.start,
            stop=job.stop,
            count=self.writer.count,
            sha256=sha256,
            fingerprint=job.fingerprint,
            skipped_frames=self.skipped,
            seconds=self.seconds + time.perf_counter() - t0,
            peak_rss_mb=self.peak_rss_mb,
        )
        write_sidecar(self.out, job, result)
        return result

    def abort(self) -> None:
        """Remove the temporary shard (a run that stops before :meth:`finish`)."""
        self.writer.abort()


def write_shard(job: ShardJob, spec: RunSpec) -> WrittenShard:
    """Make the samples of one shard and write them under the shard's temporary name.

    Reads each frame's images once and makes its samples in order. An unreadable frame (or one
    whose size does not match its calibration) raises :class:`ImageError` naming the file, and
    the temporary shard is removed; with ``spec.skip_bad`` the frame is skipped and listed in
    the result instead. Nothing appears under the shard's name before
    :meth:`WrittenShard.finish`.
    """
    cv2.setNumThreads(1)
    _reset_peak_rss()  # so that peak_rss_mb is this task's, not the worker's earlier work
    t0 = time.perf_counter()
    out = Path(spec.out)
    layout = ShardLayout(
        spec.image_shape,
        spec.compression,
        (*spec.labels.extra_labels, *(("e_epi", "matches") if spec.with_e_epi else ())),
        rectification=True,
        sequence=job.split == SEQUENCE_SPLIT,
    )
    drift = uses_drift(spec.labels.geometry, job.split)
    writer = ShardWriter(
        out / job.path,
        layout,
        capacity=job.capacity,
        attrs={**spec.info.to_attrs(), "split": job.split},
        fsync=False,  # resume re-verifies each kept shard's sha256 instead (see ShardWriter)
        defer_commit=True,
    )
    with writer:
        skipped = [
            str(g.frame.frame_id)
            for g in job.groups
            if not (
                _write_drift_group(writer, g, spec, job.split)
                if drift
                else _write_group(writer, g, spec, job.split)
            )
        ]
    return WrittenShard(job, out, writer, tuple(skipped), time.perf_counter() - t0, _peak_rss_mb())


def run_shard(job: ShardJob, spec: RunSpec) -> ShardResult:
    """Make and write one shard, commit it, record its sidecar, return its record
    (:func:`write_shard`, then :meth:`WrittenShard.finish`)."""
    return write_shard(job, spec).finish()

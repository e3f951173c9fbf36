"""Where the shard tasks run: in this process, in joblib ``loky`` processes, or on Dask (a
scheduler address or a local cluster). Results arrive in completion order. The worker
processes of loky and of the local Dask cluster leave Ctrl-C to the generating process and end
once it is gone (:mod:`calq_common.workers`; :mod:`calq_datagen.run.dask_watch`)."""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

import cv2

from calq_common.errors import ConfigError, ShardError
from calq_common.workers import exit_with_parent, init_worker
from calq_datagen.run.output import ShardResult
from calq_datagen.run.plan import ShardJob
from calq_datagen.run.spec import RunSpec
from calq_datagen.run.worker import WrittenShard, forget_frames, run_shard, write_shard

T = TypeVar("T")

BACKENDS = ("loky", "dask")
__all__ = ["BACKENDS", "execute", "exit_with_parent", "run_task"]


def execute(
    pending: Sequence[ShardJob],
    spec: RunSpec,
    workers: int,
    backend: str,
    scheduler: str | None,
) -> Iterator[ShardResult]:
    """Run ``pending`` with ``workers`` processes of ``backend``; yield each result as it ends."""
    if not pending:
        return
    if backend == "dask":
        yield from _execute_dask(pending, spec, workers, scheduler)
        return
    if workers == 1:
        threads = cv2.getNumThreads()
        try:
            yield from _execute_here(pending, spec)
        finally:
            cv2.setNumThreads(threads)
            forget_frames()
        return
    from joblib import Parallel, delayed

    parallel = Parallel(
        n_jobs=workers,
        backend="loky",
        return_as="generator_unordered",
        initializer=init_worker,
        initargs=(os.getpid(),),
    )
    yield from parallel(delayed(run_task)(job, spec) for job in pending)


def _execute_here(pending: Sequence[ShardJob], spec: RunSpec) -> Iterator[ShardResult]:
    """The shards one after another in this process, each one's commit (checksum, rename,
    sidecar) in a second thread while the next one's samples are made: the checksum re-reads
    the whole file, a sixth of a shard's time at half size, and the samples are made mostly
    outside the GIL (OpenCV, hashlib release it). A result is yielded once its shard is in
    place; on an error or an interrupt the commit under way is waited for (so its shard is
    whole and recorded, or gone) before the exception goes on."""
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="calq-commit") as committer:
        running: Future[ShardResult] | None = None
        try:
            for job in pending:
                written = _guarded(job, spec, write_shard)
                try:
                    if running is not None:
                        done, running = running, None
                        yield done.result()
                except BaseException:
                    written.abort()  # the run stops: the shard just written is not committed
                    raise
                running = committer.submit(_commit, written, spec)
            if running is not None:
                done, running = running, None
                yield done.result()
        finally:
            if running is not None:
                with contextlib.suppress(BaseException):
                    running.result()  # the commit under way ends before the error goes on


def _commit(written: WrittenShard, spec: RunSpec) -> ShardResult:
    """:meth:`WrittenShard.finish`, a full disk reported as :func:`run_task` says."""
    return _guarded(written.job, spec, lambda _job, _spec: written.finish())


def _disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) is the file system running out of space."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(seen) or "errno = 28" in str(seen):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def run_task(job: ShardJob, spec: RunSpec) -> ShardResult:
    """:func:`run_shard`, with a full disk reported as one line naming the shard and about
    how much space it needs (both images of every sample, uncompressed)."""
    return _guarded(job, spec, run_shard)


def _guarded(job: ShardJob, spec: RunSpec, step: Callable[[ShardJob, RunSpec], T]) -> T:
    """``step(job, spec)``, a full disk reported as :func:`run_task` says."""
    try:
        return step(job, spec)
    except (OSError, ShardError, RuntimeError) as exc:
        if not _disk_full(exc):
            raise
        H, W, C = spec.image_shape
        mb = job.capacity * 2 * H * W * C / 1e6
        raise ShardError(
            f"disk full writing {os.path.join(spec.out, job.path)} (needed about {mb:.1f} MB)"
        ) from None


def _execute_dask(
    pending: Sequence[ShardJob], spec: RunSpec, workers: int, scheduler: str | None
) -> Iterator[ShardResult]:
    try:
        import logging

        from distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ConfigError(
            "--backend dask needs the dask and distributed packages (pip install calq[dask])"
        ) from exc
    with contextlib.ExitStack() as stack:
        if scheduler:
            try:
                client = stack.enter_context(Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as exc:
                raise ConfigError(
                    f"--scheduler {scheduler}: cannot reach the Dask scheduler ({exc})"
                ) from exc
        else:
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=workers,
                    threads_per_worker=1,
                    processes=True,
                    dashboard_address=None,
                    silence_logs=logging.ERROR,
                )
            )
            client = stack.enter_context(Client(cluster))
            from calq_datagen.run.dask_watch import ExitWithParent

            client.register_plugin(ExitWithParent(os.getpid()))
        futures = [client.submit(run_task, job, spec, pure=False) for job in pending]
        for fut in as_completed(futures):
            yield fut.result()

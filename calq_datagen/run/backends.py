"""Where the shard tasks run: in this process, in joblib ``loky`` processes, or on Dask (a
scheduler address or a local cluster). Results arrive in completion order."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import cv2

from calq_common.errors import ConfigError
from calq_datagen.run.output import ShardResult
from calq_datagen.run.plan import ShardJob
from calq_datagen.run.worker import RunSpec, run_shard

BACKENDS = ("loky", "dask")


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
            for job in pending:
                yield run_shard(job, spec)
        finally:
            cv2.setNumThreads(threads)
        return
    from joblib import Parallel, delayed

    parallel = Parallel(n_jobs=workers, backend="loky", return_as="generator_unordered")
    yield from parallel(delayed(run_shard)(job, spec) for job in pending)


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
        futures = [client.submit(run_shard, job, spec, pure=False) for job in pending]
        for fut in as_completed(futures):
            yield fut.result()

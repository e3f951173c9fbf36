"""The Dask backend's watchdog for a lost parent (imported only with ``--backend dask``).

The local cluster's workers are processes of the generating process. A worker plugin runs
:func:`~calq_common.workers.init_worker` in each (those that start later too): a Ctrl-C is left
to the generating process, and once that is gone -- killed with SIGKILL, which runs no cleanup
-- its workers end within a second instead of finishing their shards for no one. distributed
has a monitor of its own in its processes; calq's does not rest on that internal.
"""

from __future__ import annotations

from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

from calq_common.workers import init_worker


class ExitWithParent(WorkerPlugin):
    """Leaves Ctrl-C to the process ``parent`` (the generator) and ends each worker process
    once it is gone."""

    name = "calq-exit-with-parent"

    def __init__(self, parent: int) -> None:
        self.parent = parent

    def setup(self, worker: Any) -> None:
        init_worker(self.parent)

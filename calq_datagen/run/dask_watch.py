"""The Dask backend's watchdog for a lost parent (imported only with ``--backend dask``).

The local cluster's workers are processes of the generating process. A worker plugin starts
:func:`~calq_datagen.run.backends.exit_with_parent` in each (those that start later too): once
the generating process is gone -- killed with SIGKILL, which runs no cleanup -- its workers end
within a second instead of finishing their shards for no one. distributed has a monitor of its
own in its processes; calq's does not rest on that internal.
"""

from __future__ import annotations

from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

from calq_datagen.run.backends import exit_with_parent


class ExitWithParent(WorkerPlugin):
    """Ends each worker process once the process ``parent`` (the generator) is gone."""

    name = "calq-exit-with-parent"

    def __init__(self, parent: int) -> None:
        self.parent = parent

    def setup(self, worker: Any) -> None:
        exit_with_parent(self.parent)

"""``calq-datagen``: the command-line face of calq_datagen.

Each verb is a thin layer over one library function: it loads, calls and saves. The verbs live
in the modules of this package by area; each adds its commands to the group :data:`cli`
(:mod:`calq_datagen.cli.group`), and importing this package imports them all.
"""

from __future__ import annotations

from calq_common.cli import run_cli
from calq_datagen.cli import (  # noqa: F401  (each adds its verbs to cli)
    analysis,
    calib,
    dataset,
    drift,
    geometry,
    odometry,
    pipelines,
    source,
)
from calq_datagen.cli.group import cli

__all__ = ["cli", "main"]


def main(args: list[str] | None = None) -> None:
    """The ``calq-datagen`` console script."""
    run_cli(cli, args)

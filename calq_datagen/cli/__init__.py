"""``calq-datagen``: the command-line face of calq_datagen.

Each verb is a thin layer over one library function: it loads, calls and saves. The verbs live
in the modules of this package by area and register themselves on :data:`cli`.
"""

from __future__ import annotations

import click

from calq_common.cli import run_cli
from calq_datagen import __version__


@click.group(name="calq-datagen")
@click.version_option(__version__, prog_name="calq-datagen")
def cli() -> None:
    """Generate CalQNet training data: calibrations, rectification, WODE labels, shards."""


def _register() -> None:
    # Imported for their side effect: each module adds its commands to ``cli``.
    from calq_datagen.cli import (  # noqa: F401
        analysis,
        calib,
        dataset,
        drift,
        geometry,
        odometry,
        sequence,
    )


def main(args: list[str] | None = None) -> None:
    _register()
    run_cli(cli, args)

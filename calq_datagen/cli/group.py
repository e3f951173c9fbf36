"""The ``calq-datagen`` click group: the verb modules of :mod:`calq_datagen.cli` import it and
add their commands to it (the package's ``__init__`` imports them all)."""

from __future__ import annotations

import click

from calq_datagen import __version__


@click.group(name="calq-datagen")
@click.version_option(__version__, prog_name="calq-datagen")
def cli() -> None:
    """Generate CalQNet training data: calibrations, rectification, WODE labels, shards."""

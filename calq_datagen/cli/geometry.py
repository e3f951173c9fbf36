"""calq-datagen verbs (geometry)."""

from calq_datagen.cli import cli  # noqa: F401

"""calq-datagen verbs (dataset)."""

from calq_datagen.cli import cli  # noqa: F401

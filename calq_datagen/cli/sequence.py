"""calq-datagen verbs (sequence)."""

from calq_datagen.cli import cli  # noqa: F401

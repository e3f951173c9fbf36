"""calq-datagen verbs (analysis)."""

from calq_datagen.cli import cli  # noqa: F401

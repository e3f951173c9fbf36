"""calq-datagen verbs (calib)."""

from calq_datagen.cli import cli  # noqa: F401

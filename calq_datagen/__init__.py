"""calq_datagen: semi-synthetic CalQNet training data from real stereo frames."""

__version__ = "0.1.0"

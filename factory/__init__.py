"""physim factory: a self-supervised data factory for robot perception."""

__version__ = "0.1.0"

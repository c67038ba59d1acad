"""The study platform: protocol files, counterbalanced schedule, storage, trial loop, CLI."""

__version__ = "0.1.0"

"""Training: the run config, the trainer (resume, selection) and run directories.

Import the trainer from :mod:`mhch.training.trainer`; this package only exposes the config
so that importing it stays light.
"""

from mhch.training.config import RunConfig

__all__ = ["RunConfig"]

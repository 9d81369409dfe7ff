"""The Causal-Enhance Module (CEM): wraps any MHCH model with a user-state adjustment and a
cost simulator, adding no parameters. ``mhch.cem.variants`` registers the cem-* model names."""

from mhch.cem.config import CEMConfig, CEMSettings
from mhch.cem.module import CEM, CEMStreamState

__all__ = ["CEM", "CEMConfig", "CEMSettings", "CEMStreamState"]

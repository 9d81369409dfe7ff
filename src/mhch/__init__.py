"""mhch: Machine-Human Chatting Handoff (CEM, DAMI, RSSN) in PyTorch.

The Python API (:mod:`mhch.api`): ``mhch.load(run_dir)``, ``mhch.train(...)``,
``mhch.evaluate(...)`` and ``mhch.metrics``. They are looked up on first use, so that
``import mhch`` (and ``mhch --help``) load neither torch nor the models.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_API = ("load", "train", "evaluate", "metrics", "Predictor", "Stream", "TrainResult")
__all__ = ["Predictor", "Stream", "TrainResult", "__version__", "evaluate", "load", "metrics", "train"]

if TYPE_CHECKING:
    from mhch.api import Predictor, Stream, TrainResult, evaluate, load, metrics, train


def __getattr__(name: str) -> Any:
    if name in _API:
        import mhch.api

        return getattr(mhch.api, name)
    raise AttributeError(f"module 'mhch' has no attribute {name!r}")


def __dir__() -> list[str]:  # the lazy API names too, for tab completion
    return sorted({*globals(), *_API})

"""``import mhch.metrics`` / ``from mhch.metrics import macro_f1``: the metric functions of
:mod:`mhch.evaluation.metrics`, under the name the API gives them (``mhch.metrics``).

This module stands aside for that one: both names are the same module object, whichever is
imported first, so ``mhch.metrics is mhch.evaluation.metrics``. Type checkers read the names
from the import under TYPE_CHECKING.
"""

import sys
from typing import TYPE_CHECKING

from mhch.evaluation import metrics as _metrics

if TYPE_CHECKING:
    from mhch.evaluation.metrics import *  # noqa: F403
    from mhch.evaluation.metrics import __all__ as __all__

sys.modules[__name__] = _metrics

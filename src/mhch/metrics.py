"""``import mhch.metrics`` / ``from mhch.metrics import macro_f1``: the metric functions of
:mod:`mhch.evaluation.metrics`, under the name the API gives them (``mhch.metrics``).

This module stands aside for that one: both names are the same module object, whichever is
imported first, so ``mhch.metrics is mhch.evaluation.metrics``.
"""

import sys

from mhch.evaluation import metrics as _metrics

sys.modules[__name__] = _metrics

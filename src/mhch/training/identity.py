"""What a run *is*, said once: the name of its directory and the setting it belongs to.

A run is its model, dataset, fold and seed plus every config field that changes its result
and differs from the default. Two ids are built on that one identity:

- :func:`run_id` names a run directory: ``{model}-{data}-fold{k}-seed{s}``, plus
  ``-{hash}`` (8 hex digits) of the non-default fields when there are any. The same config
  always gives the same name, so a grid finds its finished runs again.
- :func:`setting_id` names the setting a run belongs to in a report: the same hash, taken
  over a run's saved (resolved) ``config.json`` with fold, seed and the swept parameters left
  out. For a grid's run at the default ``eta_c`` it is the hash its directory name ends with,
  so a report row can be matched to its directories; the sweep's runs share the id of their
  main-grid sibling.

Where the data lives and on which device a run went (``data_dir``, ``device``) are never
part of it.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Mapping
from contextlib import suppress
from pathlib import Path
from typing import Any

from mhch.training.config import RunConfig

# Fields that say where or how, not what: never hashed (model, data, fold and seed are
# spelled out in the run's name instead).
NOT_IDENTITY: tuple[str, ...] = ("model", "data", "fold", "seed", "data_dir", "device")
HASH_LENGTH = 8
# Model parameters a report sweeps over within one setting (Fig. 3).
SWEPT_PARAMS: tuple[str, ...] = ("eta_c",)
# The setting id of a run with no non-default field (its directory name has no hash).
DEFAULT_SETTING = "default"

_DATA_FILE_SUFFIXES = (".json", ".jsonl")


def data_slug(data: str) -> str:
    """A dataset as it appears in a run's name: the registry name, or a dialogue file's stem,
    with every run of other characters than letters, digits and dots turned into one ``_``."""
    stem = Path(data).stem if data.endswith(_DATA_FILE_SUFFIXES) else data
    return re.sub(r"[^A-Za-z0-9.]+", "_", stem).strip("_") or "data"


def digest(fields: Mapping[str, Any]) -> str:
    """The short hash of identity fields (canonical JSON: sorted keys)."""
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:HASH_LENGTH]


def _differing(current: Mapping[str, Any], base: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in current.items() if k not in NOT_IDENTITY and (k not in base or v != base[k])}


def identity(config: RunConfig) -> dict[str, Any]:
    """The fields of a config that change its result, beyond model/data/fold/seed, and differ
    from RunConfig's defaults (an unset optimiser field is the default, whatever its value)."""
    base = RunConfig(model=config.model, data=config.data).model_dump(mode="json")
    return _differing(config.model_dump(mode="json"), base)


def config_hash(config: RunConfig) -> str | None:
    """The hash a run directory name ends with, or None for a run at every default."""
    fields = identity(config)
    return digest(fields) if fields else None


def run_id(config: RunConfig) -> str:
    """``{model}-{data}-fold{k}-seed{s}``, plus ``-{hash}`` of the non-default settings."""
    name = f"{config.model}-{data_slug(config.data)}-fold{config.fold}-seed{config.seed}"
    extra = config_hash(config)
    return name if extra is None else f"{name}-{extra}"


def _resolved_defaults(model: str, data: str) -> dict[str, Any]:
    """A model's defaults as a saved config holds them: RunConfig's, with the optimiser fields
    filled from the model's documented TrainingDefaults (as the trainer saves a config)."""
    base = RunConfig(model=model, data=data)
    with suppress(KeyError):  # a model this installation does not know: compare with the unset fields
        base = base.resolved()
    return base.model_dump(mode="json")


def setting_fields(config: Mapping[str, Any], ignore: Iterable[str] = SWEPT_PARAMS) -> dict[str, Any]:
    """The identity fields of a saved ``config.json`` (a resolved config, as a dict) without
    the model parameters named in ``ignore``. Every field the file holds counts, so a field
    this version does not know still separates settings."""
    model, data = str(config.get("model", "")), str(config.get("data", ""))
    current = dict(config)
    ignored = set(ignore)
    params = dict(config.get("model_params") or {})
    current["model_params"] = {k: v for k, v in params.items() if k not in ignored}
    return _differing(current, _resolved_defaults(model, data))


def setting_id(config: Mapping[str, Any] | RunConfig, ignore: Iterable[str] = SWEPT_PARAMS) -> str:
    """The id of the setting a run belongs to: :func:`digest` of :func:`setting_fields`, or
    :data:`DEFAULT_SETTING` when the run is at every default. Fold and seed never count."""
    if isinstance(config, RunConfig):
        with suppress(KeyError):  # an unknown model: its unset fields stay unset, as in the defaults
            config = config.resolved()
        config = config.model_dump(mode="json")
    fields = setting_fields(config, ignore)
    return digest(fields) if fields else DEFAULT_SETTING

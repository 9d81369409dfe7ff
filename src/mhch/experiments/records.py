"""Reading run directories for the report, and grouping their runs.

Reads OUT/runs/*/{config.json, meta.json, metrics.json} (nothing else: no model, no data).
Runs are grouped by model, dataset and setting (:func:`mhch.training.identity.setting_id`:
every config field that changes a result, except fold, seed and eta_c), so runs of different
grids in one directory never pool.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mhch.catalog import get_spec
from mhch.experiments.paper_numbers import PAPER_ETA_C
from mhch.experiments.stats import Summary, summarize
from mhch.training.identity import SWEPT_PARAMS, setting_id
from mhch.training.rundir import CONFIG, META, METRICS

RUNS_DIR = "runs"
# The training fields a like-for-like pair must share; the settings table shows them (the first six
# in columns, the rest when set, model_params in a column of their own). Fields that change what a
# run trains on belong here too.
TRAINING_FIELDS: tuple[str, ...] = (
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "max_steps_per_epoch",
    "threshold",
    "handoff_class_weight",
    "word_vectors",
    "extra_train",
    "extra_train_labels",
    "word2vec_extra_text",
    "word2vec_epochs",
)


class ReportError(ValueError):
    """The output directory holds nothing a report can be built from."""


@dataclass(frozen=True)
class RunRecord:
    name: str
    model: str
    data: str
    fold: int
    seed: int
    setting: str  # setting_id of the saved config: without fold, seed and eta_c
    eta_c: float | None  # CEM models only
    protocol: str
    preset: str
    metrics: dict[str, float]
    training: dict[str, Any] = field(default_factory=dict)  # TRAINING_FIELDS + model_params
    selected_epoch: int | None = None  # metrics.json's selected_epoch
    # metrics.json's "degenerate" (test predictions all one class): "never_transfers",
    # "always_transfers" or None; degenerate_recorded is False for a run written before the flag
    degenerate: str | None = None
    degenerate_recorded: bool = False

    @property
    def key(self) -> tuple[int, int]:
        """What runs are paired by in a paired t-test."""
        return (self.fold, self.seed)

    def value(self, metric: str) -> float | None:
        v = self.metrics.get(metric)
        return None if v is None or v != v else float(v)  # NaN (e.g. an undefined AUC) = missing


@dataclass
class LoadedRuns:
    records: list[RunRecord]
    incomplete: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _read_json(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _data_key(data: str) -> str:
    return Path(data).name if data.endswith((".json", ".jsonl")) else data


def is_cem(model: str) -> bool:
    """Whether a registered model is a CEM model; a model this installation does not know
    is not (the report only reads its files)."""
    try:
        return get_spec(model).is_cem
    except KeyError:
        return False


def _preset(config: dict[str, Any], meta: dict[str, Any]) -> str:
    """How the model was configured, as a row label: the CEM preset and/or the model mode."""
    params = config.get("model_params") or {}
    preset = meta.get("model_preset") or params.get("preset")
    mode = meta.get("model_mode") or params.get("mode") or (params.get("backbone") or {}).get("mode")
    if is_cem(str(config.get("model", ""))) and preset is None:
        preset = "paper"
    parts = [f"{preset} preset"] if preset else []
    if mode:
        parts.append(str(mode))
    elif meta.get("model_causal") is not None:  # a model with no mode switch (HRN, DialogueRNN)
        parts.append("causal" if meta["model_causal"] else "faithful")
    return ", ".join(parts) or "default"


def _eta_c(config: dict[str, Any]) -> float | None:
    if not is_cem(str(config.get("model", ""))):
        return None
    return float((config.get("model_params") or {}).get("eta_c", PAPER_ETA_C))


def _record(run_dir: Path) -> RunRecord:
    config = _read_json(run_dir / CONFIG)
    meta = _read_json(run_dir / META) if (run_dir / META).exists() else {}
    metrics = _read_json(run_dir / METRICS)
    if not isinstance(config, dict) or not isinstance(metrics, dict) or not isinstance(meta, dict):
        raise ValueError("expected JSON objects")
    meta_fold = meta.get("fold")
    epoch = metrics.get("selected_epoch")
    flag = metrics.get("degenerate")
    return RunRecord(
        name=run_dir.name,
        model=str(config["model"]),
        data=_data_key(str(config["data"])),
        fold=int(meta_fold if meta_fold is not None else config.get("fold", 0)),
        seed=int(config.get("seed", 0)),
        setting=setting_id(config),
        eta_c=_eta_c(config),
        protocol=str(meta.get("protocol", "unknown protocol")),
        preset=_preset(config, meta),
        metrics={k: float(v) for k, v in metrics.items() if isinstance(v, int | float)},
        training={k: config.get(k) for k in TRAINING_FIELDS}
        | {"model_params": config.get("model_params") or {}},
        selected_epoch=epoch if isinstance(epoch, int) and not isinstance(epoch, bool) else None,
        degenerate=str(flag) if flag else None,
        degenerate_recorded="degenerate" in metrics,
    )


def load_runs(out_dir: Path) -> LoadedRuns:
    """Every complete run under OUT/runs/ (a run is complete once metrics.json exists)."""
    runs_dir = Path(out_dir) / RUNS_DIR
    if not runs_dir.is_dir():
        out = Path(out_dir)
        if (out / METRICS).exists():
            raise ReportError(
                f"{out_dir}: is one run directory; `mhch evaluate {out_dir}` shows its metrics, and "
                f"`mhch report` takes the folder that holds {RUNS_DIR}/"
            )
        if any(out.glob(f"*/{METRICS}")):
            hint = (
                f"`mhch report {out.parent}`" if out.name == RUNS_DIR else f"move them into {out / RUNS_DIR}/"
            )
            raise ReportError(
                f"{out_dir}: holds run directories itself, not a {RUNS_DIR}/ folder of them; {hint}"
            )
        raise ReportError(f"{out_dir}: no {RUNS_DIR}/ directory; run `mhch reproduce --out {out_dir}` first")
    loaded = LoadedRuns(records=[])
    for run_dir in sorted(p for p in runs_dir.iterdir() if p.is_dir()):
        if not (run_dir / METRICS).exists():
            loaded.incomplete.append(run_dir.name)
            continue
        try:
            record = _record(run_dir)
        except (OSError, ValueError, KeyError, TypeError) as err:
            loaded.problems.append(f"{run_dir.name}: unreadable run directory ({err}); left out")
            continue
        loaded.records.append(record)
    return loaded


# ---------------------------------------------------------------------------------------------
# Grouping


@dataclass
class Group:
    """The runs of one model on one dataset in one setting (and one eta_c)."""

    model: str
    data: str
    setting: str
    runs: list[RunRecord]

    def values(self, metric: str) -> list[float]:
        return [v for r in self.runs if (v := r.value(metric)) is not None]

    def by_key(self, metric: str) -> dict[tuple[int, int], float]:
        return {r.key: v for r in self.runs if (v := r.value(metric)) is not None}

    def summary(self, metric: str) -> Summary | None:
        values = self.values(metric)
        return summarize([100.0 * v for v in values]) if values else None

    @property
    def degenerate_runs(self) -> int:
        """How many runs' test predictions were all one class (metrics.json ``degenerate``)."""
        return sum(1 for r in self.runs if r.degenerate)

    @property
    def unrecorded_degenerate(self) -> int:
        """Runs whose metrics.json predates the ``degenerate`` flag: not known either way."""
        return sum(1 for r in self.runs if not r.degenerate_recorded)

    @property
    def selected_epochs(self) -> list[int]:
        return [r.selected_epoch for r in self.runs if r.selected_epoch is not None]

    @property
    def model_params(self) -> dict[str, Any]:
        """The setting's model parameters as its config.json gives them, without the swept ones
        (eta_c), which are the same for every run of the group."""
        params = self.runs[0].training.get("model_params") or {}
        return {k: v for k, v in params.items() if k not in SWEPT_PARAMS}

    @property
    def training_fields(self) -> dict[str, Any]:
        return {k: self.runs[0].training.get(k) for k in TRAINING_FIELDS}

    @property
    def protocol(self) -> str:
        return ", ".join(sorted({r.protocol for r in self.runs}))

    @property
    def preset(self) -> str:
        return ", ".join(sorted({r.preset for r in self.runs}))

    @property
    def folds_and_seeds(self) -> str:
        folds = sorted({r.fold for r in self.runs})
        seeds = sorted({r.seed for r in self.runs})
        return f"folds {_ranges(folds)} x seeds {_ranges(seeds)}"


def _ranges(values: Sequence[int]) -> str:
    if len(values) > 2 and list(values) == list(range(values[0], values[-1] + 1)):
        return f"{values[0]}-{values[-1]}"
    return ",".join(str(v) for v in values)


def main_groups(records: Iterable[RunRecord]) -> list[Group]:
    """Groups of the main grid: CEM runs at the paper's eta_c only (the others are the sweep)."""
    buckets: dict[tuple[str, str, str], list[RunRecord]] = defaultdict(list)
    for r in records:
        if r.eta_c is None or abs(r.eta_c - PAPER_ETA_C) < 1e-12:
            buckets[(r.model, r.data, r.setting)].append(r)
    return [Group(m, d, s, runs) for (m, d, s), runs in buckets.items()]


def sweep_groups(records: Iterable[RunRecord]) -> dict[tuple[str, str, str], dict[float, Group]]:
    """(model, data, setting) -> eta_c -> group, where at least two eta_c values were run. Each
    value keeps only its runs on the folds every value has (a sweep on fold 0 beside a five-fold
    grid at the paper's eta_c compares fold 0 with fold 0), unless the values share no fold."""
    buckets: dict[tuple[str, str, str], dict[float, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.eta_c is not None:
            buckets[(r.model, r.data, r.setting)][r.eta_c].append(r)
    sweeps: dict[tuple[str, str, str], dict[float, Group]] = {}
    for key, by_eta in sorted(buckets.items()):
        if len(by_eta) < 2:
            continue
        common = set.intersection(*({r.fold for r in runs} for runs in by_eta.values()))
        sweeps[key] = {
            eta: Group(key[0], key[1], key[2], [r for r in runs if not common or r.fold in common])
            for eta, runs in sorted(by_eta.items())
        }
    return sweeps


def find(groups: Sequence[Group], model: str, data: str) -> list[Group]:
    return [g for g in groups if g.model == model and g.data == data]


# ---------------------------------------------------------------------------------------------
# CEM against its backbones (docs/design/cem.md D21)


@dataclass
class BackboneComparison:
    """A CEM group, the baseline group its t-tests are against, and the reference rows.

    ``like_for_like`` says whether ``tested`` is the CEM model's like-for-like backbone
    (``ModelSpec.like_for_like``: the backbone exactly as the CEM model runs it); when no such
    runs exist on the dataset, ``tested`` is the documented backbone and ``note`` says so.
    ``references`` are the documented backbone's groups, shown beside the like-for-like one.
    """

    cem: Group
    tested: Group
    like_for_like: bool
    references: list[Group]
    note: str | None = None


def _backbone_names(cem_model: str) -> tuple[str | None, str | None]:
    """(like-for-like name, documented backbone name) of a CEM model; (None, None) for a model
    this installation does not know or one that is not CEM."""
    try:
        spec = get_spec(cem_model)
    except KeyError:
        return None, None
    return spec.like_for_like, spec.backbone


def _same_setting(cem: Group, base: Group) -> bool:
    """Whether a like-for-like group ran as the CEM group did: the same training fields and, as
    its model parameters, the CEM group's backbone parameters."""
    backbone = cem.model_params.get("backbone") or {}
    return base.training_fields == cem.training_fields and base.model_params == backbone


def backbone_comparisons(groups: Sequence[Group], cem_model: str) -> list[BackboneComparison]:
    """Every group of ``cem_model``, per dataset, with the baseline its t-tests are against.

    The baseline is the like-for-like backbone; of its settings, those that ran as the CEM
    group did (:func:`_same_setting`) when there are any, else every one (and a note says so).
    Without like-for-like runs on the dataset the documented backbone is tested instead, with a
    note. A CEM group with neither gets no comparison.
    """
    like_name, documented_name = _backbone_names(cem_model)
    found: list[BackboneComparison] = []
    for cem in sorted((g for g in groups if g.model == cem_model), key=lambda g: (g.data, g.setting)):
        like = sorted(find(groups, like_name, cem.data) if like_name else [], key=lambda g: g.setting)
        documented = sorted(
            find(groups, documented_name, cem.data) if documented_name else [], key=lambda g: g.setting
        )
        if like:
            matched = [g for g in like if _same_setting(cem, g)]
            note = None
            if not matched:
                note = (
                    f"no {like_name} setting ran with this setting's training fields and backbone "
                    "parameters; compared with each of its settings"
                )
            for base in matched or like:
                found.append(BackboneComparison(cem, base, True, documented, note))
        elif documented:
            note = (
                f"no like-for-like runs ({like_name}) on this dataset: the tests are against the "
                f"documented backbone ({documented_name}), which differs from {cem_model} in more "
                "than CEM"
                if like_name
                else None
            )
            # of its settings, those trained as this CEM setting was (a grid rerun at other epochs
            # beside the first) when there are any: not every CEM setting against every one
            same_training = [g for g in documented if g.training_fields == cem.training_fields]
            for base in same_training or documented:
                found.append(BackboneComparison(cem, base, False, [], note))
    return found

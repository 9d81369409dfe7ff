"""Experiment grids: which runs make up a reproduction, read from a small TOML file.

A grid is the product model x dataset x fold x seed, plus an optional parameter sweep.
Schema (every table but ``[grid]`` is optional)::

    [grid]
    name = "quick"                      # default: the file's stem
    datasets = ["makeup2", "clothing"]  # registry names, or paths to .json/.jsonl dialogue files
    models = ["rssn", "cem-rssn-full", "dami"]
    folds = [0]                         # public-subset folds (an original split ignores them)
    seeds = [0, 1]
    n_folds = 5
    fallback_dataset = "synth"          # stands in for a named dataset whose files are missing
    skip_missing = false                # without a fallback: drop missing datasets (true) or fail

    [restrict]                          # the datasets a model runs on (a dataset given with
    rssn = ["makeup2"]                  # --data that the file does not list is open to all)

    [overrides]                         # RunConfig fields applied to every run
    epochs = 2                          # (unset: the model's documented TrainingDefaults)
    batch_size = 16
    max_steps_per_epoch = 10

    [model_overrides.rssn]              # RunConfig fields for one model's runs (win over
    batch_size = 32                     # [overrides])

    [params.rssn]                       # model parameters, validated by the model's config
    hidden = 16

    [sweep]                             # the Fig. 3 sensitivity sweep
    model = "cem-rssn-full"             # must also be one of grid.models
    param = "eta_c"                     # default
    values = [0.0, 0.1, 1.0]
    datasets = ["makeup2"]              # default: every dataset the model runs on
    seeds = [0]                         # default: the grid's seeds (--seeds narrows both)

Each run's directory name is derived from its config alone
(:func:`mhch.training.identity.run_id`), so the same cell always maps to the same directory
and a finished run is found again.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from mhch.training.config import RunConfig
from mhch.training.identity import run_id
from mhch.validation import describe_errors

PROFILES: tuple[str, ...] = ("quick", "paper")

# RunConfig fields a grid may set for every run ([overrides]); the others are the grid's axes.
OVERRIDABLE = (
    "epochs",
    "batch_size",
    "lr",
    "weight_decay",
    "max_steps_per_epoch",
    "threshold",
    "dami_shuffle_bug",
    "text",
    "word_vectors",
    "device",
    "extra_train",
    "extra_train_labels",
    "word2vec_extra_text",
    "word2vec_epochs",
)


class GridError(ValueError):
    """A grid file or grid request that cannot be expanded; the message names the file."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class GridSection(_Strict):
    name: str | None = None
    datasets: list[str] = Field(min_length=1)
    models: list[str] = Field(min_length=1)
    folds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1)
    n_folds: int = Field(5, ge=2)
    fallback_dataset: str | None = None
    skip_missing: bool = False

    @model_validator(mode="after")
    def _check(self) -> GridSection:
        for axis in ("datasets", "models", "folds", "seeds"):
            values = getattr(self, axis)
            if len(set(values)) != len(values):
                raise ValueError(f"grid.{axis} lists a value twice: {values}")
        bad = [f for f in self.folds if not 0 <= f < self.n_folds]
        if bad:
            raise ValueError(f"grid.folds {bad} outside 0..{self.n_folds - 1} (n_folds = {self.n_folds})")
        if any(s < 0 for s in self.seeds):
            raise ValueError(f"grid.seeds must be >= 0, got {self.seeds}")
        return self


class SweepSection(_Strict):
    model: str
    param: str = "eta_c"
    values: list[float] = Field(min_length=1)
    datasets: list[str] | None = None
    # A sweep is often run with fewer seeds than the main grid; None: the grid's seeds.
    seeds: list[int] | None = Field(None, min_length=1)


class GridSpec(_Strict):
    """A parsed grid file. ``source`` says where it came from (for messages)."""

    grid: GridSection
    restrict: dict[str, list[str]] = Field(default_factory=dict)
    overrides: dict[str, Any] = Field(default_factory=dict)
    model_overrides: dict[str, dict[str, Any]] = Field(default_factory=dict)
    params: dict[str, dict[str, Any]] = Field(default_factory=dict)
    sweep: SweepSection | None = None
    source: str = "<grid>"
    # The datasets the grid file itself lists (before --data): [restrict] applies to those.
    _declared: list[str] | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _check(self) -> GridSpec:
        tables = {"overrides": self.overrides} | {
            f"model_overrides.{model}": fields for model, fields in self.model_overrides.items()
        }
        for table, fields in tables.items():
            unknown = sorted(set(fields) - set(OVERRIDABLE))
            if unknown:
                raise ValueError(f"{table}: {unknown} cannot be set here; allowed: {', '.join(OVERRIDABLE)}")
        if self.sweep is not None and self.sweep.seeds is not None:
            stray = sorted(set(self.sweep.seeds) - set(self.grid.seeds))
            if stray:
                raise ValueError(f"sweep.seeds {stray} are not among grid.seeds {self.grid.seeds}")
        # Checked on the file as written (narrowing with --models/--data may drop them later):
        # a typo here would silently drop the sweep, or a model's runs.
        from mhch.catalog import model_names

        known = set(model_names())
        typo = next((m for m in self.grid.models if m not in known), None)
        if typo is not None:  # said first: else the tables that name the right model look wrong
            import difflib

            close = difflib.get_close_matches(typo, sorted(known), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(f"grid.models: unknown model {typo!r}{hint}")
        if self.sweep is not None and self.sweep.model not in self.grid.models:
            raise ValueError(f"sweep.model {self.sweep.model!r} is not among grid.models {self.grid.models}")
        # an unknown name in a table is the expansion's error, said as such
        for table, models in (("params", self.params), ("model_overrides", self.model_overrides)):
            idle = [m for m in models if m not in self.grid.models and m in known]
            if idle:  # [params.cem-rssn-u] meant for cem-rssn-full would train a default-size model
                raise ValueError(
                    f"[{table}.{idle[0]}] names a model that grid.models {self.grid.models} does not run; "
                    "add it there, or fix the table's name"
                )
        if self.sweep is not None and self.sweep.datasets is not None:
            unlisted = [d for d in self.sweep.datasets if d not in self.grid.datasets]
            if unlisted:
                raise ValueError(
                    f"sweep.datasets {unlisted} are not among grid.datasets {self.grid.datasets}"
                )
        for model, names in self.restrict.items():
            outside = [d for d in names if d not in self.grid.datasets]
            if outside:
                raise ValueError(
                    f"restrict.{model}: {outside} are not among grid.datasets {self.grid.datasets}"
                )
        return self

    @property
    def name(self) -> str:
        return self.grid.name or Path(self.source).stem

    def narrowed(
        self,
        *,
        datasets: Sequence[str] | None = None,
        models: Sequence[str] | None = None,
        folds: Sequence[int] | None = None,
        seeds: Sequence[int] | None = None,
    ) -> GridSpec:
        """A copy with some axes replaced (the CLI's --data/--models/--folds/--seeds)."""
        update = {
            axis: list(values)
            for axis, values in (
                ("datasets", datasets),
                ("models", models),
                ("folds", folds),
                ("seeds", seeds),
            )
            if values
        }
        if models:  # a typo here is the command line's, not the grid file's: say so
            from mhch.catalog import get_spec

            for model in models:
                try:
                    get_spec(model)
                except KeyError as err:
                    raise GridError(f"--models {','.join(models)}: {err.args[0]}") from None
        merged = self.grid.model_dump() | update
        if datasets:  # datasets asked for by name are never swapped or dropped for missing files
            merged |= {"fallback_dataset": None, "skip_missing": False}
        try:
            grid = GridSection.model_validate(merged)
        except ValidationError as err:
            options = {"datasets": "--data", "models": "--models", "folds": "--folds", "seeds": "--seeds"}
            given = ", ".join(f"{options[axis]} {','.join(map(str, v))}" for axis, v in update.items())
            raise GridError(f"{self.source} with {given}: {describe_errors(err.errors())}") from None
        narrowed = self.model_copy(update={"grid": grid})
        narrowed._declared = self.declared_datasets
        return narrowed

    @property
    def declared_datasets(self) -> list[str]:
        return list(self._declared if self._declared is not None else self.grid.datasets)


def parse_grid(text: str, source: str = "<grid>") -> GridSpec:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise GridError(f"{source}: not valid TOML: {err}") from None
    try:
        return GridSpec.model_validate({**raw, "source": source})
    except ValidationError as err:
        raise GridError(f"{source}: {describe_errors(err.errors())}") from None


def load_grid(path: Path | str) -> GridSpec:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise GridError(f"{path}: cannot read grid file: {err.strerror}") from None
    return parse_grid(text, str(path))


def load_profile(name: str) -> GridSpec:
    """One of the grids shipped with mhch (``quick``, ``paper``)."""
    if name not in PROFILES:
        raise GridError(f"unknown profile {name!r}; profiles: {', '.join(PROFILES)} (or pass --grid FILE)")
    text = (
        resources.files("mhch.experiments")
        .joinpath("grids")
        .joinpath(f"{name}.toml")
        .read_text(encoding="utf-8")
    )
    return parse_grid(text, f"{name}.toml")


# ---------------------------------------------------------------------------------------------
# Expansion


@dataclass(frozen=True)
class GridRun:
    """One cell: the config to train and the name of its directory under OUT/runs/."""

    config: RunConfig
    name: str
    in_sweep: bool = False


@dataclass
class Expansion:
    runs: list[GridRun]
    datasets: list[str]  # the datasets actually used, after fallbacks
    notes: list[str] = field(default_factory=list)  # substitutions, skipped datasets or sweeps


def missing_reason(name: str, data_dir: str | None = None) -> str | None:
    """None when the dataset can be trained on, else why not (files missing, no labels).
    Only file presence is checked, so expanding a grid stays fast."""
    from mhch.data import registry  # imported here: the data layer is only needed to expand

    if name.endswith((".json", ".jsonl")):
        return None if Path(name).expanduser().is_file() else f"dataset file not found: {name}"
    try:
        spec = registry.get_spec(name)
    except ValueError as err:
        raise GridError(str(err)) from None
    if not spec.has_handoff_labels:
        raise GridError(f"dataset {name!r} has no handoff labels, so no MHCH model can be trained on it")
    if not spec.files:  # generated (synth): nothing to find on disk
        return None
    root = registry.resolve_data_dir(data_dir)
    present, missing = registry.present_files(spec, root)
    if any(f.role in ("train", "eval", "test", "archive") for f in present):
        return None
    return registry.missing_message(spec, root, missing)


def has_original_split(name: str, data_dir: str | None = None) -> bool:
    """Whether the dataset's own training part is present, so that the trainer uses the
    original train/eval/test split and ignores the fold."""
    if name.endswith((".json", ".jsonl")):
        return False
    from mhch.data import registry

    spec = registry.get_spec(name)
    present, _ = registry.present_files(spec, registry.resolve_data_dir(data_dir))
    return any(f.role == "train" for f in present)


def dataset_available(name: str, data_dir: str | None = None) -> bool:
    return missing_reason(name, data_dir) is None


def _model_param_defaults(model: str) -> dict[str, Any]:
    try:
        from mhch.catalog import get_spec

        return get_spec(model).config_cls().model_dump(mode="json")
    except Exception:  # an unknown model or one that needs params: keep every given param
        return {}


def _as_param_type(model: str, param: str, value: Any, params: dict[str, Any]) -> Any:
    """A sweep value as the model's config types it (TOML's 8 and the sweep's 8.0 are one integer
    rnn_dim), so a value equal to the main grid's names the same run; as given where it does not
    validate (the grid check reports that) or the model is unknown."""
    try:
        from mhch.catalog import get_spec

        return getattr(get_spec(model).config_cls.model_validate(params | {param: value}), param)
    except Exception:
        return value


def canonical_params(model: str, params: dict[str, Any]) -> dict[str, Any]:
    """Model params without the entries that equal the model's defaults, so that an explicit
    default (e.g. eta_c = 0.01 in a sweep) names the same run as an omitted one."""
    defaults = _model_param_defaults(model)
    return {k: v for k, v in sorted(params.items()) if k not in defaults or defaults[k] != v}


def _make_config(
    spec: GridSpec, model: str, data: str, fold: int, seed: int, params: dict[str, Any], data_dir: str | None
) -> RunConfig:
    try:
        config = RunConfig(
            model=model,
            model_params=canonical_params(model, params),
            data=data,
            data_dir=data_dir,
            fold=fold,
            n_folds=spec.grid.n_folds,
            seed=seed,
            **(spec.overrides | spec.model_overrides.get(model, {})),
        )
    except ValidationError as err:
        raise GridError(f"{spec.source}: run {model} on {data}: {describe_errors(err.errors())}") from None
    from mhch.training.extra_train import check_extra_data  # imports the data layer

    try:  # before anything runs, not at the start of the run that names them
        check_extra_data(config, data)
    except ValueError as err:
        # overrides apply to every dataset of the grid, and extra data belongs to one of them
        hint = (
            "; extra data extends one dataset, so give each dataset a grid file of its own"
            if len(spec.grid.datasets) > 1 and "in the word ids of" in str(err)
            else ""
        )
        raise GridError(f"{spec.source}: run {model} on {data}: {err}{hint}") from None
    return config


def _check_models(spec: GridSpec) -> None:
    """Unknown model names and invalid model params fail here, before anything runs."""
    from mhch.catalog import get_spec

    # A typo in a per-model table would otherwise be ignored without a word.
    tables = (("params", spec.params), ("model_overrides", spec.model_overrides), ("restrict", spec.restrict))
    for table, models in tables:
        for model in models:
            try:
                get_spec(model)
            except KeyError as err:
                raise GridError(f"{spec.source}: [{table}.{model}]: {err.args[0]}") from None
    sweep = spec.sweep
    for model in spec.grid.models:
        try:
            config_cls = get_spec(model).config_cls
        except KeyError as err:
            raise GridError(f"{spec.source}: {err.args[0]}") from None
        params = spec.params.get(model, {})
        try:
            config_cls.model_validate(params)
        except ValidationError as err:
            raise GridError(f"{spec.source}: params.{model}: {describe_errors(err.errors())}") from None
        if sweep is None or sweep.model != model:
            continue
        for i, value in enumerate(sweep.values):  # every value, not the first: each is a run
            try:
                config_cls.model_validate(params | {sweep.param: value})
            except ValidationError as err:
                where = f"sweep.values[{i}] = {value!r} ({sweep.param} of {model})"
                raise GridError(f"{spec.source}: {where}: {describe_errors(err.errors())}") from None


def expand(
    spec: GridSpec,
    *,
    data_dir: str | None = None,
    is_available: Callable[[str], bool] | None = None,
    original_split: Callable[[str], bool] | None = None,
) -> Expansion:
    """Every run of the grid, main grid first (fold and seed outermost), then the sweep;
    identical cells once.

    ``is_available`` / ``original_split`` replace the file checks under ``data_dir`` (tests).
    A dataset with its original split gets only the first fold: every fold would train on
    the same split."""
    g = spec.grid
    _check_models(spec)
    notes: list[str] = []
    substitute: dict[str, str] = {}
    datasets: list[str] = []
    for name in g.datasets:
        if is_available is not None:
            reason = None if is_available(name) else f"dataset {name!r} not found"
        else:
            reason = missing_reason(name, data_dir)
        if reason is None:
            chosen = name
        elif g.fallback_dataset:
            if is_available is None:  # the stand-in must itself be there (a typo, or missing too)
                try:
                    fallback_missing = missing_reason(g.fallback_dataset, data_dir)
                except GridError as err:
                    raise GridError(f"{spec.source}: grid.fallback_dataset: {err}") from None
                if fallback_missing is not None:
                    raise GridError(f"{spec.source}: grid.fallback_dataset: {fallback_missing}")
            chosen = substitute[name] = g.fallback_dataset
            notes.append(f"{reason}: using {g.fallback_dataset!r} instead")
        elif g.skip_missing:
            notes.append(f"{reason}: skipped")
            continue
        else:
            raise GridError(f"{spec.source}: {reason}; or drop it with --data")
        if chosen not in datasets:
            datasets.append(chosen)
    if not datasets:
        raise GridError(f"{spec.source}: none of the grid's datasets is available ({'; '.join(notes)})")

    # A stand-in inherits the restrictions of the dataset it replaces; a dataset the grid
    # file does not list (given with --data) is open to every model.
    restrict = {m: {substitute.get(d, d) for d in ds} for m, ds in spec.restrict.items()}
    declared = {substitute.get(d, d) for d in spec.declared_datasets}

    def runs_on(model: str, data: str) -> bool:
        return model not in restrict or data in restrict[model] or data not in declared

    if original_split is None:
        original_split = (
            (lambda _name: False)
            if is_available is not None
            else (lambda name: has_original_split(name, data_dir))
        )
    single_fold = {d for d in datasets if original_split(d)}
    for d in sorted(single_fold):
        if len(g.folds) > 1:
            notes.append(
                f"dataset {d!r} has its original train/eval/test split: folds ignored, fold {g.folds[0]} only"
            )

    runs: list[GridRun] = []
    seen: set[str] = set()

    def add(model: str, data: str, params: dict, in_sweep: bool, seeds: Sequence[int]) -> None:
        for fold in g.folds[:1] if data in single_fold else g.folds:
            for seed in seeds:
                config = _make_config(spec, model, data, fold, seed, params, data_dir)
                name = run_id(config)
                if name not in seen:
                    seen.add(name)
                    runs.append(GridRun(config=config, name=name, in_sweep=in_sweep))

    for data in datasets:
        for model in g.models:
            if runs_on(model, data):
                add(model, data, spec.params.get(model, {}), in_sweep=False, seeds=g.seeds)
    # Fold and seed outermost: a grid stopped part-way holds whole (fold, seed) blocks of
    # every model, the pairs a comparison needs, not every seed of the first models only.
    runs.sort(key=lambda run: (run.config.fold, run.config.seed))

    sweep = spec.sweep
    if sweep is not None:
        if sweep.model not in g.models:
            notes.append(f"sweep skipped: its model {sweep.model!r} is not among the grid's models")
        else:
            wanted = None if sweep.datasets is None else {substitute.get(d, d) for d in sweep.datasets}
            targets = [
                d
                for d in datasets
                if runs_on(sweep.model, d) and (wanted is None or d in wanted or d not in declared)
            ]
            if not targets:
                notes.append(f"sweep skipped: none of its datasets {sorted(wanted or [])} is in the grid")
            # --seeds narrows the sweep too: only the sweep's seeds the grid still has.
            seeds = g.seeds if sweep.seeds is None else [s for s in g.seeds if s in sweep.seeds]
            if not seeds:
                notes.append(f"sweep skipped: none of its seeds {sweep.seeds} is among {g.seeds}")
                targets = []
            for data in targets:
                for value in sweep.values:
                    typed = _as_param_type(sweep.model, sweep.param, value, spec.params.get(sweep.model, {}))
                    params = spec.params.get(sweep.model, {}) | {sweep.param: typed}
                    add(sweep.model, data, params, in_sweep=True, seeds=seeds)
    idle = [m for m in g.models if not any(run.config.model == m for run in runs)]
    if idle:  # [restrict] keeps them off every dataset left: say so rather than drop them silently
        notes.append(f"no runs for {', '.join(idle)}: [restrict] keeps them off every dataset of this grid")
    return Expansion(runs=runs, datasets=datasets, notes=notes)

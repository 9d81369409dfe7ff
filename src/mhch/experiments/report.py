"""Rebuild the reproduction report from run directories alone.

Reads OUT/runs/*/{config.json, meta.json, metrics.json} (nothing else: no model, no data)
and writes OUT/report.md plus PNG figures:

- Table 1 (Clothing | Makeup1), Table 3 (Clothes | Makeup2): F1, Mac.F1, GT-I/II/III as
  mean +- standard deviation over folds and seeds, the paper's number on the next row;
- t-tests of each CEM-RSSN variant against RSSN (F1, Mac.F1, GT-I/II/III, IC);
- Table 4: IC of DAMI vs CEM-DAMI(C), with t-tests;
- Fig. 4: box plots of IC and GT-I/II/III for RSSN vs CEM-RSSN(full) with two-sided t-tests
  (Student, Welch, paired by fold and seed);
- Fig. 3: the eta_c sweep of a CEM model (F1, GT-I, IC);
- every other dataset (synth, a user's file) in one plain table, and a list of all runs;
- the training settings of every group, beside each model's documented epochs, so a run
  at a reduced budget says so in the report itself.

Runs are grouped by model, dataset and "setting" (every config field that changes a result,
except fold, seed and eta_c), so runs of different grids in one directory never pool.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mhch.experiments import figures
from mhch.experiments.paper_numbers import (
    ACCURACY_METRICS,
    FIG3_CLAIM,
    FIG4_CLAIM,
    METRIC_LABELS,
    PAPER_ETA_C,
    PAPER_PROTOCOL,
    TABLE1,
    TABLE3,
    TABLE4_DATASETS,
    TABLE4_IC,
    PaperTable,
    dataset_label,
    model_label,
)
from mhch.experiments.stats import Summary, TTest, all_ttests, format_pvalue, summarize

RUNS_DIR = "runs"
REPORT_FILE = "report.md"
CONFIG, META, METRICS = "config.json", "meta.json", "metrics.json"

# Fig. 4 compares these (baseline, CEM) pairs; the first pair gets the figure.
FIG4_PAIRS: tuple[tuple[str, str], ...] = (("rssn", "cem-rssn-full"), ("dami", "cem-dami-c"))
FIG4_METRICS: tuple[str, ...] = ("ic", "gt_1", "gt_2", "gt_3")
FIG3_METRICS: tuple[str, ...] = ("f1", "gt_1", "ic")
RSSN_VARIANTS: tuple[str, ...] = ("cem-rssn-u", "cem-rssn-c", "cem-rssn-full")
VARIANT_METRICS: tuple[str, ...] = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3", "ic")
OTHER_METRICS: tuple[str, ...] = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3", "ic", "auc")
# Fields of config.json that say where or how a run went, not what it computed.
NOT_SETTING = ("model", "data", "fold", "seed", "data_dir", "device")
# The training fields the settings table shows (model_params get a column of their own).
TRAINING_FIELDS = ("epochs", "batch_size", "lr", "weight_decay", "max_steps_per_epoch", "threshold")


class ReportError(ValueError):
    """The output directory holds nothing a report can be built from."""


@dataclass(frozen=True)
class RunRecord:
    name: str
    model: str
    data: str
    fold: int
    seed: int
    setting: str  # short hash of the config without fold, seed and eta_c
    eta_c: float | None  # CEM models only
    protocol: str
    preset: str
    metrics: dict[str, float]
    training: dict[str, Any] = field(default_factory=dict)  # TRAINING_FIELDS + model_params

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


def _preset(config: dict[str, Any], meta: dict[str, Any]) -> str:
    """How the model was configured, as a row label: the CEM preset and/or the model mode."""
    params = config.get("model_params") or {}
    preset = meta.get("model_preset") or params.get("preset")
    mode = meta.get("model_mode") or params.get("mode") or (params.get("backbone") or {}).get("mode")
    if config.get("model", "").startswith("cem-") and preset is None:
        preset = "paper"
    parts = [f"{preset} preset"] if preset else []
    if mode:
        parts.append(str(mode))
    return ", ".join(parts) or "default"


def _eta_c(config: dict[str, Any]) -> float | None:
    if not str(config.get("model", "")).startswith("cem-"):
        return None
    return float((config.get("model_params") or {}).get("eta_c", PAPER_ETA_C))


def _setting(config: dict[str, Any]) -> str:
    rest = {k: v for k, v in config.items() if k not in NOT_SETTING}
    params = dict(rest.get("model_params") or {})
    params.pop("eta_c", None)
    rest["model_params"] = params
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()[:6]


def load_runs(out_dir: Path) -> LoadedRuns:
    """Every complete run under OUT/runs/ (a run is complete once metrics.json exists)."""
    runs_dir = Path(out_dir) / RUNS_DIR
    if not runs_dir.is_dir():
        raise ReportError(f"{out_dir}: no {RUNS_DIR}/ directory; run `mhch reproduce --out {out_dir}` first")
    loaded = LoadedRuns(records=[])
    for run_dir in sorted(p for p in runs_dir.iterdir() if p.is_dir()):
        if not (run_dir / METRICS).exists():
            loaded.incomplete.append(run_dir.name)
            continue
        try:
            config = _read_json(run_dir / CONFIG)
            meta = _read_json(run_dir / META) if (run_dir / META).exists() else {}
            metrics = _read_json(run_dir / METRICS)
            if not isinstance(config, dict) or not isinstance(metrics, dict) or not isinstance(meta, dict):
                raise ValueError("expected JSON objects")
            record = RunRecord(
                name=run_dir.name,
                model=str(config["model"]),
                data=_data_key(str(config["data"])),
                fold=int(meta.get("fold") if meta.get("fold") is not None else config.get("fold", 0)),
                seed=int(config.get("seed", 0)),
                setting=_setting(config),
                eta_c=_eta_c(config),
                protocol=str(meta.get("protocol", "unknown protocol")),
                preset=_preset(config, meta),
                metrics={k: float(v) for k, v in metrics.items() if isinstance(v, int | float)},
                training={k: config.get(k) for k in TRAINING_FIELDS}
                | {"model_params": config.get("model_params") or {}},
            )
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
    """(model, data, setting) -> eta_c -> group, where at least two eta_c values were run."""
    buckets: dict[tuple[str, str, str], dict[float, list[RunRecord]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r.eta_c is not None:
            buckets[(r.model, r.data, r.setting)][r.eta_c].append(r)
    return {
        key: {eta: Group(key[0], key[1], key[2], runs) for eta, runs in sorted(by_eta.items())}
        for key, by_eta in sorted(buckets.items())
        if len(by_eta) >= 2
    }


def _label(group: Group, groups: Sequence[Group]) -> str:
    """Model name, plus the setting hash when the same model ran in several settings."""
    same = {g.setting for g in groups if g.model == group.model}
    label = model_label(group.model)
    return f"{label} [{group.setting}]" if len(same) > 1 else label


def _model_order(models: Iterable[str], *tables: PaperTable) -> list[str]:
    """The models in the tables' row order (first table first), then the rest by name."""
    known = list(dict.fromkeys(name for table in tables for name, _ in table.rows.values() if name))
    models = set(models)
    return [m for m in known if m in models] + sorted(models - set(known))


def _model_rank(groups: Sequence[Group]) -> dict[str, int]:
    """Row order outside the paper's tables: the paper's model order, then the rest by name."""
    order = _model_order((g.model for g in groups), TABLE3, TABLE1)
    return {model: i for i, model in enumerate(order)}


# ---------------------------------------------------------------------------------------------
# Markdown


def fmt(summary: Summary | None) -> str:
    if summary is None:
        return "–"
    if summary.std is None:
        return f"{summary.mean:.1f}"
    return f"{summary.mean:.1f} ± {summary.std:.1f}"


def fmt_paper(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _metric_columns(metrics: Sequence[str], macro_key: str) -> list[str]:
    return [macro_key if m == "macro_f1" else m for m in metrics]


def accuracy_table(table: PaperTable, groups: Sequence[Group]) -> list[str]:
    """The paper's Table 1 or 3: for each model we ran, our row and the paper's row."""
    mine = [g for g in groups if g.data in table.datasets]
    if not mine:
        names = " or ".join(dataset_label(d) for d in table.datasets)
        return [f"_No runs on {names}: nothing to compare with Table {table.number}._"]
    columns = _metric_columns(ACCURACY_METRICS, table.macro_f1_key)
    header = ["Model", "Source", "Preset / mode", "Protocol"]
    for d in table.datasets:
        header += [f"{dataset_label(d)} n"] + [f"{dataset_label(d)} {METRIC_LABELS[m]}" for m in columns]
    rows = []
    for model in _model_order((g.model for g in mine), table):
        model_groups = [g for g in mine if g.model == model]
        for setting in sorted({g.setting for g in model_groups}):
            per_data = {g.data: g for g in model_groups if g.setting == setting}
            any_group = next(iter(per_data.values()))
            row = [_label(any_group, mine), "ours", any_group.preset, _protocols(per_data.values())]
            for d in table.datasets:
                g = per_data.get(d)
                row += [str(len(g.runs)) if g else "0"]
                row += [fmt(g.summary(m)) if g else "–" for m in columns]
            rows.append(row)
        paper = [fmt_paper(table.value(model, d, m)) for d in table.datasets for m in ACCURACY_METRICS]
        if any(v != "–" for v in paper):
            row = [model_label(model), "paper", "as published", PAPER_PROTOCOL]
            for i, _ in enumerate(table.datasets):
                block = paper[i * len(ACCURACY_METRICS) : (i + 1) * len(ACCURACY_METRICS)]
                row += [""] + block
            rows.append(row)
    macro = (
        "F1 of macro P and macro R (DAMI's Macro F1, dami.md §4)"
        if table.macro_f1_key == "macro_f1_dami"
        else "mean of the two classes' F1 (sklearn macro, as the RSSN/CEM code)"
    )
    return [
        *_table(header, rows),
        "",
        f"Metrics in %, mean ± standard deviation (ddof = 1) over n runs; Mac.F1 = {macro}.",
    ]


def _protocols(groups: Iterable[Group]) -> str:
    return ", ".join(sorted({p for g in groups for p in g.protocol.split(", ")}))


def _ttest_cells(tests: dict[str, TTest | None]) -> list[str]:
    cells = []
    for kind in ("student", "welch", "paired"):
        t = tests[kind]
        if t is None:
            cells.append("n/a")
        else:
            pairs = f", {t.n_a} pairs" if kind == "paired" else ""
            cells.append(f"t = {t.statistic:.2f}, p = {format_pvalue(t)}{pairs}")
    return cells


def comparison_table(base: Group, cem: Group, metrics: Sequence[str]) -> tuple[list[str], dict]:
    header = [
        "Metric",
        f"{model_label(base.model)} (n={len(base.runs)})",
        f"{model_label(cem.model)} (n={len(cem.runs)})",
        "Δ",
        "Student t-test",
        "Welch t-test",
        "paired t-test (fold, seed)",
    ]
    rows, all_tests = [], {}
    for m in metrics:
        a, b = base.summary(m), cem.summary(m)
        tests = all_ttests(
            {k: 100 * v for k, v in base.by_key(m).items()}, {k: 100 * v for k, v in cem.by_key(m).items()}
        )
        all_tests[m] = tests
        delta = "–" if a is None or b is None else f"{b.mean - a.mean:+.1f}"
        rows.append([METRIC_LABELS[m], fmt(a), fmt(b), delta, *_ttest_cells(tests)])
    return _table(header, rows), all_tests


def ic_table(groups: Sequence[Group]) -> list[str]:
    """Table 4: IC of DAMI vs CEM-DAMI(C) (and of any other model run on those datasets)."""
    mine = [g for g in groups if g.data in TABLE4_DATASETS]
    if not mine:
        names = " or ".join(dataset_label(d) for d in TABLE4_DATASETS)
        return [f"_No runs on {names}: nothing to compare with Table 4._"]
    header = ["Model", "Source", "Preset / mode", "Protocol"]
    for d in TABLE4_DATASETS:
        header += [f"{dataset_label(d)} n", f"{dataset_label(d)} IC"]
    rows = []
    models = _model_order(g.model for g in mine)
    models = [m for m in TABLE4_IC if m in models] + [m for m in models if m not in TABLE4_IC]
    for model in models:
        model_groups = [g for g in mine if g.model == model]
        for setting in sorted({g.setting for g in model_groups}):
            per_data = {g.data: g for g in model_groups if g.setting == setting}
            any_group = next(iter(per_data.values()))
            row = [_label(any_group, mine), "ours", any_group.preset, _protocols(per_data.values())]
            for d in TABLE4_DATASETS:
                g = per_data.get(d)
                row += [str(len(g.runs)) if g else "0", fmt(g.summary("ic")) if g else "–"]
            rows.append(row)
        if model in TABLE4_IC:
            row = [model_label(model), "paper", "as published", PAPER_PROTOCOL]
            for d in TABLE4_DATASETS:
                row += ["", fmt_paper(TABLE4_IC[model].get(d))]
            rows.append(row)
    return [
        *_table(header, rows),
        "",
        "IC = FP / (FP + FN) in %: the share of wrong decisions that were transfers.",
    ]


def _find(groups: Sequence[Group], model: str, data: str) -> list[Group]:
    return [g for g in groups if g.model == model and g.data == data]


def _pairs(groups: Sequence[Group], base: str, cem: str) -> list[tuple[Group, Group]]:
    """(baseline group, CEM group) per dataset and setting pair where both ran."""
    found = []
    for data in sorted({g.data for g in groups}):
        for a in _find(groups, base, data):
            for b in _find(groups, cem, data):
                found.append((a, b))
    return found


# ---------------------------------------------------------------------------------------------
# The report


@dataclass
class ReportResult:
    path: Path
    figures: list[Path]
    n_runs: int
    n_incomplete: int


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}-", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, figures.FILE_MODE)  # mkstemp creates files readable by the owner only
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def build_report(out_dir: Path) -> ReportResult:
    """Write OUT/report.md and the figures from the run directories under OUT/runs/."""
    out_dir = Path(out_dir)
    loaded = load_runs(out_dir)
    records = loaded.records
    groups = main_groups(records)
    written: list[Path] = []
    lines = ["# mhch reproduction report", ""]
    lines.append(
        f"Built from the {len(records)} complete run(s) under `{RUNS_DIR}/`"
        + (f"; {len(loaded.incomplete)} incomplete run(s) are left out" if loaded.incomplete else "")
        + ". Rebuild with `mhch report DIR`."
    )
    for problem in loaded.problems:
        lines.append(f"- warning: {problem}")
    lines += ["", *_protocol_notes(groups), ""]

    lines += ["## Table 1: " + TABLE1.title, "", *accuracy_table(TABLE1, groups), ""]
    lines += ["## Table 3: " + TABLE3.title, "", *accuracy_table(TABLE3, groups), ""]
    # Table 3 has no IC column; every variant gets its t-tests against RSSN here (Fig. 4 below
    # repeats CEM-RSSN(full), the paper's pair, with its figure).
    for variant in RSSN_VARIANTS:
        for base, cem in _pairs(groups, "rssn", variant):
            title = f"{model_label(base.model)} vs {model_label(cem.model)} on {dataset_label(base.data)}"
            table, _ = comparison_table(base, cem, VARIANT_METRICS)
            lines += [f"Two-sided t-tests, {title}:", "", *table, ""]
    lines += ["## Table 4: IC of DAMI and CEM-DAMI(C)", "", *ic_table(groups), ""]
    for base, cem in _pairs(groups, "dami", "cem-dami-c"):
        title = f"{model_label(base.model)} vs {model_label(cem.model)} on {dataset_label(base.data)}"
        table, _ = comparison_table(base, cem, ("ic", "f1", "gt_1"))
        lines += [f"Two-sided t-tests, {title}:", "", *table, ""]

    lines += ["## Fig. 4: invalid cost and GT-T, RSSN vs CEM-RSSN", "", f"Paper: {FIG4_CLAIM}", ""]
    # The paper's figure is RSSN vs CEM-RSSN; the DAMI pair gets the same treatment when run.
    all_pairs = [(pair, _pairs(groups, *pair)) for pair in FIG4_PAIRS]
    if not any(found for _, found in all_pairs):
        lines += [f"_No dataset has runs of both {FIG4_PAIRS[0][0]} and {FIG4_PAIRS[0][1]}._", ""]
    for (base_model, _), pairs in all_pairs:
        for base, cem in pairs:
            prefix = "fig4" if base_model == FIG4_PAIRS[0][0] else f"fig4_{_slug(base_model)}"
            name = f"{prefix}_{_slug(base.data)}" + (f"_{base.setting}" if len(pairs) > 1 else "") + ".png"
            title = f"{model_label(base.model)} vs {model_label(cem.model)} on {dataset_label(base.data)}"
            table, tests = comparison_table(base, cem, FIG4_METRICS)
            figures.comparison_boxplots(
                out_dir / name,
                f"Fig. 4: {title} ({base.protocol})",
                {
                    model_label(base.model): {m: [100 * v for v in base.values(m)] for m in FIG4_METRICS},
                    model_label(cem.model): {m: [100 * v for v in cem.values(m)] for m in FIG4_METRICS},
                },
                {m: METRIC_LABELS[m] for m in FIG4_METRICS},
                tests,
            )
            written.append(out_dir / name)
            lines += [f"### {title}", "", f"![{title}]({name})", "", *table, ""]

    lines += ["## Fig. 3: sensitivity to the cost-loss weight eta_c", "", f"Paper: {FIG3_CLAIM}", ""]
    sweeps = sweep_groups(records)
    if not sweeps:
        lines += ["_No CEM model was run at two or more eta_c values._", ""]
    by_model: dict[tuple[str, str], dict[str, dict[float, Group]]] = defaultdict(dict)
    for (model, data, setting), by_eta in sweeps.items():
        by_model[(model, setting)][data] = by_eta
    for (model, setting), per_data in by_model.items():
        name = f"fig3_eta_c_{_slug(model)}" + (f"_{setting}" if len(by_model) > 1 else "") + ".png"
        panels = {
            dataset_label(d): {
                eta: {m: s for m in FIG3_METRICS if (s := g.summary(m))} for eta, g in by_eta.items()
            }
            for d, by_eta in per_data.items()
        }
        figures.sweep_lines(
            out_dir / name,
            f"Fig. 3: {model_label(model)}, F1, GT-I and IC over $\\eta_c$ (mean ± std over runs)",
            panels,
            {m: METRIC_LABELS[m] for m in FIG3_METRICS},
            "$\\eta_c$ (cost-loss weight; symmetric log scale)",
        )
        written.append(out_dir / name)
        lines += [f"### {model_label(model)}", "", f"![eta_c sweep of {model_label(model)}]({name})", ""]
        header = ["Dataset", "eta_c", "n", *(METRIC_LABELS[m] for m in FIG3_METRICS)]
        rows = [
            [dataset_label(d), f"{eta:g}", str(len(g.runs)), *(fmt(g.summary(m)) for m in FIG3_METRICS)]
            for d, by_eta in per_data.items()
            for eta, g in by_eta.items()
        ]
        lines += [*_table(header, rows), ""]

    other = [g for g in groups if g.data not in {*TABLE1.datasets, *TABLE3.datasets}]
    if other:
        lines += ["## Other datasets (no published numbers)", ""]
        header = [
            "Dataset",
            "Model",
            "Preset / mode",
            "Protocol",
            "n",
            *(METRIC_LABELS.get(m, m.upper()) for m in OTHER_METRICS),
        ]
        rank = _model_rank(other)
        rows = [
            [dataset_label(g.data), _label(g, other), g.preset, g.protocol, str(len(g.runs))]
            + [fmt(g.summary(m)) for m in OTHER_METRICS]
            for g in sorted(other, key=lambda g: (g.data, rank[g.model], g.setting))
        ]
        lines += [*_table(header, rows), ""]

    lines += ["## Training settings", "", *_settings_table(groups), ""]
    lines += ["## All runs", "", *_runs_table(records), ""]
    path = out_dir / REPORT_FILE
    _write_text(path, "\n".join(lines))
    return ReportResult(path=path, figures=written, n_runs=len(records), n_incomplete=len(loaded.incomplete))


def _protocol_notes(groups: Sequence[Group]) -> list[str]:
    notes = ["Protocols:"]
    for data in sorted({g.data for g in groups}):
        protocols = _protocols(g for g in groups if g.data == data)
        notes.append(f"- {dataset_label(data)}: {protocols}")
    if any("public-subset" in g.protocol for g in groups):
        notes += [
            "",
            "_public-subset_: the dataset has no training part here (of Clothing and Makeup2 only the "
            "public eval and test pickles survive), so all its dialogues are pooled and dealt into folds "
            "(identical dialogues together); test = one fold, validation = 1/9 of the rest. The paper "
            f"trained on the {PAPER_PROTOCOL} split of the full corpora, five times more data, so its "
            "numbers are a reference, not a target these runs can be expected to hit.",
        ]
    return notes


def _documented_epochs(model: str) -> int | None:
    from mhch.catalog import get_spec

    try:
        return get_spec(model).training.epochs
    except KeyError:  # a model this installation does not know: show the runs' value alone
        return None


def _settings_table(groups: Sequence[Group]) -> list[str]:
    """One row per (model, dataset, setting): what the runs were trained with."""
    header = ["Model", "Data", "Setting", "n", "Epochs", "Batch", "LR", "L2", "Steps/epoch", "Threshold"]
    header.append("Model params (non-default; eta_c per run)")
    rows = []
    rank = _model_rank(groups)
    for g in sorted(groups, key=lambda g: (g.data, rank[g.model], g.setting)):
        t = g.runs[0].training
        epochs = t.get("epochs")
        documented = _documented_epochs(g.model)
        if epochs is None or documented is None or epochs == documented:
            epochs_cell = "default" if epochs is None else str(epochs)
        else:
            epochs_cell = f"**{epochs}** (documented {documented})"
        params = {k: v for k, v in (t.get("model_params") or {}).items() if k != "eta_c"}
        rows.append(
            [
                model_label(g.model),
                dataset_label(g.data),
                f"`{g.setting}`",
                str(len(g.runs)),
                epochs_cell,
                *(("default" if t.get(k) is None else f"{t[k]:g}") for k in TRAINING_FIELDS[1:4]),
                "all" if t.get("max_steps_per_epoch") is None else str(t["max_steps_per_epoch"]),
                "–" if t.get("threshold") is None else f"{t['threshold']:g}",
                ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(params.items())) or "–",
            ]
        )
    return _table(header, rows)


def _runs_table(records: Sequence[RunRecord]) -> list[str]:
    header = ["Run", "Model", "Data", "Fold", "Seed", "eta_c", "F1", "Mac.F1", "GT-I", "IC"]
    rows = [
        [
            f"`{r.name}`",
            r.model,
            r.data,
            str(r.fold),
            str(r.seed),
            "–" if r.eta_c is None else f"{r.eta_c:g}",
            *(
                ("–" if (v := r.value(m)) is None else f"{100 * v:.1f}")
                for m in ("f1", "macro_f1", "gt_1", "ic")
            ),
        ]
        for r in records
    ]
    return _table(header, rows) if rows else ["_No complete runs yet._"]

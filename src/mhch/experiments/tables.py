"""The report's markdown tables, rendered from groups of runs (:mod:`mhch.experiments.records`).

Each function returns the table's lines; :mod:`mhch.experiments.report` puts them in sections.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from typing import Any

from mhch.catalog import get_spec
from mhch.experiments.paper_numbers import (
    ACCURACY_METRICS,
    METRIC_LABELS,
    PAPER_PROTOCOL,
    TABLE1,
    TABLE3,
    TABLE4_DATASETS,
    TABLE4_IC,
    PaperTable,
    dataset_label,
    model_label,
)
from mhch.experiments.records import TRAINING_FIELDS, BackboneComparison, Group, RunRecord
from mhch.experiments.stats import Summary, TTest, all_ttests, format_p, format_pvalue, sweep_trend


def fmt(summary: Summary | None) -> str:
    if summary is None:
        return "–"
    if summary.std is None:
        return f"{summary.mean:.1f}"
    return f"{summary.mean:.1f} ± {summary.std:.1f}"


def fmt_paper(value: float | None) -> str:
    return "–" if value is None else f"{value:.1f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def params_text(params: dict[str, Any]) -> str:
    """Model parameters as ``key=value`` (JSON values), sorted by key, comma-separated."""
    return ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(params.items()))


def short_label(group: Group, groups: Sequence[Group]) -> str:
    """Model name, plus the setting id when the same model ran in several settings (figures)."""
    same = {g.setting for g in groups if g.model == group.model}
    name = model_label(group.model)
    return f"{name} [{group.setting}]" if len(same) > 1 else name


def label(group: Group, groups: Sequence[Group]) -> str:
    """Model name, the setting's model parameters (those its config.json sets, eta_c aside) in
    parentheses, and the setting id when the same model ran in several settings."""
    same = {g.setting for g in groups if g.model == group.model}
    name = model_label(group.model)
    if group.model_params:
        name = f"{name} ({params_text(group.model_params)})"
    return f"{name} [{group.setting}]" if len(same) > 1 else name


def degenerate_cell(group: Group) -> str:
    """How many of the group's n runs predicted one class only on test, e.g. "1/3"."""
    cell = f"{group.degenerate_runs}/{len(group.runs)}"
    if group.unrecorded_degenerate:
        cell += f" ({group.unrecorded_degenerate} unrecorded)"
    return cell


def epoch_cell(group: Group) -> str:
    """The selected epochs: "12" when every run chose the same, else mean (min-max)."""
    epochs = group.selected_epochs
    if not epochs:
        return "–"
    low, high = min(epochs), max(epochs)
    if low == high:
        return str(low)
    return f"{sum(epochs) / len(epochs):.1f} ({low}-{high})"


def _like_for_like_of(model: str) -> str | None:
    try:
        return get_spec(model).like_for_like
    except KeyError:
        return None


def model_order(models: Iterable[str], *tables: PaperTable) -> list[str]:
    """The models in the tables' row order (first table first), then the rest by name; a CEM
    model's like-for-like backbone goes just before the first CEM model that names it."""
    known = list(dict.fromkeys(name for table in tables for name, _ in table.rows.values() if name))
    models = set(models)
    ordered = [m for m in known if m in models] + sorted(models - set(known))
    result: list[str] = []
    for m in ordered:
        like = _like_for_like_of(m)
        if like in models and like not in result:
            result.append(like)
        if m not in result:
            result.append(m)
    return result


def model_rank(groups: Sequence[Group]) -> dict[str, int]:
    """Row order outside the paper's tables: the paper's model order, then the rest by name."""
    order = model_order((g.model for g in groups), TABLE3, TABLE1)
    return {model: i for i, model in enumerate(order)}


def protocols(groups: Iterable[Group]) -> str:
    return ", ".join(sorted({p for g in groups for p in g.protocol.split(", ")}))


# Beside every row that averages runs: how many, how many were degenerate, which epochs were chosen.
RUN_COLUMNS: tuple[str, ...] = ("n", "degenerate", "selected epoch")
RUN_COLUMNS_NOTE = (
    "degenerate = runs of the n whose test predictions were all one class (never or always transfer); "
    "selected epoch = the epoch model selection chose, mean (min-max) over the runs."
)


def run_cells(group: Group | None) -> list[str]:
    """The RUN_COLUMNS cells of a group ("0", "–", "–" for a dataset it did not run on)."""
    if group is None:
        return ["0", "–", "–"]
    return [str(len(group.runs)), degenerate_cell(group), epoch_cell(group)]


def _metric_columns(metrics: Sequence[str], macro_key: str) -> list[str]:
    return [macro_key if m == "macro_f1" else m for m in metrics]


def _our_rows(
    model_groups: Sequence[Group], mine: Sequence[Group]
) -> list[tuple[list[str], dict[str, Group]]]:
    """One row start (label, source, preset, protocols) per setting of one model, with the
    setting's groups by dataset."""
    rows = []
    for setting in sorted({g.setting for g in model_groups}):
        per_data = {g.data: g for g in model_groups if g.setting == setting}
        any_group = next(iter(per_data.values()))
        rows.append(
            (
                [
                    label(any_group, mine),
                    source_cell(any_group),
                    any_group.preset,
                    protocols(per_data.values()),
                ],
                per_data,
            )
        )
    return rows


def source_cell(group: Group) -> str:
    """The Source cell of our row: "ours", and any data beyond the dataset's own that the setting
    trained on, so a row with extra dialogues (silver labels above all) never passes for one on the
    paper's data alone."""
    training = group.runs[0].training if group.runs else {}
    parts = ["ours"]
    if extra := training.get("extra_train"):
        labels = training.get("extra_train_labels")
        parts.append(
            f"+ {extra} dialogues" + (f" ({labels} handoff labels)" if labels else " (no handoff labels)")
        )
    if text := training.get("word2vec_extra_text"):
        parts.append(f"+ {text} text in word2vec")
    return ", ".join(parts)


def accuracy_table(table: PaperTable, groups: Sequence[Group]) -> list[str]:
    """The paper's Table 1 or 3: for each model we ran, our row and the paper's row."""
    mine = [g for g in groups if g.data in table.datasets]
    if not mine:
        names = " or ".join(dataset_label(d) for d in table.datasets)
        return [f"_No runs on {names}: nothing to compare with Table {table.number}._"]
    columns = _metric_columns(ACCURACY_METRICS, table.macro_f1_key)
    header = ["Model", "Source", "Preset / mode", "Protocol"]
    for d in table.datasets:
        header += [f"{dataset_label(d)} {c}" for c in RUN_COLUMNS]
        header += [f"{dataset_label(d)} {METRIC_LABELS[m]}" for m in columns]
    rows = []
    for model in model_order((g.model for g in mine), table):
        for row, per_data in _our_rows([g for g in mine if g.model == model], mine):
            for d in table.datasets:
                g = per_data.get(d)
                row += run_cells(g)
                row += [fmt(g.summary(m)) if g else "–" for m in columns]
            rows.append(row)
        paper = [fmt_paper(table.value(model, d, m)) for d in table.datasets for m in ACCURACY_METRICS]
        if any(v != "–" for v in paper):
            row = [model_label(model), "paper", "as published", PAPER_PROTOCOL]
            for i, _ in enumerate(table.datasets):
                block = paper[i * len(ACCURACY_METRICS) : (i + 1) * len(ACCURACY_METRICS)]
                row += [""] * len(RUN_COLUMNS) + block
            rows.append(row)
    # This text is report output (committed reports hold it), so its wording stays as it is;
    # the section it cites is docs/design/dami.md §4.
    macro = (
        "F1 of macro P and macro R (DAMI's Macro F1, dami.md §4)"
        if table.macro_f1_key == "macro_f1_dami"
        else "mean of the two classes' F1 (sklearn macro, as the RSSN/CEM code)"
    )
    return [
        *markdown_table(header, rows),
        "",
        f"Metrics in %, mean ± standard deviation (ddof = 1) over n runs; Mac.F1 = {macro}. "
        + RUN_COLUMNS_NOTE,
    ]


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


def comparison_table(
    base: Group, cem: Group, metrics: Sequence[str], labels: tuple[str, str] | None = None
) -> tuple[list[str], dict[str, dict[str, TTest | None]]]:
    """Two groups side by side with their two-sided t-tests; also returns the tests by metric.
    ``labels``: the two groups' row labels (default: their model names)."""
    base_label, cem_label = labels or (model_label(base.model), model_label(cem.model))
    header = [
        "Metric",
        f"{base_label} (n={len(base.runs)})",
        f"{cem_label} (n={len(cem.runs)})",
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
    return markdown_table(header, rows), all_tests


def backbone_table(
    comparison: BackboneComparison, groups: Sequence[Group], metrics: Sequence[str]
) -> list[str]:
    """The rows a CEM comparison rests on: the CEM group, the baseline its t-tests are against
    (the like-for-like backbone, or the documented one as a fallback, said in its role), and the
    documented backbone as a reference row that is not tested."""
    c = comparison
    header = ["Role", "Model", "Setting", *RUN_COLUMNS, *(METRIC_LABELS.get(m, m.upper()) for m in metrics)]
    if c.like_for_like:
        tested_role = "like-for-like backbone (tested)"
    else:
        tested_role = "documented backbone (tested: no like-for-like runs)"
    roles = [("CEM", c.cem), (tested_role, c.tested)]
    roles += [("documented backbone (reference, not tested)", g) for g in c.references]
    rows = [
        [role, label(g, groups), f"`{g.setting}`", *run_cells(g), *(fmt(g.summary(m)) for m in metrics)]
        for role, g in roles
    ]
    lines = markdown_table(header, rows)
    if c.note:
        lines += ["", f"_Note: {c.note}._"]
    return lines


def ic_table(groups: Sequence[Group]) -> list[str]:
    """Table 4: IC of DAMI vs CEM-DAMI(C) (and of any other model run on those datasets)."""
    mine = [g for g in groups if g.data in TABLE4_DATASETS]
    if not mine:
        names = " or ".join(dataset_label(d) for d in TABLE4_DATASETS)
        return [f"_No runs on {names}: nothing to compare with Table 4._"]
    header = ["Model", "Source", "Preset / mode", "Protocol"]
    for d in TABLE4_DATASETS:
        header += [*(f"{dataset_label(d)} {c}" for c in RUN_COLUMNS), f"{dataset_label(d)} IC"]
    rows = []
    models = model_order(g.model for g in mine)
    models = [m for m in TABLE4_IC if m in models] + [m for m in models if m not in TABLE4_IC]
    for model in models:
        for row, per_data in _our_rows([g for g in mine if g.model == model], mine):
            for d in TABLE4_DATASETS:
                g = per_data.get(d)
                row += [*run_cells(g), fmt(g.summary("ic")) if g else "–"]
            rows.append(row)
        if model in TABLE4_IC:
            row = [model_label(model), "paper", "as published", PAPER_PROTOCOL]
            for d in TABLE4_DATASETS:
                row += [""] * len(RUN_COLUMNS) + [fmt_paper(TABLE4_IC[model].get(d))]
            rows.append(row)
    return [
        *markdown_table(header, rows),
        "",
        f"IC = FP / (FP + FN) in %: the share of wrong decisions that were transfers. {RUN_COLUMNS_NOTE}",
    ]


def other_table(groups: Sequence[Group], metrics: Sequence[str]) -> list[str]:
    """Datasets without published numbers: one row per (dataset, model, setting)."""
    header = [
        "Dataset",
        "Model",
        "Preset / mode",
        "Protocol",
        *RUN_COLUMNS,
        *(METRIC_LABELS.get(m, m.upper()) for m in metrics),
    ]
    rank = model_rank(groups)
    rows = [
        [dataset_label(g.data), label(g, groups), g.preset, g.protocol, *run_cells(g)]
        + [fmt(g.summary(m)) for m in metrics]
        for g in sorted(groups, key=lambda g: (g.data, rank[g.model], g.setting))
    ]
    return markdown_table(header, rows)


def sweep_table(per_data: dict[str, dict[float, Group]], metrics: Sequence[str]) -> list[str]:
    """Fig. 3's numbers: one row per dataset and eta_c."""
    header = ["Dataset", "eta_c", *RUN_COLUMNS, *(METRIC_LABELS[m] for m in metrics)]
    rows = [
        [dataset_label(d), f"{eta:g}", *run_cells(g), *(fmt(g.summary(m)) for m in metrics)]
        for d, by_eta in per_data.items()
        for eta, g in by_eta.items()
    ]
    return markdown_table(header, rows)


def sweep_trend_table(per_data: dict[str, dict[float, Group]], metrics: Sequence[str]) -> list[str]:
    """Whether each metric moves with eta_c: Spearman's rho over the runs and a one-way ANOVA over
    the values (:func:`mhch.experiments.stats.sweep_trend`), one row per dataset and metric."""
    header = ["Dataset", "Metric", "Runs", "eta_c values", "Spearman rho", "p", "ANOVA F", "p"]
    rows = []
    for d, by_eta in per_data.items():
        for m in metrics:
            values = {eta: g.values(m) for eta, g in by_eta.items()}
            trend = sweep_trend(values)
            if trend is None:
                runs = [v for v in values.values() if v]
                counts = [str(sum(map(len, runs))), str(len(runs))]
                rows.append([dataset_label(d), METRIC_LABELS[m], *counts, "n/a", "", "n/a", ""])
                continue
            rows.append(
                [
                    dataset_label(d),
                    METRIC_LABELS[m],
                    str(trend.n),
                    str(trend.values),
                    f"{trend.rho:+.2f}",
                    format_p(trend.rho_pvalue),
                    f"{trend.anova_f:.2f}",
                    format_p(trend.anova_pvalue),
                ]
            )
    return markdown_table(header, rows)


def _documented_epochs(model: str) -> int | None:
    try:
        return get_spec(model).training.epochs
    except KeyError:  # a model this installation does not know: show the runs' value alone
        return None


def settings_table(groups: Sequence[Group]) -> list[str]:
    """One row per (model, dataset, setting): what the runs were trained with."""
    header = ["Model", "Data", "Setting", "n", "Epochs", "Batch", "LR", "L2", "Steps/epoch", "Threshold"]
    header += ["Model params (non-default; eta_c per run)", "Vectors, extra data, loss weight (non-default)"]
    rows = []
    rank = model_rank(groups)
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
                params_text(params) or "–",
                params_text(_data_options(t)) or "–",
            ]
        )
    return markdown_table(header, rows)


def _data_options(training: dict) -> dict:
    """The training fields past the optimiser's that a run sets: which vectors, extra data and
    handoff class weight (RunConfig's defaults: None, and word_vectors "dataset")."""
    return {
        k: training[k]
        for k in TRAINING_FIELDS[6:]
        if training.get(k) is not None and not (k == "word_vectors" and training[k] == "dataset")
    }


def runs_table(records: Sequence[RunRecord]) -> list[str]:
    header = ["Run", "Model", "Data", "Fold", "Seed", "eta_c", "Selected epoch", "Degenerate"]
    header += ["F1", "Mac.F1", "GT-I", "IC"]
    rows = [
        [
            f"`{r.name}`",
            r.model,
            r.data,
            str(r.fold),
            str(r.seed),
            "–" if r.eta_c is None else f"{r.eta_c:g}",
            "–" if r.selected_epoch is None else str(r.selected_epoch),
            (r.degenerate or "no") if r.degenerate_recorded else "unrecorded",
            *(
                ("–" if (v := r.value(m)) is None else f"{100 * v:.1f}")
                for m in ("f1", "macro_f1", "gt_1", "ic")
            ),
        ]
        for r in records
    ]
    return markdown_table(header, rows) if rows else ["_No complete runs yet._"]

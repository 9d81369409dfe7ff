"""Rebuild the reproduction report from run directories alone.

Reads OUT/runs/*/{config.json, meta.json, metrics.json} (:mod:`mhch.experiments.records`)
and writes OUT/report.md (tables from :mod:`mhch.experiments.tables`) plus PNG figures:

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

Runs are grouped by model, dataset and setting (every config field that changes a result,
except fold, seed and eta_c), so runs of different grids in one directory never pool.
"""

from __future__ import annotations

import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mhch.atomic import atomic_path
from mhch.experiments import figures
from mhch.experiments.paper_numbers import (
    FIG3_CLAIM,
    FIG4_CLAIM,
    METRIC_LABELS,
    PAPER_PROTOCOL,
    TABLE1,
    TABLE3,
    PaperTable,
    dataset_label,
    model_label,
)
from mhch.experiments.records import (
    RUNS_DIR,
    Group,
    LoadedRuns,
    ReportError,
    RunRecord,
    load_runs,
    main_groups,
    pairs,
    sweep_groups,
)
from mhch.experiments.tables import (
    accuracy_table,
    comparison_table,
    ic_table,
    other_table,
    protocols,
    runs_table,
    settings_table,
    sweep_table,
)

__all__ = ["REPORT_FILE", "RUNS_DIR", "ReportError", "ReportResult", "build_report", "load_runs"]

REPORT_FILE = "report.md"

# Fig. 4 compares these (baseline, CEM) pairs; the first pair gets the figure.
FIG4_PAIRS: tuple[tuple[str, str], ...] = (("rssn", "cem-rssn-full"), ("dami", "cem-dami-c"))
FIG4_METRICS: tuple[str, ...] = ("ic", "gt_1", "gt_2", "gt_3")
FIG3_METRICS: tuple[str, ...] = ("f1", "gt_1", "ic")
RSSN_VARIANTS: tuple[str, ...] = ("cem-rssn-u", "cem-rssn-c", "cem-rssn-full")
VARIANT_METRICS: tuple[str, ...] = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3", "ic")
TABLE4_TEST_METRICS: tuple[str, ...] = ("ic", "f1", "gt_1")
OTHER_METRICS: tuple[str, ...] = ("f1", "macro_f1", "gt_1", "gt_2", "gt_3", "ic", "auc")


@dataclass
class ReportResult:
    path: Path
    figures: list[Path]
    n_runs: int
    n_incomplete: int


def figure_slug(text: str) -> str:
    """A model or dataset name as part of a figure's file name. Unlike a run id's data slug
    (:func:`mhch.training.identity.data_slug`) it keeps a file's suffix (fig4_tiny.jsonl.png),
    so the figure names of existing reports stay as they are."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def _write_report(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(text.encode("utf-8"))
        os.chmod(tmp, figures.FILE_MODE)  # the temp file is readable by its owner only


def build_report(out_dir: Path) -> ReportResult:
    """Write OUT/report.md and the figures from the run directories under OUT/runs/."""
    out_dir = Path(out_dir)
    loaded = load_runs(out_dir)
    groups = main_groups(loaded.records)
    written: list[Path] = []
    lines = [
        *_header(loaded, groups),
        *_accuracy_section(TABLE1, groups),
        *_accuracy_section(TABLE3, groups),
        *_variant_tests(groups),
        *_table4_section(groups),
        *_fig4_section(groups, out_dir, written),
        *_fig3_section(loaded.records, out_dir, written),
        *_other_section(groups),
        *["## Training settings", "", *settings_table(groups), ""],
        *["## All runs", "", *runs_table(loaded.records), ""],
    ]
    path = out_dir / REPORT_FILE
    _write_report(path, "\n".join(lines))
    return ReportResult(
        path=path, figures=written, n_runs=len(loaded.records), n_incomplete=len(loaded.incomplete)
    )


# ---------------------------------------------------------------------------------------------
# Sections: each returns its lines, ending with a blank one


def _header(loaded: LoadedRuns, groups: Sequence[Group]) -> list[str]:
    lines = ["# mhch reproduction report", ""]
    lines.append(
        f"Built from the {len(loaded.records)} complete run(s) under `{RUNS_DIR}/`"
        + (f"; {len(loaded.incomplete)} incomplete run(s) are left out" if loaded.incomplete else "")
        + ". Rebuild with `mhch report DIR`."
    )
    lines += [f"- warning: {problem}" for problem in loaded.problems]
    return [*lines, "", *_protocol_notes(groups), ""]


def _protocol_notes(groups: Sequence[Group]) -> list[str]:
    notes = ["Protocols:"]
    for data in sorted({g.data for g in groups}):
        notes.append(f"- {dataset_label(data)}: {protocols(g for g in groups if g.data == data)}")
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


def _accuracy_section(table: PaperTable, groups: Sequence[Group]) -> list[str]:
    return [f"## Table {table.number}: " + table.title, "", *accuracy_table(table, groups), ""]


def _pair_title(base: Group, cem: Group) -> str:
    return f"{model_label(base.model)} vs {model_label(cem.model)} on {dataset_label(base.data)}"


def _tests(groups: Sequence[Group], base: str, cem: str, metrics: Sequence[str]) -> list[str]:
    lines = []
    for a, b in pairs(groups, base, cem):
        table, _ = comparison_table(a, b, metrics)
        lines += [f"Two-sided t-tests, {_pair_title(a, b)}:", "", *table, ""]
    return lines


def _variant_tests(groups: Sequence[Group]) -> list[str]:
    """Table 3 has no IC column; every variant gets its t-tests against RSSN here (Fig. 4
    repeats CEM-RSSN(full), the paper's pair, with its figure)."""
    return [line for variant in RSSN_VARIANTS for line in _tests(groups, "rssn", variant, VARIANT_METRICS)]


def _table4_section(groups: Sequence[Group]) -> list[str]:
    return [
        "## Table 4: IC of DAMI and CEM-DAMI(C)",
        "",
        *ic_table(groups),
        "",
        *_tests(groups, "dami", "cem-dami-c", TABLE4_TEST_METRICS),
    ]


def _fig4_section(groups: Sequence[Group], out_dir: Path, written: list[Path]) -> list[str]:
    lines = ["## Fig. 4: invalid cost and GT-T, RSSN vs CEM-RSSN", "", f"Paper: {FIG4_CLAIM}", ""]
    # The paper's figure is RSSN vs CEM-RSSN; the DAMI pair gets the same treatment when run.
    all_pairs = [(pair, pairs(groups, *pair)) for pair in FIG4_PAIRS]
    if not any(found for _, found in all_pairs):
        lines += [f"_No dataset has runs of both {FIG4_PAIRS[0][0]} and {FIG4_PAIRS[0][1]}._", ""]
    for (base_model, _), found in all_pairs:
        prefix = "fig4" if base_model == FIG4_PAIRS[0][0] else f"fig4_{figure_slug(base_model)}"
        for base, cem in found:
            suffix = f"_{base.setting}" if len(found) > 1 else ""
            name = f"{prefix}_{figure_slug(base.data)}{suffix}.png"
            title = _pair_title(base, cem)
            table, tests = comparison_table(base, cem, FIG4_METRICS)
            figures.comparison_boxplots(
                out_dir / name,
                f"Fig. 4: {title} ({base.protocol})",
                {
                    model_label(g.model): {m: [100 * v for v in g.values(m)] for m in FIG4_METRICS}
                    for g in (base, cem)
                },
                {m: METRIC_LABELS[m] for m in FIG4_METRICS},
                tests,
            )
            written.append(out_dir / name)
            lines += [f"### {title}", "", f"![{title}]({name})", "", *table, ""]
    return lines


def _fig3_section(records: Sequence[RunRecord], out_dir: Path, written: list[Path]) -> list[str]:
    lines = ["## Fig. 3: sensitivity to the cost-loss weight eta_c", "", f"Paper: {FIG3_CLAIM}", ""]
    sweeps = sweep_groups(records)
    if not sweeps:
        lines += ["_No CEM model was run at two or more eta_c values._", ""]
    by_model: dict[tuple[str, str], dict[str, dict[float, Group]]] = defaultdict(dict)
    for (model, data, setting), by_eta in sweeps.items():
        by_model[(model, setting)][data] = by_eta
    for (model, setting), per_data in by_model.items():
        suffix = f"_{setting}" if len(by_model) > 1 else ""
        name = f"fig3_eta_c_{figure_slug(model)}{suffix}.png"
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
        lines += [*sweep_table(per_data, FIG3_METRICS), ""]
    return lines


def _other_section(groups: Sequence[Group]) -> list[str]:
    other = [g for g in groups if g.data not in {*TABLE1.datasets, *TABLE3.datasets}]
    if not other:
        return []
    return ["## Other datasets (no published numbers)", "", *other_table(other, OTHER_METRICS), ""]

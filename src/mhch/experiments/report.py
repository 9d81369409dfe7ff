"""Rebuild the reproduction report from run directories alone.

Reads OUT/runs/*/{config.json, meta.json, metrics.json} (:mod:`mhch.experiments.records`)
and writes OUT/report.md (or DEST/report.md) (tables from :mod:`mhch.experiments.tables`) plus PNG figures:

- Table 1 (Clothing | Makeup1), Table 3 (Clothes | Makeup2): F1, Mac.F1, GT-I/II/III as
  mean +- standard deviation over folds and seeds, the paper's number on the next row;
- t-tests of each CEM-RSSN variant against its like-for-like backbone (F1, Mac.F1, GT-I/II/III,
  IC), the documented RSSN beside it as a reference row (docs/design/cem.md D21);
- Table 4: IC of DAMI vs CEM-DAMI(C), with t-tests against the like-for-like DAMI;
- Fig. 4: box plots of IC and GT-I/II/III for CEM-RSSN(full) (and CEM-DAMI(C)) against the
  like-for-like and the documented backbone, with two-sided t-tests against the like-for-like
  one (Student, Welch, paired by fold and seed);
- where a CEM model's like-for-like runs are missing, its tests fall back to the documented
  backbone and the report says so;
- every row that averages runs shows how many of its n runs were degenerate (test predictions
  all one class) and the selected epochs;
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
from mhch.catalog import get_spec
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
    BackboneComparison,
    Group,
    LoadedRuns,
    ReportError,
    RunRecord,
    backbone_comparisons,
    load_runs,
    main_groups,
    sweep_groups,
)
from mhch.experiments.stats import TTest
from mhch.experiments.tables import (
    accuracy_table,
    backbone_table,
    comparison_table,
    ic_table,
    label,
    other_table,
    protocols,
    runs_table,
    settings_table,
    short_label,
    sweep_table,
    sweep_trend_table,
)

__all__ = ["REPORT_FILE", "RUNS_DIR", "ReportError", "ReportResult", "build_report", "load_runs"]

REPORT_FILE = "report.md"

# Fig. 4 compares these CEM models with their backbones; the first is the paper's figure.
FIG4_MODELS: tuple[str, ...] = ("cem-rssn-full", "cem-dami-c")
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
    problems: list[str]  # runs left out as unreadable (a corrupt metrics.json), as report.md lists them


def figure_slug(text: str) -> str:
    """A model or dataset name as part of a figure's file name. Unlike a run id's data slug
    (:func:`mhch.training.identity.data_slug`) it keeps a file's suffix (fig4_tiny.jsonl.png),
    so the figure names of existing reports stay as they are."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def _write_report(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(text.encode("utf-8"))
        os.chmod(tmp, figures.FILE_MODE)  # the temp file is readable by its owner only


def build_report(out_dir: Path, dest: Path | None = None) -> ReportResult:
    """Write report.md and the figures from the run directories under OUT/runs/, into ``dest``
    (OUT itself by default; another folder leaves a committed records folder untouched)."""
    out_dir = Path(out_dir)
    dest = out_dir if dest is None else Path(dest)
    runs = (out_dir / RUNS_DIR).resolve()
    if dest.resolve() == runs or runs in dest.resolve().parents:
        raise ReportError(f"{dest}: inside {out_dir / RUNS_DIR}, where it would read as a run directory")
    loaded = load_runs(out_dir)
    try:
        dest.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ReportError(f"{dest}: a file is in the way of the report's folder") from None
    groups = main_groups(loaded.records)
    written: list[Path] = []
    lines = [
        *_header(
            loaded, groups, None if dest.resolve() == out_dir.resolve() else _source_from(dest, out_dir)
        ),
        *_accuracy_section(TABLE1, groups),
        *_accuracy_section(TABLE3, groups),
        *_variant_tests(groups),
        *_table4_section(groups),
        *_fig4_section(groups, dest, written),
        *_fig3_section(loaded.records, dest, written),
        *_other_section(groups),
        *["## Training settings", "", *settings_table(groups), ""],
        *["## All runs", "", *runs_table(loaded.records), ""],
    ]
    path = dest / REPORT_FILE
    _write_report(path, "\n".join(lines))
    return ReportResult(
        path=path,
        figures=written,
        n_runs=len(loaded.records),
        n_incomplete=len(loaded.incomplete),
        problems=list(loaded.problems),
    )


# ---------------------------------------------------------------------------------------------
# Sections: each returns its lines, ending with a blank one


def _source_from(dest: Path, out_dir: Path) -> Path:
    """The folder read, as a path that still leads there from the report's own folder."""
    return Path(os.path.relpath(out_dir.resolve(), dest.resolve()))


def _header(loaded: LoadedRuns, groups: Sequence[Group], source: Path | None) -> list[str]:
    """``source`` is the folder read, where the report is written elsewhere (``--out``)."""
    lines = ["# mhch reproduction report", ""]
    where, rebuild = (RUNS_DIR, "DIR") if source is None else (source / RUNS_DIR, f"{source} --out DIR")
    lines.append(
        f"Built from the {len(loaded.records)} complete run(s) under `{where}/`"
        + (f"; {len(loaded.incomplete)} incomplete run(s) are left out" if loaded.incomplete else "")
        + f". Rebuild with `mhch report {rebuild}`."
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


def _pair_title(comparison: BackboneComparison, groups: Sequence[Group]) -> str:
    c = comparison
    return f"{label(c.tested, groups)} vs {label(c.cem, groups)} on {dataset_label(c.cem.data)}"


def _comparison_lines(
    comparison: BackboneComparison, groups: Sequence[Group], metrics: Sequence[str]
) -> tuple[list[str], dict[str, dict[str, TTest | None]]]:
    """The rows a comparison rests on, then its t-tests; also returns the tests by metric."""
    c = comparison
    labels = (label(c.tested, groups), label(c.cem, groups))
    table, tests = comparison_table(c.tested, c.cem, metrics, labels)
    lines = [
        f"{label(c.cem, groups)} and its backbones on {dataset_label(c.cem.data)}:",
        "",
        *backbone_table(c, groups, metrics),
        "",
        f"Two-sided t-tests, {_pair_title(c, groups)}:",
        "",
        *table,
        "",
    ]
    return lines, tests


def _tests(groups: Sequence[Group], cem: str, metrics: Sequence[str]) -> list[str]:
    return [
        line
        for comparison in backbone_comparisons(groups, cem)
        for line in _comparison_lines(comparison, groups, metrics)[0]
    ]


def _variant_tests(groups: Sequence[Group]) -> list[str]:
    """Table 3 has no IC column; every variant gets its t-tests against its like-for-like
    backbone here (Fig. 4 repeats CEM-RSSN(full), the paper's pair, with its figure)."""
    return [line for variant in RSSN_VARIANTS for line in _tests(groups, variant, VARIANT_METRICS)]


def _table4_section(groups: Sequence[Group]) -> list[str]:
    return [
        "## Table 4: IC of DAMI and CEM-DAMI(C)",
        "",
        *ic_table(groups),
        "",
        *_tests(groups, "cem-dami-c", TABLE4_TEST_METRICS),
    ]


def _fig4_section(groups: Sequence[Group], out_dir: Path, written: list[Path]) -> list[str]:
    lines = ["## Fig. 4: invalid cost and GT-T, RSSN vs CEM-RSSN", "", f"Paper: {FIG4_CLAIM}", ""]
    # The paper's figure is RSSN vs CEM-RSSN; the DAMI pair gets the same treatment when run.
    found_per_model = [(model, backbone_comparisons(groups, model)) for model in FIG4_MODELS]
    if not any(found for _, found in found_per_model):
        lines += [f"_No dataset has runs of both {FIG4_MODELS[0]} and one of its backbones._", ""]
    for model, found in found_per_model:
        documented = get_spec(model).backbone or model
        prefix = "fig4" if model == FIG4_MODELS[0] else f"fig4_{figure_slug(documented)}"
        for c in found:
            suffix = f"_{c.cem.setting}_{c.tested.setting}" if len(found) > 1 else ""
            name = f"{prefix}_{figure_slug(c.cem.data)}{suffix}.png"
            title = _pair_title(c, groups)
            body, tests = _comparison_lines(c, groups, FIG4_METRICS)
            boxes = [c.tested, c.cem, *c.references]
            figures.comparison_boxplots(
                out_dir / name,
                f"Fig. 4: {title} ({c.cem.protocol})",
                {
                    short_label(g, groups): {m: [100 * v for v in g.values(m)] for m in FIG4_METRICS}
                    for g in boxes
                },
                {m: METRIC_LABELS[m] for m in FIG4_METRICS},
                tests,
            )
            written.append(out_dir / name)
            lines += [f"### {title}", "", f"![{title}]({name})", "", *body]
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
        lines += [
            "Does a metric move with eta_c? Spearman's rank correlation of eta_c and the metric over the "
            "runs (a monotone trend) and a one-way ANOVA over the values (any difference), two-sided:",
            "",
            *sweep_trend_table(per_data, FIG3_METRICS),
            "",
        ]
    return lines


def _other_section(groups: Sequence[Group]) -> list[str]:
    other = [g for g in groups if g.data not in {*TABLE1.datasets, *TABLE3.datasets}]
    if not other:
        return []
    return ["## Other datasets (no published numbers)", "", *other_table(other, OTHER_METRICS), ""]

"""The report's figures as PNG files (matplotlib, Agg backend): the paper's Fig. 4 box plots
and Fig. 3 eta_c sweep. Values come in as percentages; files are written atomically."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: figures are only ever written to files
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from mhch.atomic import atomic_path  # noqa: E402
from mhch.experiments.stats import Summary, TTest, format_pvalue  # noqa: E402

DPI = 120
FILE_MODE = 0o644
TEST_LABELS = {"student": "Student", "welch": "Welch", "paired": "paired"}


def save_figure(fig: Figure, path: Path) -> None:
    """Write the PNG atomically (a temp file beside it, then renamed) and close the figure."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight")
            os.chmod(tmp, FILE_MODE)  # the temp file is readable by its owner only
    finally:
        plt.close(fig)


def _pvalue_text(tests: Mapping[str, TTest | None]) -> str:
    lines = []
    for kind, label in TEST_LABELS.items():
        test = tests.get(kind)
        if test is None:
            lines.append(f"{label}: p = n/a")
        else:
            n = f", {test.n_a} pairs" if kind == "paired" else ""
            lines.append(f"{label}: t = {test.statistic:.2f}, p = {format_pvalue(test)}{n}")
    return "\n".join(lines)


def comparison_boxplots(
    path: Path,
    title: str,
    groups: Mapping[str, Mapping[str, Sequence[float]]],
    metric_labels: Mapping[str, str],
    tests: Mapping[str, Mapping[str, TTest | None]],
) -> None:
    """Fig. 4: one panel per metric, one box per group (e.g. RSSN, CEM-RSSN(full)) over its
    runs, every run drawn as a point, and the two-sided t-tests' p-values under the title.

    ``groups``: group label -> metric -> values in %; ``tests``: metric -> kind -> result.
    """
    metrics = list(metric_labels)
    names = list(groups)
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.6 * len(metrics), 4.6), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, metric in zip(axes[0], metrics, strict=True):
        data = [list(groups[name].get(metric, [])) for name in names]
        box = ax.boxplot(data, patch_artist=True, widths=0.55)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=10)
        for patch, colour in zip(box["boxes"], colours, strict=False):
            patch.set_facecolor(colour)
            patch.set_alpha(0.35)
        rng = np.random.default_rng(0)  # fixed jitter: the figure is the same on every rebuild
        for i, values in enumerate(data, start=1):
            if values:
                x = i + rng.uniform(-0.08, 0.08, size=len(values))
                ax.scatter(x, values, s=14, color="black", zorder=3, label="one run" if i == 1 else None)
        ax.set_title(f"{metric_labels[metric]}\n{_pvalue_text(tests.get(metric, {}))}", fontsize=8.5)
        ax.set_ylabel(f"{metric_labels[metric]} (%)")
        ax.grid(axis="y", alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        axes[0][0].legend(handles, labels, loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)


def sweep_lines(
    path: Path,
    title: str,
    panels: Mapping[str, Mapping[float, Mapping[str, Summary]]],
    metric_labels: Mapping[str, str],
    x_label: str,
) -> None:
    """Fig. 3: one panel per dataset; per metric a line of means over the swept values with
    +- one standard deviation as error bars. The x axis is symmetric-log so 0 fits."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.2), squeeze=False)
    for ax, (panel, points) in zip(axes[0], panels.items(), strict=True):
        xs = sorted(points)
        for metric, label in metric_labels.items():
            have = [x for x in xs if metric in points[x]]
            means = [points[x][metric].mean for x in have]
            errs = [points[x][metric].std or 0.0 for x in have]
            ax.errorbar(have, means, yerr=errs, marker="o", capsize=3, label=label)
        positive = [x for x in xs if x > 0]
        ax.set_xscale("symlog", linthresh=min(positive) if positive else 1e-3)
        ax.set_xticks(xs, [f"{x:g}" for x in xs], rotation=45)
        ax.set_xlabel(x_label)
        ax.set_ylabel("metric (%)")
        ax.set_title(panel)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    save_figure(fig, path)

"""Plot (and summarise) the issue-17 diagnosis runs written by benchmarks/cem_dami_diagnose.py.

    python benchmarks/plot_cem_dami_collapse.py docs/results/cem-dami-collapse
writes cem_dami_collapse.png there and prints a per-run summary.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from mhch.atomic import atomic_path  # noqa: E402

RUNS = {
    "dami_s0.jsonl": "DAMI",
    "cem-dami-c_s0.jsonl": "CEM-DAMI(C), paper preset",
    "cem-reset_s0.jsonl": "CEM-DAMI(C) + reset_optimizer_at_switch",
    "cem-nll01_s0.jsonl": "CEM-DAMI(C) + pretrain_nll_weight=0.1",
}
# second seeds: in the table, not the figure (the figure is seed 0)
TABLE_ONLY = {
    "cem-dami-c_s1.jsonl": "CEM-DAMI(C), paper preset, seed 1",
    "cem-nll01_s1.jsonl": "CEM-DAMI(C) + pretrain_nll_weight=0.1, seed 1",
}


def main() -> None:
    folder = Path(sys.argv[1])
    fig, (ax_loss, ax_auc) = plt.subplots(1, 2, figsize=(11, 4))
    table = [
        "| run | epochs run | main-phase epochs with val F1 > 0 | best val F1 (epoch) | best val AUC "
        "| last epoch: train NLL / val AUC / val F1 |",
        "|---|---|---|---|---|---|",
    ]
    for name, label in RUNS.items():
        path = folder / name
        if not path.exists():
            continue
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        epochs = [r["epoch"] for r in rows]
        ax_loss.plot(epochs, [r["train_nll"] for r in rows], marker=".", label=label)
        ax_auc.plot(epochs, [r["validation"]["auc"] for r in rows], marker=".", label=label)
        table.append(summary_row(label, rows))
    for ax in (ax_loss, ax_auc):
        ax.axvline(8.5, color="grey", linestyle=":", linewidth=1)
        ax.set_xlabel("epoch (CEM pretraining: 1-8)")
    ax_loss.set_ylabel("training handoff NLL (both phases)")
    ax_auc.set_ylabel("validation AUC")
    ax_loss.legend(fontsize=7)
    fig.suptitle("Clothing fold 0, seed 0, batch 32")
    fig.tight_layout()
    with atomic_path(folder / "cem_dami_collapse.png") as tmp:  # never a half-written figure
        fig.savefig(tmp, format="png", dpi=110)
        tmp.chmod(0o644)  # the temp file is readable by its owner only
    for name, label in TABLE_ONLY.items():
        path = folder / name
        if path.exists():
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
            table.append(summary_row(label, rows))
    print("\n".join(table))


def summary_row(label: str, rows: list[dict]) -> str:
    best = max(rows, key=lambda r: r["validation"]["f1"])
    main = [r for r in rows if not r["pretraining"]]
    positive = sum(r["validation"]["f1"] > 0 for r in main)
    last = rows[-1]
    return (
        f"| {label} | {len(rows)} | {positive} of {len(main)} | {100 * best['validation']['f1']:.1f} "
        f"({best['epoch']}) | {100 * max(r['validation']['auc'] for r in rows):.1f} | "
        f"{last['train_nll']:.3f} / {100 * last['validation']['auc']:.1f} / "
        f"{100 * last['validation']['f1']:.1f} |"
    )


if __name__ == "__main__":
    main()

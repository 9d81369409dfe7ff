"""Test metrics at a decision threshold chosen on each run's own validation split, beside the
argmax (0.5) metrics the paper protocol reports: how much of a model's F1 is its ranking and how
much is where its probabilities sit.

    python benchmarks/tuned_threshold.py docs/results/table3-makeup2 --weights runs/lfl/runs

For every run record under DIR/runs/ whose trained weights are in WEIGHTS/<run name>/ (the
directory `mhch train` / `mhch reproduce` wrote; records without weights are listed and skipped,
unless DIR/tuned-threshold.json already holds them: without any weights the table rebuilds from it),
it loads the selected weights, predicts the validation and test parts of the run's own split,
chooses the F1-best threshold on validation (``choose_threshold``, what ``mhch threshold RUN
--target f1`` records) and computes the test metrics at that threshold. Nothing is written into
either directory: the per-run results go to DIR/tuned-threshold.json (``--out`` to change it; runs
already in that file are kept, not redone), and a Markdown table of mean ± sd per model setting is
printed. The test part never informs the choice.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections import defaultdict
from pathlib import Path

from mhch.atomic import write_json_atomic
from mhch.evaluation.evaluate import metrics_from_predictions, predict
from mhch.experiments.paper_numbers import model_label
from mhch.experiments.summary import setting_label
from mhch.serving.threshold import choose_threshold
from mhch.training.data import split_part_for_run
from mhch.training.rundir import load_run

METRICS = ("f1", "macro_f1", "gt_1", "ic")
HEADER = ("F1", "Mac.F1", "GT-I", "IC")


def tuned(weights: Path) -> dict:
    run = load_run(weights)
    truncation = run.model.truncation
    parts = {
        part: [d for d in split_part_for_run(run.config, run.vocab, part) if d.has_labels]
        for part in ("validation", "test")
    }
    validation = predict(run.model, parts["validation"], truncation)
    choice = choose_threshold(
        [[int(y) for y in p.labels if y is not None] for p in validation],
        [p.transfer_probs for p in validation],
        "f1",
    )
    test = predict(run.model, parts["test"], truncation)
    return {
        "threshold": choice.threshold,
        "validation_f1": choice.metrics["f1"],
        "test": {k: v for k, v in metrics_from_predictions(test, choice.threshold).items() if k in METRICS},
    }


def _cell(values: list[float]) -> str:
    if len(values) == 1:
        return f"{100 * values[0]:.1f}"
    return f"{100 * statistics.mean(values):.1f} ± {100 * statistics.stdev(values):.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("records", type=Path, help="results directory with runs/<name>/metrics.json")
    parser.add_argument(
        "--weights", type=Path, help="directory of the trained runs (without it: rebuild from the JSON)"
    )
    parser.add_argument("--out", type=Path, help="default: RECORDS/tuned-threshold.json")
    args = parser.parse_args()

    out = args.out or args.records / "tuned-threshold.json"
    # runs already in the output file are not redone (a run's weights never change once complete)
    done: dict[str, dict] = json.loads(out.read_text()) if out.exists() else {}
    results: dict[str, dict] = {}
    for record in sorted((args.records / "runs").iterdir()):
        if not (record / "metrics.json").exists():
            continue
        if record.name in done:  # before the weights: a checkout without them rebuilds the table
            results[record.name] = done[record.name]
            continue
        weights = args.weights / record.name if args.weights is not None else None
        if weights is None or not (weights / "best.safetensors").exists():
            print(
                f"skipped {record.name}: no weights " + (f"under {weights}" if weights else "(no --weights)")
            )
            continue
        config = json.loads((record / "config.json").read_text())
        at_half = json.loads((record / "metrics.json").read_text())
        results[record.name] = {
            "model": config["model"],
            "setting": setting_label(config),  # `mhch summarise`'s params column
            "seed": config["seed"],
            "fold": config["fold"],
            "argmax": {k: at_half[k] for k in METRICS},
            **tuned(weights),
        }
        print(f"{record.name}: threshold {results[record.name]['threshold']:.3f}")
    write_json_atomic(out, results)

    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in results.values():
        groups[(r["model"], r["setting"])].append(r)
    head = " | ".join(f"{h} at 0.5 | {h} tuned" for h in HEADER)
    print(f"\n| model | params | n | threshold (min-max) | {head} |")
    print("|---|---|---|---|" + "---|" * (2 * len(HEADER)))
    rows = []
    for (model, params), runs in groups.items():
        cells = []
        for metric in METRICS:
            cells += [_cell([r["argmax"][metric] for r in runs]), _cell([r["test"][metric] for r in runs])]
        thresholds = [r["threshold"] for r in runs]
        tuned_f1 = statistics.mean(r["test"]["f1"] for r in runs)
        spread = f"{min(thresholds):.2f}-{max(thresholds):.2f}"
        line = f"| {model_label(model)} | {params} | {len(runs)} | {spread} | "
        rows.append((-tuned_f1, line + " | ".join(cells) + " |"))
    for _, line in sorted(rows):
        print(line)


if __name__ == "__main__":
    main()

"""Fake run directories, written the way mhch.training.trainer writes real ones
(config.json, meta.json, metrics.json), for report tests with known numbers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

METRIC_KEYS = ("f1", "macro_f1", "macro_f1_dami", "gt_1", "gt_2", "gt_3", "ic", "auc")


def write_run(
    out: Path,
    model: str,
    data: str,
    seed: int,
    metrics: dict[str, float],
    *,
    fold: int = 0,
    params: dict[str, Any] | None = None,
    epochs: int = 2,
    protocol: str = "public-subset",
    complete: bool = True,
) -> Path:
    """One run directory under OUT/runs/ with config.json, meta.json and metrics.json."""
    params = params or {}
    name = f"{model}-{data}-fold{fold}-seed{seed}-e{epochs}-" + "-".join(f"{k}{v}" for k, v in params.items())
    run = out / "runs" / name
    run.mkdir(parents=True)
    config = {
        "model": model,
        "model_params": params,
        "data": data,
        "data_dir": None,
        "fold": fold,
        "n_folds": 5,
        "seed": seed,
        "epochs": epochs,
        "batch_size": 16,
        "lr": 1e-3,
        "weight_decay": 0.0,
        "max_steps_per_epoch": None,
        "threshold": 0.5,
        "dami_shuffle_bug": False,
        "text": {},
        "device": "cpu",
    }
    meta = {
        "seed": seed,
        "fold": fold,
        "protocol": protocol,
        "model_mode": "faithful" if "rssn" in model else "causal",
        "model_preset": "paper" if model.startswith("cem-") else None,
    }
    (run / "config.json").write_text(json.dumps(config), encoding="utf-8")
    (run / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
    if complete:
        full = {k: metrics.get(k, 0.5) for k in METRIC_KEYS} | metrics | {"selected_epoch": 1}
        (run / "metrics.json").write_text(json.dumps(full), encoding="utf-8")
    return run

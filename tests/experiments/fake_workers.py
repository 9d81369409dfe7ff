"""Worker functions for executor tests: importable by name, so spawned processes and Ray
workers can unpickle them. They write a run directory like the trainer would, in
microseconds instead of seconds."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

UNLUCKY_SEED = 13


def fake_train(config: dict[str, Any], run_dir: str) -> dict[str, float]:
    if config["seed"] == UNLUCKY_SEED:
        raise ValueError(f"seed {UNLUCKY_SEED} is unlucky")
    metrics = {"f1": config["seed"] / 100, "ic": 0.5, "selected_epoch": 1, "pid": float(os.getpid())}
    path = Path(run_dir)
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(config), encoding="utf-8")
    (path / "meta.json").write_text(
        json.dumps({"fold": config["fold"], "protocol": "fake"}), encoding="utf-8"
    )
    (path / "metrics.json").write_text(json.dumps(metrics), encoding="utf-8")
    return metrics


def slow_train(config: dict[str, Any], run_dir: str) -> dict[str, float]:
    """Writes this worker's pid beside the run directory, then trains "forever" (60 s)."""
    import time

    Path(run_dir).parent.mkdir(parents=True, exist_ok=True)
    Path(f"{run_dir}.pid").write_text(str(os.getpid()), encoding="utf-8")
    time.sleep(60)
    return {}

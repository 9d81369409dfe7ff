"""benchmarks/tuned_threshold.py: test metrics at the validation-chosen threshold, read-only."""

from __future__ import annotations

import importlib.util
import json
import shutil
import sys
from pathlib import Path

import pytest

from mhch.evaluation.evaluate import metrics_from_predictions, predict
from mhch.training.config import RunConfig
from mhch.training.data import split_part_for_run
from mhch.training.rundir import load_run
from mhch.training.trainer import train_run

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "tuned_threshold.py"
FIXTURE = ROOT / "tests" / "fixtures" / "raw_dialogues.jsonl"


def test_thresholds_come_from_validation_and_nothing_is_written_into_the_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = tmp_path / "trained"
    config = RunConfig(model="logreg", data=str(FIXTURE), epochs=2, n_folds=3, text={"min_count": 1})
    train_run(config, weights / "logreg-run", progress=False)
    before = sorted(p.name for p in (weights / "logreg-run").iterdir())
    records = tmp_path / "records" / "runs" / "logreg-run"
    records.mkdir(parents=True)
    for name in ("config.json", "meta.json", "metrics.json"):
        shutil.copy(weights / "logreg-run" / name, records / name)
    (tmp_path / "records" / "runs" / "no-weights").mkdir()
    shutil.copy(records / "metrics.json", tmp_path / "records" / "runs" / "no-weights" / "metrics.json")

    spec = importlib.util.spec_from_file_location("tuned_threshold", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    argv = ["tuned_threshold.py", str(tmp_path / "records"), "--weights", str(weights)]
    monkeypatch.setattr(sys, "argv", argv)
    module.main()

    out = capsys.readouterr().out
    assert "skipped no-weights: no weights" in out and "| LogReg | - | 1 |" in out
    result = json.loads((tmp_path / "records" / "tuned-threshold.json").read_text())["logreg-run"]
    assert sorted(p.name for p in (weights / "logreg-run").iterdir()) == before  # read-only
    run = load_run(weights / "logreg-run")
    test = [d for d in split_part_for_run(run.config, run.vocab, "test") if d.has_labels]
    want = metrics_from_predictions(predict(run.model, test, run.model.truncation), result["threshold"])
    assert result["test"]["f1"] == pytest.approx(want["f1"])
    validation = [d for d in split_part_for_run(run.config, run.vocab, "validation") if d.has_labels]
    on_validation = predict(run.model, validation, run.model.truncation)
    chosen_on = metrics_from_predictions(on_validation, result["threshold"])
    assert result["validation_f1"] == pytest.approx(chosen_on["f1"])  # the threshold is validation's
    assert result["argmax"]["f1"] == json.loads((records / "metrics.json").read_text())["f1"]

    # a checkout without weights rebuilds the table from the JSON, and leaves the JSON as it is
    saved = (tmp_path / "records" / "tuned-threshold.json").read_bytes()
    monkeypatch.setattr(sys, "argv", ["tuned_threshold.py", str(tmp_path / "records")])
    module.main()
    assert "| LogReg | - | 1 |" in capsys.readouterr().out
    assert (tmp_path / "records" / "tuned-threshold.json").read_bytes() == saved

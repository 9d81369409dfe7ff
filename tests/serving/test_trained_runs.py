"""The predictor, `mhch predict`, `mhch threshold` and `mhch serve` on run directories
written by the real trainer (tiny DAMI on the raw-text fixture; logreg on Makeup2)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from serving_helpers import FIXTURE, LiveServer
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.data.registry import load_dataset
from mhch.data.splits import make_split
from mhch.evaluation.evaluate import predict
from mhch.serving.predictor import HandoffPredictor, NotServableError, predict_dialogues, predict_file
from mhch.training.data import split_part_for_run
from mhch.training.rundir import load_run

runner = CliRunner()


def _assert_stream_equals_offline(predictor: HandoffPredictor, raw: list[Any], prepared: list[Any]) -> int:
    """Stream every utterance of ``raw`` and compare with the trainer's offline predictions
    (and, where the model has one, the offline user state)."""
    offline = predict(predictor.model, prepared, predictor.truncation)
    batch = predict_dialogues(predictor.model, prepared, predictor.truncation, predictor.threshold)
    checked = 0
    for dialogue, expected, decisions in zip(raw, offline, batch, strict=True):
        assert len(expected.transfer_probs) == min(len(dialogue), predictor.max_utterances)
        for i, u in enumerate(dialogue.utterances[: len(expected.transfer_probs)]):
            features = u.features if predictor.vocab is None else None
            got = predictor.add_utterance(dialogue.id, u.role, u.text, u.token_ids, features)
            assert got.index == i
            assert got.probability == pytest.approx(expected.transfer_probs[i], abs=1e-5)
            if decisions[i].user_state is not None:
                assert got.user_state == pytest.approx(decisions[i].user_state, abs=1e-5)
            checked += 1
        predictor.delete(dialogue.id)
    return checked


def test_trained_causal_dami_streams_like_offline(dami_causal_dir: Path) -> None:
    predictor = HandoffPredictor(dami_causal_dir)
    assert predictor.vocab is not None and predictor.describe()["required_features"] == [
        "tf",
        "pos",
        "sentiment_score",
    ]
    config = predictor.run.config
    raw = make_split(load_dataset(config.data), fold=config.fold, n_folds=config.n_folds).test
    prepared = split_part_for_run(config, predictor.vocab, "test")
    assert _assert_stream_equals_offline(predictor, raw, prepared) == sum(len(d) for d in raw)


def test_trained_causal_cem_streams_user_state_like_offline(cem_causal_dir: Path, tmp_path: Path) -> None:
    predictor = HandoffPredictor(cem_causal_dir)
    assert predictor.describe()["mode"] == "causal"
    config = predictor.run.config
    raw = make_split(load_dataset(config.data), fold=config.fold, n_folds=config.n_folds).test
    prepared = split_part_for_run(config, predictor.vocab, "test")
    assert _assert_stream_equals_offline(predictor, raw, prepared) == sum(len(d) for d in raw)
    decision = predictor.add_utterance("c", "customer", text="我要投诉")
    assert decision.user_state is not None and sum(decision.user_state) == pytest.approx(1.0, abs=1e-5)
    rows, _ = predict_file(cem_causal_dir, FIXTURE, tmp_path / "rows.jsonl")
    first = json.loads((tmp_path / "rows.jsonl").read_text(encoding="utf-8").splitlines()[0])
    assert rows == 55 and len(first["user_state"]) == 3


def test_real_dataset_test_fold_streams_like_offline(data_dir: Path, tmp_path: Path) -> None:
    """Every utterance of Makeup2's public-subset test fold, logreg trained a few steps;
    then `mhch predict` on that fold exported as mhch JSONL."""
    from mhch.data.readers.jsonl import write_jsonl
    from mhch.training.config import RunConfig
    from mhch.training.trainer import train_run

    config = RunConfig(
        model="logreg", data="makeup2", data_dir=str(data_dir), epochs=1, max_steps_per_epoch=5
    )
    train_run(config, tmp_path / "run", progress=False)
    predictor = HandoffPredictor(tmp_path / "run")
    test = split_part_for_run(predictor.run.config, None, "test")
    checked = _assert_stream_equals_offline(predictor, test, test)
    assert checked == sum(len(d) for d in test) > 3000

    write_jsonl(test, tmp_path / "test.jsonl")
    rows, scored = predict_file(tmp_path / "run", tmp_path / "test.jsonl", tmp_path / "rows.jsonl")
    assert rows == scored == checked
    first = json.loads((tmp_path / "rows.jsonl").read_text(encoding="utf-8").splitlines()[0])
    assert first["dialogue_id"] == test[0].id
    expected = predict(predictor.model, test[:1], predictor.truncation)[0].transfer_probs[0]
    assert first["transfer_probability"] == pytest.approx(expected, abs=1e-9)
    assert first["label"] in ("normal", "transferable")


def test_faithful_model_is_refused_by_predictor_and_serve(dami_faithful_dir: Path) -> None:
    with pytest.raises(NotServableError, match="not causal"):
        HandoffPredictor(dami_faithful_dir)
    result = runner.invoke(app, ["serve", str(dami_faithful_dir), "--port", "1"])
    assert result.exit_code == 2
    assert "mode 'faithful'" in result.output and "mode=causal" in result.output


def test_threshold_command_records_and_is_used(dami_causal_dir: Path) -> None:
    result = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "max_ic=0.5"])
    assert result.exit_code == 0, result.output
    record = json.loads((dami_causal_dir / "threshold.json").read_text())
    assert record["target"] == "max_ic" and record["value"] == 0.5 and record["split"] == "validation"
    assert record["metrics"]["ic"] <= 0.5
    assert load_run(dami_causal_dir).threshold == record["threshold"]
    assert HandoffPredictor(dami_causal_dir).threshold == record["threshold"]
    bad = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "max_fun=1"])
    assert bad.exit_code == 2 and "unknown threshold target" in bad.output
    (dami_causal_dir / "threshold.json").unlink()


def test_predict_command_writes_rows(dami_causal_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "rows.jsonl"
    result = runner.invoke(
        app, ["predict", str(dami_causal_dir), str(FIXTURE), "--out", str(out), "--threshold", "0.4"]
    )
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]
    assert len(rows) == sum(len(d) for d in load_dataset(FIXTURE).parts["all"])
    assert all(r["transfer"] == (r["transfer_probability"] > 0.4) for r in rows)
    assert {r["dialogue_id"] for r in rows} >= {"zh_1", "en_1"}
    assert rows[0]["user_state"] is None  # DAMI has no user state
    missing = runner.invoke(app, ["predict", str(tmp_path / "nope"), str(FIXTURE)])
    assert missing.exit_code == 2 and "no such run directory" in missing.output


def test_serve_command_wires_options_into_the_app(
    dami_causal_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    captured: dict[str, Any] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app_, **kw: captured.update(app=app_, **kw))
    args = [
        "serve",
        str(dami_causal_dir),
        "--port",
        "8123",
        "--threshold",
        "0.25",
        "--max-conversations",
        "7",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert (captured["host"], captured["port"]) == ("127.0.0.1", 8123)
    with LiveServer(captured["app"]) as server, httpx.Client(base_url=server.url) as client:
        info = client.get("/model").json()
        assert info["model"] == "dami" and info["mode"] == "causal" and info["threshold"] == 0.25
        assert info["max_conversations"] == 7 and info["max_utterances"] == 30  # DAMI's 30 slots
        r = client.post("/conversations/c/utterances", json={"role": "customer", "text": "我要转人工"})
        assert r.status_code == 200 and r.json()["threshold"] == 0.25

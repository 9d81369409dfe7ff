"""`mhch serve`, `mhch predict` and `mhch threshold` on run directories written by the real
trainer (tiny DAMI on the raw-text fixture)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
import pytest
import torch
import uvicorn

# tests/ is on sys.path (the root conftest puts it there), so the serving tests' helpers are
# importable as serving.serving_helpers from here.
from serving.serving_helpers import FIXTURE, LiveServer, train_tiny_dami
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.data.registry import load_dataset
from mhch.serving.errors import NotServableError
from mhch.serving.predictor import HandoffPredictor
from mhch.training.rundir import THRESHOLD, load_run

runner = CliRunner()


@pytest.fixture(autouse=True)
def _unfreeze() -> Any:
    """`mhch serve` freezes the heap for uvicorn (gc.freeze); the tests' process goes on without."""
    import gc

    yield
    gc.unfreeze()


@pytest.fixture(scope="module")
def dami_causal_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return train_tiny_dami(tmp_path_factory.mktemp("dami-causal") / "run", "causal")


@pytest.fixture(scope="module")
def dami_faithful_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return train_tiny_dami(tmp_path_factory.mktemp("dami-faithful") / "run", "faithful")


def test_faithful_model_is_refused_by_predictor_and_serve(dami_faithful_dir: Path) -> None:
    with pytest.raises(NotServableError, match="not causal"):
        HandoffPredictor(dami_faithful_dir)
    result = runner.invoke(app, ["serve", str(dami_faithful_dir), "--port", "1"])
    assert result.exit_code == 2
    assert "mode 'faithful'" in result.output and "mode=causal" in result.output


@pytest.fixture(scope="module")
def dami_causal_fold1_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    return train_tiny_dami(tmp_path_factory.mktemp("dami-causal-fold1") / "run", "causal", fold=1)


def test_threshold_command_records_and_is_used(dami_causal_fold1_dir: Path) -> None:
    dami_causal_dir = dami_causal_fold1_dir  # its validation dialogue holds transfers
    result = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "max_ic=0.5"])
    assert result.exit_code == 0, result.output
    record = json.loads((dami_causal_dir / THRESHOLD).read_text())
    assert record["target"] == "max_ic" and record["value"] == 0.5 and record["split"] == "validation"
    assert record["metrics"]["ic"] <= 0.5
    assert load_run(dami_causal_dir).threshold == record["threshold"]
    assert HandoffPredictor(dami_causal_dir).threshold == record["threshold"]
    bad = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "max_fun=1"])
    assert bad.exit_code == 2 and "unknown threshold target" in bad.output
    (dami_causal_dir / THRESHOLD).unlink()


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
        assert info["max_conversations"] == 7 and info["max_utterances"] == 1000
        assert info["window"] == 30  # DAMI's 30 slots: windowed past them
        r = client.post("/conversations/c/utterances", json={"role": "customer", "text": "我要转人工"})
        assert r.status_code == 200 and r.json()["threshold"] == 0.25


def test_serve_batching_options_and_their_defaults(
    dami_causal_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import gc

    from mhch.serving.stepper import DEFAULT_BATCH_WAIT_MS, DEFAULT_MAX_BATCH

    captured: dict[str, Any] = {}

    def run(app_: Any, **kw: Any) -> None:
        captured.update(app=app_, frozen=gc.get_freeze_count(), **kw)
        gc.unfreeze()

    monkeypatch.setattr(uvicorn, "run", run)
    for extra, want in (
        ([], (DEFAULT_MAX_BATCH, DEFAULT_BATCH_WAIT_MS)),
        (["--max-batch", "4", "--batch-wait-ms", "1.5"], (4, 1.5)),
    ):
        result = runner.invoke(app, ["serve", str(dami_causal_dir), *extra])
        assert result.exit_code == 0, result.output
        with LiveServer(captured["app"]) as server, httpx.Client(base_url=server.url) as client:
            info = client.get("/model").json()
            assert (info["max_batch"], info["batch_wait_ms"]) == want
        assert captured["frozen"] > 1000  # no full collection walks the loaded libraries (torch, FastAPI)
    # the help states the defaults (typed there: importing the predictor would load torch for every command)
    output = runner.invoke(app, ["serve", "--help"], env={"COLUMNS": "200"}).output
    help_text = " ".join(output.replace("│", " ").split())
    assert (
        f"default {DEFAULT_MAX_BATCH};" in help_text and f"default {DEFAULT_BATCH_WAIT_MS:g} ms" in help_text
    )
    result = runner.invoke(app, ["serve", str(dami_causal_dir), "--max-batch", "0"])
    assert result.exit_code == 2 and "max_batch must be >= 1" in result.output


def test_threshold_command_waits_for_no_training(dami_causal_dir: Path) -> None:
    from mhch.training.rundir import run_lock

    with run_lock(dami_causal_dir):  # as a training writing this run holds it
        result = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "f1"])
    assert result.exit_code == 2 and "being written by another mhch run" in result.output
    assert not (dami_causal_dir / THRESHOLD).exists()


def test_evaluate_predict_and_service_share_one_predictions_schema(
    dami_causal_dir: Path, tmp_path: Path
) -> None:
    """`evaluate --predictions`, `predict` and the service's decisions: same keys, same values
    (docs/serving.md "Predictions schema")."""
    from mhch.serving.app import create_app
    from mhch.serving.schemas import DecisionOut
    from mhch.training.data import split_part_for_run

    run = load_run(dami_causal_dir)
    evaluated = tmp_path / "evaluated.jsonl"
    result = runner.invoke(
        app, ["evaluate", str(dami_causal_dir), "--split", "test", "--predictions", str(evaluated)]
    )
    assert result.exit_code == 0, result.output
    eval_rows = [json.loads(line) for line in evaluated.read_text(encoding="utf-8").splitlines()]

    # The same test dialogues, as a raw input file for `mhch predict`.
    test_part = split_part_for_run(run.config, run.vocab, "test", None, None)
    ids = {d.id for d in test_part}
    raw = [
        line
        for line in FIXTURE.read_text(encoding="utf-8").splitlines()
        if json.loads(line)["sessionID"] in ids
    ]
    assert len(raw) == len(ids) > 0
    (tmp_path / "test.jsonl").write_text("\n".join(raw) + "\n", encoding="utf-8")
    predicted = tmp_path / "predicted.jsonl"
    result = runner.invoke(
        app, ["predict", str(dami_causal_dir), str(tmp_path / "test.jsonl"), "--out", str(predicted)]
    )
    assert result.exit_code == 0, result.output
    pred_rows = [json.loads(line) for line in predicted.read_text(encoding="utf-8").splitlines()]

    assert {k for r in eval_rows for k in r} == {k for r in pred_rows for k in r}
    assert set(DecisionOut.model_fields) <= set(eval_rows[0])
    by_key = {(r["dialogue_id"], r["index"]): r for r in pred_rows}
    for row in eval_rows:
        other = by_key[(row["dialogue_id"], row["index"])]
        assert row["transfer_probability"] == pytest.approx(other["transfer_probability"], abs=1e-6)
        assert {k: v for k, v in row.items() if k != "transfer_probability"} == {
            k: v for k, v in other.items() if k != "transfer_probability"
        }

    # The service's /score decisions carry the same fields and values.
    with (
        LiveServer(create_app(HandoffPredictor(dami_causal_dir))) as server,
        httpx.Client(base_url=server.url) as client,
    ):
        dialogue = next(d for d in load_dataset(FIXTURE).parts["all"] if d.id in ids)
        body = {"utterances": [{"role": u.role.value, "text": u.text} for u in dialogue.utterances]}
        answer = client.post("/score", json=body)
        assert answer.status_code == 200, answer.text
        served = answer.json()["decisions"]
    assert len(served) == len(dialogue.utterances)
    for decision in served:
        row = by_key[(dialogue.id, decision["index"])]
        assert decision["transfer_probability"] == pytest.approx(row["transfer_probability"], abs=1e-6)
        assert {k: v for k, v in decision.items() if k != "transfer_probability"} == {
            k: row[k] for k in decision if k != "transfer_probability"
        }


def test_threshold_command_warns_when_even_its_choice_is_degenerate(
    dami_causal_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mhch.serving.threshold as threshold_module
    from mhch.serving.threshold import ThresholdChoice

    metrics = {"f1": 0.0, "precision": 0.0, "recall": 0.0, "ic": 0.0}
    choice = ThresholdChoice(1.0, "f1", None, metrics, 10, 1, degenerate="never_transfers")
    monkeypatch.setattr(threshold_module, "calibrate_run", lambda *a, **kw: choice)
    result = runner.invoke(app, ["threshold", str(dami_causal_dir), "--target", "f1"])
    assert result.exit_code == 0, result.output
    assert "marks no validation utterance transferable (never_transfers)" in result.output


def test_a_port_in_use_is_refused_before_serving_is_announced(dami_causal_dir: Path) -> None:
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = runner.invoke(app, ["serve", str(dami_causal_dir), "--port", str(port)])
    assert result.exit_code == 2 and f"cannot listen on 127.0.0.1:{port}" in result.output
    assert "serving" not in result.output
    result = runner.invoke(app, ["serve", str(dami_causal_dir), "--host", "no-such-host.invalid"])
    assert result.exit_code == 2 and "not an address of this machine" in result.output


def test_threshold_finds_a_run_trained_on_a_relative_path_from_elsewhere(
    tiny_jsonl: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """config.json keeps the --data path as given, so from another directory the file is not found:
    the error says why and threshold's --data gives its path now, checked: a changed file is refused."""
    workdir = tmp_path / "work"
    workdir.mkdir()
    (workdir / "logs.jsonl").write_bytes(tiny_jsonl.read_bytes())
    monkeypatch.chdir(workdir)
    trained = runner.invoke(
        app,
        [
            "train",
            "--model",
            "logreg",
            "--data",
            "logs.jsonl",
            "--epochs",
            "1",
            "--out",
            "run",
            "--no-progress",
        ],
    )
    assert trained.exit_code == 0, trained.output
    monkeypatch.chdir(tmp_path)
    lost = runner.invoke(app, ["threshold", "work/run", "--target", "f1"])
    assert lost.exit_code == 2 and "relative to the directory it trained in" in lost.output, lost.output
    assert "give --data with its path now" in lost.output
    # evaluate's --data evaluates other data, checked for the run's own dialogues only where the run's
    # data is found: so it is not offered as the way to the run's own file from elsewhere
    lost_evaluate = runner.invoke(app, ["evaluate", "work/run"])
    assert lost_evaluate.exit_code == 2 and "run from there)" in lost_evaluate.output, lost_evaluate.output
    found = runner.invoke(app, ["threshold", "work/run", "--target", "f1", "--data", "work/logs.jsonl"])
    assert found.exit_code == 0, found.output
    changed = tmp_path / "changed.jsonl"
    changed.write_text("\n".join((workdir / "logs.jsonl").read_text().splitlines()[:-1]) + "\n")
    refused = runner.invoke(app, ["threshold", "work/run", "--target", "f1", "--data", str(changed)])
    assert refused.exit_code == 2 and "the data changed since the run trained on it" in refused.output

"""The Python API (mhch.api, re-exported by the mhch package): the same results as the CLI's
library calls, on a tiny raw-text logreg run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import mhch
from mhch.data.registry import load_dataset
from mhch.evaluation import metrics as metrics_module

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "raw_dialogues.jsonl"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("api") / "run"
    result = mhch.train("logreg", FIXTURE, out, epochs=2, n_folds=3, batch_size=4, text={"min_count": 1})
    assert isinstance(result, mhch.TrainResult) and result.run_dir == out
    assert {result: 1}[mhch.TrainResult(out, dict(result.metrics))] == 1  # hashable, by its directory
    assert result.metrics == json.loads((out / "metrics.json").read_text())
    return out


def test_metrics_are_the_evaluation_module() -> None:
    import mhch.metrics
    from mhch.metrics import macro_f1

    assert mhch.metrics is metrics_module and macro_f1 is metrics_module.macro_f1
    assert mhch.metrics.macro_f1([0, 1], [0, 1]) == 1.0
    assert {"train", "load", "evaluate", "metrics"} <= set(dir(mhch))  # tab completion sees them
    assert "np" not in metrics_module.__all__


def test_evaluate_matches_the_stored_test_metrics(run_dir: Path) -> None:
    stored = json.loads((run_dir / "metrics.json").read_text())
    evaluated = mhch.evaluate(run_dir)
    assert evaluated.pop("threshold") == json.loads((run_dir / "config.json").read_text())["threshold"]
    assert evaluated == {k: v for k, v in stored.items() if k in evaluated}
    assert "degenerate" in evaluated
    at_one = mhch.evaluate(run_dir, threshold=1.0)
    assert at_one["degenerate"] == "never_transfers" and at_one["threshold"] == 1.0
    with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\], got 5"):
        mhch.evaluate(run_dir, threshold=5)


def test_predict_accepts_every_dialogue_form_and_stream_agrees(run_dir: Path) -> None:
    predictor = mhch.load(run_dir, threshold=0.4)
    assert predictor.model_name == "logreg" and predictor.threshold == 0.4
    dialogues = list(load_dataset(FIXTURE).parts["all"])[:2]
    raw = [json.loads(line) for line in FIXTURE.read_text(encoding="utf-8").splitlines()[:2]]
    records = [
        {"id": d.id, "utterances": [{"role": u.role.value, "text": u.text} for u in d.utterances]}
        for d in dialogues
    ]
    from_objects = predictor.predict(dialogues)
    assert [len(rows) for rows in from_objects] == [len(d.utterances) for d in dialogues]
    assert all(r["scored"] and r["transfer"] == (r["transfer_probability"] > 0.4) for r in from_objects[0])

    def strip(rows: list[list[dict]]) -> list[list[tuple]]:
        return [[(r["dialogue_id"], r["index"], r["transfer_probability"]) for r in d] for d in rows]

    assert strip(predictor.predict(raw)) == strip(from_objects)
    assert strip(predictor.predict(records)) == strip(from_objects)

    live = predictor.stream()
    for u, row in zip(dialogues[0].utterances, from_objects[0], strict=True):
        decision = live.add(u.role.value, text=u.text)
        assert decision["index"] == row["index"] and decision["transfer"] == row["transfer"]
        assert decision["transfer_probability"] == pytest.approx(row["transfer_probability"], abs=1e-6)
    assert set(decision) == set(row)  # the one predictions schema
    assert len(live.decisions) == len(dialogues[0].utterances)
    live.close()


def test_predict_warns_when_the_text_is_mostly_unknown_to_the_run(run_dir: Path) -> None:
    predictor = mhch.load(run_dir)
    english = [{"id": "en", "utterances": [{"role": "customer", "text": "where is my parcel please"}]}]
    with pytest.warns(UserWarning, match=r"% of the input's 5 tokens are not in the run's vocabulary"):
        predictor.predict(english)


def test_bad_input_gets_a_clear_error(run_dir: Path, tmp_path: Path) -> None:
    predictor = mhch.load(run_dir)
    with pytest.raises(TypeError, match=r"dialogues\[0\]: got a str; .*json.loads\(line\)"):
        predictor.predict(["hello"])
    with pytest.raises(TypeError, match=r"dialogues\[0\]: expected a Dialogue or a dict, got int"):
        predictor.predict([3])
    one = {"utterances": [{"role": "customer", "text": "hi"}]}
    with pytest.raises(
        TypeError, match=r"predict takes a list of dialogues, got one dialogue: pass \[dialogue\]"
    ):
        predictor.predict(one)
    with pytest.raises(
        ValueError, match=r"dialogues\[0\].*mhch"
    ):  # a marker given is checked, not overwritten
        predictor.predict([{**one, "mhch": 2}])
    with pytest.raises(ValueError, match=r"dialogues\[0\].*role"):
        predictor.predict([{"utterances": [{"role": "robot", "text": "hi"}]}])
    with pytest.raises(ValueError, match="threshold must be in"):
        mhch.load(run_dir, threshold=2.0)
    with pytest.raises(ValueError, match="no such run directory|not a run directory|does not exist"):
        mhch.load(tmp_path / "nope")


def test_a_stream_takes_what_a_notebook_has_and_closes_once(tmp_path: Path) -> None:
    """Token ids as numpy arrays, tuples or numpy integers score as the list would, in predict
    and in a stream; a role in another case is read as a dialogue file reads it; a closed stream
    refuses more utterances and a second close does nothing."""
    import numpy as np

    torch.set_num_threads(1)
    run = mhch.train("logreg", "synth", tmp_path / "run", epochs=1, batch_size=8).run_dir
    predictor = mhch.load(run)
    ids = [3, 5, 7]
    expected = predictor.predict([{"utterances": [{"role": "customer", "token_ids": ids}]}])[0][0]
    for given in (np.array(ids), tuple(ids), [np.int64(t) for t in ids], torch.tensor(ids)):
        row = predictor.predict([{"utterances": [{"role": "customer", "token_ids": given}]}])[0][0]
        assert row["transfer_probability"] == expected["transfer_probability"], type(given)
        live = predictor.stream()
        decision = live.add("Customer", token_ids=given)
        assert decision["transfer_probability"] == pytest.approx(expected["transfer_probability"], abs=1e-6)
        live.close()
        live.close()
        with pytest.raises(RuntimeError, match="was closed"):
            live.add("customer", token_ids=ids)
    with pytest.raises(ValueError, match="token_ids must be a list of non-negative integers"):
        predictor.predict([{"utterances": [{"role": "customer", "token_ids": np.array([1.5])}]}])
    predictor.stream().close()  # a stream closed before its first utterance
    text_only = [
        {"id": "a", "utterances": [{"role": "customer", "token_ids": ids}, {"role": "agent", "text": "hi"}]}
    ]
    with pytest.raises(
        ValueError,
        match=r"dialogue 0 \('a'\) utterance 1: this model was trained on token ids .* send 'token_ids'",
    ):
        predictor.predict(text_only)


def test_text_options_are_checked_on_any_data(tmp_path: Path) -> None:
    """A misspelt text option is refused whatever the data; a right one on token-id data, where it
    would change only the run's name, is refused before anything is written."""
    with pytest.raises(ValueError, match="invalid text options: languagez"):
        mhch.train("logreg", "synth", tmp_path / "a", epochs=1, text={"languagez": "en"})
    with pytest.raises(ValueError, match=r"prepare raw text, and dataset 'synth' has token ids"):
        mhch.train("logreg", "synth", tmp_path / "b", epochs=1, text={"language": "en"})
    assert not (tmp_path / "b").exists()


def test_train_gives_the_cli_warnings_and_leaves_the_callers_generators_alone(tmp_path: Path) -> None:
    """A training part without a transferable utterance is warned of, as `mhch train` does; the
    run's seeding does not change what the caller's random, numpy and torch draw next."""
    import random

    import numpy as np

    records = [json.loads(line) for line in FIXTURE.read_text(encoding="utf-8").splitlines()]
    for record in records:
        for u in record["session"]:
            u["label"] = 0
    flat = tmp_path / "no_transfers.jsonl"
    flat.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    random.seed(11), np.random.seed(11), torch.manual_seed(11)
    expected = (random.random(), float(np.random.rand()), float(torch.rand(1)))
    random.seed(11), np.random.seed(11), torch.manual_seed(11)
    with pytest.warns(UserWarning) as caught:
        mhch.train("logreg", flat, tmp_path / "run", epochs=1, n_folds=3, batch_size=4, text={"min_count": 1})
    messages = [str(w.message) for w in caught]
    assert any("none of the training part's" in m and "is transferable" in m for m in messages), messages
    # the fix `mhch train` gives: no threshold can be chosen on a validation part without transfers
    degenerate = [m for m in messages if "degenerate predictions" in m]
    assert degenerate and all("no transferable utterance to choose a threshold on" in m for m in degenerate)
    assert (random.random(), float(np.random.rand()), float(torch.rand(1))) == expected


def test_a_device_this_machine_lacks_is_refused_before_the_run_directory(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"device 'gpu0' is not a torch device"):
        mhch.train("logreg", "synth", tmp_path / "a", epochs=1, device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device 'cuda': no CUDA device is available here"):
            mhch.train("logreg", "synth", tmp_path / "a", epochs=1, device="cuda")
    assert not (tmp_path / "a").exists()


def test_a_folder_of_other_files_is_refused_as_a_run_directory(tmp_path: Path) -> None:
    """out="." in a project would scatter config.json, metrics.json, ... among its files."""
    (tmp_path / "notes.txt").write_text("mine", encoding="utf-8")
    with pytest.raises(ValueError, match=r"holds files that are no run's \(notes.txt\) and no config.json"):
        mhch.train("logreg", "synth", tmp_path, epochs=1)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_stream_stops_at_the_limit_load_was_given_and_names_that_argument(run_dir: Path) -> None:
    from mhch.serving.errors import ConversationLimitError

    live = mhch.load(run_dir, max_utterances=2).stream()
    live.add("customer", text="你好")
    live.add("agent", text="您好")
    with pytest.raises(
        ConversationLimitError, match=r"already has 2 utterances, the most a stream takes \(mhch"
    ):
        live.add("customer", text="转人工")
    assert len(live.decisions) == 2
    with pytest.raises(ValueError, match="max_utterances must be >= 1, got 0"):
        mhch.load(run_dir, max_utterances=0)
    import numpy as np

    assert mhch.load(run_dir, max_utterances=np.int64(3)).max_utterances == 3
    with pytest.raises(TypeError, match="max_utterances must be an int, got str"):
        mhch.load(run_dir, max_utterances="5")  # type: ignore[arg-type]


def test_a_model_with_diverged_weights_is_a_clear_error_not_nan_rows(run_dir: Path, tmp_path: Path) -> None:
    from mhch.serving.batch import predict_file
    from mhch.serving.errors import ModelOutputError

    predictor = mhch.load(run_dir)
    with torch.no_grad():
        for weight in predictor.run.model.parameters():
            weight.fill_(float("nan"))
    dialogue = {"id": "d", "utterances": [{"role": "customer", "text": "你好"}]}
    with pytest.raises(ModelOutputError, match=r"non-finite output for dialogue 0 \('d'\) utterance 0"):
        predictor.predict([dialogue])
    source = tmp_path / "in.jsonl"
    source.write_text(json.dumps({"mhch": 1, **dialogue}, ensure_ascii=False) + "\n", encoding="utf-8")
    with pytest.raises(ModelOutputError, match="nothing was written"):
        predict_file(predictor.run, source, tmp_path / "out.jsonl")
    assert not (tmp_path / "out.jsonl").exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "in.jsonl"
    ]


def test_evaluate_on_other_data_refuses_a_part_holding_dialogues_the_run_trained_on(
    run_dir: Path, tmp_path: Path
) -> None:
    from mhch.data.readers.jsonl import dialogue_to_record
    from mhch.data.splits import make_split

    # the run's own file under another name: its test part is the held-out one, same metrics
    copy = tmp_path / "copy.jsonl"
    copy.write_bytes(FIXTURE.read_bytes())
    assert mhch.evaluate(run_dir, data=copy) == mhch.evaluate(run_dir)
    # an edited copy that splits otherwise: its "test" part holds dialogues the run trained on
    train = make_split(load_dataset(FIXTURE), fold=0, n_folds=3).train
    edited = tmp_path / "edited.jsonl"
    edited.write_text("".join(json.dumps(dialogue_to_record(d)) + "\n" for d in train), encoding="utf-8")
    with pytest.raises(
        ValueError, match=r"edited\.jsonl: \d+ of the \d+ dialogues of its test part .* trained on"
    ):
        mhch.evaluate(run_dir, data=edited)
    # other dialogues altogether (a cross-domain check) are evaluated
    other = tmp_path / "other.jsonl"
    records = [dialogue_to_record(d) for d in train]
    for record in records:
        for u in record["utterances"]:
            u["text"] = u["text"] + "吗"
    other.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
    assert "f1" in mhch.evaluate(run_dir, data=other)

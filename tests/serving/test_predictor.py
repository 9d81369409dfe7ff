"""Streaming decisions equal offline batch decisions; non-causal models are refused;
conversation state is bounded (LRU and idle expiry)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from serving_helpers import FIXTURE, FutureLeakingModel, TinyCausalModel, TinyRun, make_loaded_run

from mhch.models.registry import DataInfo
from mhch.serving.predictor import (
    ConversationLimitError,
    HandoffPredictor,
    InvalidUtteranceError,
    NotServableError,
    UnknownConversationError,
    predict_dialogues,
    predict_file,
)


def test_streaming_equals_offline_for_every_utterance(tiny_run: TinyRun) -> None:
    predictor = HandoffPredictor(tiny_run.run)
    dialogues = tiny_run.raw_split.train + tiny_run.raw_split.validation + tiny_run.raw_split.test
    offline = predict_dialogues(tiny_run.run.model, tiny_run.split.train + tiny_run.split.validation
                                + tiny_run.split.test, tiny_run.run.truncation, 0.5)  # fmt: skip
    probabilities = []
    checked = 0
    for dialogue, expected in zip(dialogues, offline, strict=True):
        kept = dialogue.utterances[: predictor.max_utterances]
        assert len(expected) == len(kept)
        for i, u in enumerate(kept):
            got = predictor.add_utterance(dialogue.id, u.role, text=u.text)
            want = expected[i]
            assert got.index == want.index == i
            assert got.probability == pytest.approx(want.probability, abs=1e-6)
            assert got.user_state == pytest.approx(want.user_state, abs=1e-6)
            assert got.transfer == want.transfer
            probabilities.append(got.probability)
            checked += 1
    assert checked == sum(min(len(d), predictor.max_utterances) for d in dialogues)
    assert max(probabilities) - min(probabilities) > 0.05  # a trained model, not a constant
    # The whole-dialogue path of the predictor is the same offline computation.
    first = dialogues[0]
    scored = predictor.score_dialogue([{"role": u.role.value, "text": u.text} for u in first.utterances[:6]])
    assert [d.probability for d in scored] == pytest.approx([d.probability for d in offline[0]], abs=1e-12)


def test_streaming_does_constant_work_per_utterance(tiny_run: TinyRun) -> None:
    calls: list[int] = []
    model = tiny_run.run.model
    original = model.cell.forward

    def counting(x: torch.Tensor, h: torch.Tensor | None = None) -> torch.Tensor:
        calls.append(x.shape[0])
        return original(x, h)

    model.cell.forward = counting  # type: ignore[method-assign]
    try:
        predictor = HandoffPredictor(tiny_run.run)
        for i in range(5):
            predictor.add_utterance("c", "customer", text=f"第{i}次问快递到哪里了")
    finally:
        del model.cell.forward
    assert calls == [1, 1, 1, 1, 1]  # one GRU step on one row per utterance, no re-encoding


def test_non_causal_model_is_refused_with_an_explanation(tiny_run: TinyRun, tmp_path: Path) -> None:
    vocab = tiny_run.run.vocab
    run = make_loaded_run(FutureLeakingModel(len(vocab)), vocab, tiny_run.run.data_info, tmp_path)
    with pytest.raises(NotServableError, match=r"mode 'faithful'.*not causal.*mode=causal"):
        HandoffPredictor(run)
    # Offline batch prediction of the same model is fine.
    assert predict_dialogues(run.model, tiny_run.split.test, run.truncation, 0.5)


def test_threshold_override_and_decisions(tiny_run: TinyRun) -> None:
    low = HandoffPredictor(tiny_run.run, threshold=0.0)
    high = HandoffPredictor(tiny_run.run, threshold=1.0)
    a = low.add_utterance("x", "customer", text="我要投诉")
    b = high.add_utterance("x", "customer", text="我要投诉")
    assert a.probability == b.probability
    assert (a.transfer, a.threshold) == (True, 0.0)
    assert (b.transfer, b.threshold) == (False, 1.0)
    with pytest.raises(ValueError, match="threshold"):
        HandoffPredictor(tiny_run.run, threshold=1.5)


def test_lru_eviction_and_per_conversation_limit(tiny_run: TinyRun) -> None:
    predictor = HandoffPredictor(tiny_run.run, max_conversations=3)
    for cid in ("a", "b", "c"):
        predictor.add_utterance(cid, "customer", text="在吗")
    predictor.add_utterance("a", "agent", text="亲，在的")  # a is now the most recent
    predictor.add_utterance("d", "customer", text="hello")  # evicts b, the least recently active
    assert predictor.conversation_count() == 3
    assert predictor.stats.evicted == 1
    with pytest.raises(UnknownConversationError, match="'b'"):
        predictor.get("b")
    assert len(predictor.get("a").decisions) == 2
    # A conversation holds at most the model's 6 utterances (TRUNCATION in conftest).
    for _ in range(4):
        predictor.add_utterance("a", "customer", text="快递呢")
    with pytest.raises(ConversationLimitError, match="already has 6 utterances"):
        predictor.add_utterance("a", "customer", text="快递呢")
    predictor.delete("a")
    with pytest.raises(UnknownConversationError):
        predictor.delete("a")


def test_idle_conversations_expire(tiny_run: TinyRun) -> None:
    now = [100.0]
    predictor = HandoffPredictor(tiny_run.run, idle_seconds=10, clock=lambda: now[0])
    predictor.add_utterance("old", "customer", text="在吗")
    now[0] = 105.0
    predictor.add_utterance("new", "customer", text="在吗")
    now[0] = 110.0  # "old" idle for 10 s: gone; "new" idle for 5 s: kept
    assert predictor.conversation_count() == 1
    assert predictor.get("new").idle_seconds == 5.0
    with pytest.raises(UnknownConversationError):
        predictor.get("old")
    assert predictor.stats.expired == 1
    # A fresh utterance for an expired id starts a new conversation at index 0.
    assert predictor.add_utterance("old", "customer", text="在吗").index == 0


def test_bad_input_is_rejected_before_any_state_changes(tiny_run: TinyRun, tmp_path: Path) -> None:
    predictor = HandoffPredictor(tiny_run.run)
    with pytest.raises(InvalidUtteranceError, match="role must be 'customer' or 'agent'"):
        predictor.add_utterance("z", "robot", text="hi")
    with pytest.raises(InvalidUtteranceError, match="trained on raw text: send 'text'"):
        predictor.add_utterance("z", "customer", token_ids=[3, 4])
    assert predictor.conversation_count() == 0
    # A token-id run: ids must be inside the vocabulary and required features present.
    info = DataInfo(vocab_size=10, has_term_frequency=True)
    ids_run = make_loaded_run(TinyCausalModel(10), None, info, tmp_path)
    ids_predictor = HandoffPredictor(ids_run)
    with pytest.raises(InvalidUtteranceError, match="token id 10 is outside the model's vocabulary of 10"):
        ids_predictor.add_utterance("z", "customer", token_ids=[3, 10], features={"tf": [0.1, 0.2]})
    with pytest.raises(InvalidUtteranceError, match="needs the per-utterance features tf"):
        ids_predictor.add_utterance("z", "customer", token_ids=[3, 4])
    with pytest.raises(InvalidUtteranceError, match="one value per token id"):
        ids_predictor.add_utterance("z", "customer", token_ids=[3, 4], features={"tf": [0.1]})
    with pytest.raises(InvalidUtteranceError, match="has no vocabulary for text"):
        ids_predictor.add_utterance("z", "customer", text="hello")
    ok = ids_predictor.add_utterance("z", "customer", token_ids=[3, 4], features={"tf": [0.1, 0.2]})
    assert ok.index == 0 and 0.0 < ok.probability < 1.0


def test_predict_file_writes_one_row_per_utterance(tiny_run: TinyRun, tmp_path: Path) -> None:
    run = dataclasses.replace(tiny_run.run, threshold=0.3)
    out = tmp_path / "pred" / "rows.jsonl"
    rows, scored = predict_file(run, FIXTURE, out)
    lines = [json.loads(line) for line in out.read_text(encoding="utf-8").splitlines()]
    total = sum(len(json.loads(line)["session"]) for line in FIXTURE.read_text(encoding="utf-8").splitlines())
    assert rows == len(lines) == total
    assert scored == sum(1 for r in lines if r["scored"])
    first = lines[0]
    assert first["dialogue_id"] == "zh_1" and first["index"] == 0 and first["role"] == "customer"
    assert first["label"] == "normal"
    assert first["transfer"] == (first["transfer_probability"] > 0.3)
    assert len(first["user_state"]) == 3
    assert [p.name for p in out.parent.iterdir()] == ["rows.jsonl"]

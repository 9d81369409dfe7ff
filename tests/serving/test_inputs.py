"""Checking request utterances against what the run was trained on."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from serving_helpers import TinyCausalModel, TinyRun, make_loaded_run

from mhch.models.registry import DataInfo
from mhch.serving.errors import InvalidUtteranceError
from mhch.serving.inputs import UtteranceChecker, required_features
from mhch.serving.predictor import HandoffPredictor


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


def test_dialogue_errors_name_the_utterance_and_features_are_checked() -> None:
    info = DataInfo(vocab_size=10, has_pos=True, has_sentiment_score=True, pos_vocab_size=4)
    checker = UtteranceChecker(None, info)
    assert required_features(info) == ["pos", "sentiment_score"]
    good = {"role": "agent", "token_ids": [1, 2], "features": {"pos": [0, 3], "sentiment_score": 0.5}}
    assert [u.token_ids for u in checker.make_dialogue([good, good])] == [[1, 2], [1, 2]]
    with pytest.raises(InvalidUtteranceError, match="utterance 1: no 'role'"):
        checker.make_dialogue([good, {"token_ids": [1]}])
    bad_pos = {**good, "features": {"pos": [0, 4], "sentiment_score": 0.5}}
    with pytest.raises(
        InvalidUtteranceError, match=r"utterance 0: feature 'pos' must hold integer tag ids in 0..3"
    ):
        checker.make_dialogue([bad_pos])
    with pytest.raises(InvalidUtteranceError, match="'sentiment_score' must be a finite number"):
        checker.make_utterance("agent", token_ids=[1], features={"pos": [0], "sentiment_score": float("nan")})


def test_only_the_features_the_model_reads_are_required() -> None:
    """A run trained on data with tf, POS and sentiment scores, by a model that reads only POS
    (DAMI with use_term_frequency=false, use_sentiment=false): requests need POS alone; the
    other trained features are still accepted and checked."""
    info = DataInfo(
        vocab_size=10, has_term_frequency=True, has_pos=True, has_sentiment_score=True, pos_vocab_size=4
    )
    checker = UtteranceChecker(None, info, frozenset({"pos"}))
    assert checker.required == ["pos"]
    assert checker.make_utterance("agent", token_ids=[1, 2], features={"pos": [0, 3]}).features == {
        "pos": [0, 3]
    }
    with pytest.raises(InvalidUtteranceError, match="needs the per-utterance features pos; missing: pos"):
        checker.make_utterance("agent", token_ids=[1, 2], features={"tf": [0.1, 0.2]})
    with pytest.raises(InvalidUtteranceError, match="'tf' must hold scaled term frequencies"):
        checker.make_utterance("agent", token_ids=[1], features={"pos": [0], "tf": [3.0]})
    assert UtteranceChecker(None, info, frozenset()).required == []
    assert UtteranceChecker(None, info, None).required == ["tf", "pos", "sentiment_score"]


def test_models_declare_the_features_they_read() -> None:
    from mhch.catalog import build_model

    info = DataInfo(vocab_size=10, has_term_frequency=True, has_pos=True, has_sentiment_score=True)
    tiny = {"embedding_dim": 4, "rnn_dim": 4, "dense_dim": 4}
    dami, _ = build_model("dami", {**tiny, "use_sentiment": False}, info)
    assert dami.input_features() == {"tf", "pos"}
    cem, _ = build_model("cem-dami-c", {"backbone": {**tiny, "use_pos": False}}, info)
    assert cem.input_features() == {"tf", "sentiment_score"}
    for name in ("rssn", "logreg", "han", "bert", "mt-es"):
        assert (
            build_model(name, {}, dataclasses.replace(info, has_satisfaction=True))[0].input_features()
            == set()
        )


class _ReadsTermFrequencyOnly(TinyCausalModel):
    def input_features(self) -> frozenset[str]:
        return frozenset({"tf"})


def test_live_text_computes_only_what_the_model_reads(
    tiny_run: TinyRun, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A raw-text model that reads no sentiment score or POS tags never pays for SnowNLP or
    jieba's tagger on a live utterance, and its outputs equal the offline path's."""
    import mhch.text.prepare as prepare
    from mhch.serving.batch import predict_dialogues

    model = _ReadsTermFrequencyOnly(len(tiny_run.run.vocab))
    model.load_state_dict(tiny_run.run.model.state_dict())
    model.eval()
    run = make_loaded_run(model, tiny_run.run.vocab, tiny_run.run.data_info, tmp_path)
    offline = predict_dialogues(model, tiny_run.split.test, run.truncation, 0.5)  # every feature computed

    def unused(*args: object, **kwargs: object) -> None:
        raise AssertionError("computed a feature the model does not read")

    monkeypatch.setattr(prepare, "snownlp_probability", unused)
    monkeypatch.setattr(prepare, "vader_probability", unused)
    monkeypatch.setattr(prepare, "tokenize_with_pos", unused)
    predictor = HandoffPredictor(run)
    predictor.warm_up()
    for dialogue, expected in zip(tiny_run.raw_split.test, offline, strict=True):
        for u, want in zip(dialogue.utterances, expected, strict=True):
            got = predictor.add_utterance(dialogue.id, u.role, text=u.text)
            assert got.probability == pytest.approx(want.probability, abs=1e-6)


def test_a_model_reading_every_feature_still_gets_them_live(tiny_run: TinyRun) -> None:
    from mhch.data.schema import Role, Utterance
    from mhch.text.prepare import prepare_utterance

    vocab = tiny_run.run.vocab
    checker = UtteranceChecker(vocab, tiny_run.run.data_info)  # model_features None: all
    text = "质量太差了，我要退货"
    live = checker.make_utterance("customer", text=text)
    full = prepare_utterance(Utterance(role=Role.CUSTOMER, text=text), vocab)
    assert live.token_ids == full.token_ids and live.features == full.features
    assert set(live.features) == {"tf", "pos", "sentiment_score"}
    assert live.sentiment is None and full.sentiment is not None  # the label is training data only

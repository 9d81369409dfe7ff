"""Preparing a raw-text split: vocabulary from train only, ids, sentiment, DAMI features;
the prediction-time path gives the same input as the training-time one."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest

from mhch.data.batching import collate
from mhch.data.registry import load_dataset
from mhch.data.schema import Dialogue, Role, Sentiment, Utterance
from mhch.data.splits import Split, make_split
from mhch.text import Vocabulary, apply_text, prepare_text_split, prepare_utterance
from mhch.text.features import pos_ids
from mhch.text.sentiment import snownlp_probability
from mhch.text.tokenize import tokenize, tokenize_with_pos

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "raw_dialogues.jsonl"


@pytest.fixture(scope="module")
def raw_split() -> Split:
    return make_split(load_dataset(FIXTURE), fold=0, n_folds=3)


@pytest.fixture(scope="module")
def prepared(raw_split: Split) -> tuple[Split, Vocabulary]:
    return prepare_text_split(raw_split, {})


def test_fixture_has_chinese_and_english_text(raw_split: Split) -> None:
    texts = [u.text or "" for part in (raw_split.train, raw_split.test) for d in part for u in d.utterances]
    assert any("转人工" in t for t in texts) or any("发货" in t for t in texts)
    assert any("order" in t.lower() for t in texts)
    assert all(u.token_ids is None for d in raw_split.train for u in d.utterances)


def test_vocabulary_comes_from_the_training_part_only(
    raw_split: Split, prepared: tuple[Split, Vocabulary]
) -> None:
    _, vocab = prepared
    train_counts = Counter(t for d in raw_split.train for u in d.utterances for t in tokenize(u.text or ""))
    expected = sorted((t for t, c in train_counts.items() if c >= 2), key=lambda t: (-train_counts[t], t))
    assert vocab.tokens == ["<pad>", "<unk>", *expected]
    test_only = {t for d in raw_split.test for u in d.utterances for t in tokenize(u.text or "")} - set(
        train_counts
    )
    assert test_only, "the fixture split should have test-only tokens"
    assert all(vocab.token_id(t) == 1 for t in test_only)


def test_every_utterance_gets_ids_and_aligned_features(
    raw_split: Split, prepared: tuple[Split, Vocabulary]
) -> None:
    split, vocab = prepared
    assert vocab.term_frequency is not None
    for raw_part, part in ((raw_split.train, split.train), (raw_split.test, split.test)):
        for raw_d, d in zip(raw_part, part, strict=True):
            for raw_u, u in zip(raw_d.utterances, d.utterances, strict=True):
                tokens, tags = tokenize_with_pos(raw_u.text or "")
                assert u.token_ids == vocab.encode(tokens)
                assert u.features["tf"] == vocab.term_frequency.scaled(tokens)
                assert u.features["pos"] == pos_ids(tags)
                assert u.features["sentiment_score"] == snownlp_probability(raw_u.text or "")
                assert u.sentiment == raw_u.sentiment  # labels win over SnowNLP
                assert all(0.0 < v <= 1.0 for v in u.features["tf"])
    # The input split is left untouched.
    assert all(u.token_ids is None for d in raw_split.train for u in d.utterances)
    batch = collate(split.train[:3])
    assert batch.term_frequency is not None and batch.pos_ids is not None
    assert batch.sentiment_score is not None


def test_prediction_path_matches_training_path(raw_split: Split, prepared: tuple[Split, Vocabulary]) -> None:
    split, vocab = prepared
    again = apply_text(raw_split.test, vocab)
    assert again == split.test
    first = raw_split.test[0].utterances[1]
    assert prepare_utterance(first, vocab) == split.test[0].utterances[1]


def test_missing_sentiment_comes_from_snownlp_with_thresholds() -> None:
    dialogue = Dialogue(
        "d",
        [
            Utterance(Role.CUSTOMER, text="质量太差了，差评"),
            Utterance(Role.AGENT, text="非常喜欢，质量很好"),
            Utterance(Role.CUSTOMER, text="terrible service"),
            Utterance(Role.CUSTOMER, text="质量太差了", sentiment=Sentiment.POSITIVE),
        ],
    )
    split = Split([dialogue], [dialogue], [dialogue], "public-subset", 0, 5, "test")
    out, _ = prepare_text_split(split, {"min_count": 1})
    got = [u.sentiment for u in out.train[0].utterances]
    assert got == [Sentiment.NEGATIVE, Sentiment.POSITIVE, Sentiment.NEUTRAL, Sentiment.POSITIVE]
    # Moving the negative threshold below SnowNLP's 0.005 makes the first one neutral.
    strict, _ = prepare_text_split(split, {"min_count": 1, "sentiment_negative_below": 0.001})
    assert strict.train[0].utterances[0].sentiment is Sentiment.NEUTRAL


def test_options_without_features_and_with_forced_language() -> None:
    dialogue = Dialogue("d", [Utterance(Role.CUSTOMER, text="我要转人工", sentiment=Sentiment.NEGATIVE)] * 2)
    split = Split([dialogue], [], [], "public-subset", 0, 5, "test")
    out, vocab = prepare_text_split(split, {"features": [], "language": "en"})
    u = out.train[0].utterances[0]
    assert u.features == {}
    assert vocab.tokens[2:] == ["我要转人工"]
    assert vocab.term_frequency is None
    assert Vocabulary.from_dict(vocab.to_dict()).text_options["language"] == "en"


def test_bad_input_is_reported_clearly() -> None:
    bad = Dialogue("broken-7", [Utterance(Role.CUSTOMER, text="hi"), Utterance(Role.AGENT)])
    split = Split([bad], [], [], "public-subset", 0, 5, "test")
    with pytest.raises(ValueError, match=r"dialogue 'broken-7', utterance 1: neither text nor token ids"):
        prepare_text_split(split, {})
    good = Dialogue("ok", [Utterance(Role.CUSTOMER, text="hi")])
    with pytest.raises(ValueError, match=r"invalid text options: min_count"):
        prepare_text_split(Split([good], [], [], "public-subset", 0, 5, "t"), {"min_count": 0})
    with pytest.raises(ValueError, match=r"invalid text options: tokenizer"):
        prepare_text_split(Split([good], [], [], "public-subset", 0, 5, "t"), {"tokenizer": "x"})


ENGLISH = Dialogue(
    "en",
    [
        Utterance(Role.CUSTOMER, text="Where is my order? This is useless!"),
        Utterance(Role.AGENT, text="Let me check your order."),
        Utterance(Role.CUSTOMER, text="Thanks, great help", sentiment=Sentiment.NEUTRAL),
        Utterance(Role.CUSTOMER, text="order 12345"),
    ],
)
CHINESE = Dialogue(
    "zh",
    [
        Utterance(Role.CUSTOMER, text="质量太差了，我要转人工"),
        Utterance(Role.AGENT, text="亲，您好，请问有什么可以帮您"),
        Utterance(Role.CUSTOMER, text="ok"),
    ],
)


def _one_part(dialogue: Dialogue) -> Split:
    return Split([dialogue], [dialogue], [dialogue], "public-subset", 0, 5, "test")


@pytest.mark.parametrize("options", [{}, {"language": "en"}])
def test_english_gets_vader_sentiment_and_no_pos(options: dict) -> None:
    from mhch.text.sentiment import vader_probability
    from mhch.training.data import build_data_info

    out, vocab = prepare_text_split(_one_part(ENGLISH), {"min_count": 1, **options})
    utterances = out.train[0].utterances
    assert all("pos" not in u.features for u in utterances)
    assert [u.features["sentiment_score"] for u in utterances] == [
        vader_probability(u.text or "") for u in ENGLISH.utterances
    ]
    # Unlabelled utterances take VADER's class; the label of the third one is kept.
    assert [u.sentiment for u in utterances] == [Sentiment.NEGATIVE, *[Sentiment.NEUTRAL] * 3]
    saved = Vocabulary.from_dict(vocab.to_dict()).text_options
    assert saved["corpus_language"] == "en"
    assert (saved["sentiment_negative_below"], saved["sentiment_positive_above"]) == (0.475, 0.525)
    assert saved["features"] == ["tf", "sentiment_score"]
    assert apply_text([ENGLISH], vocab) == out.test
    assert prepare_utterance(ENGLISH.utterances[0], vocab) == utterances[0]
    batch = collate(out.train)
    assert batch.pos_ids is None and batch.sentiment_score is not None
    info = build_data_info(out.train, len(vocab), None)
    assert info.has_pos is False and info.has_sentiment_score and info.has_term_frequency


def test_a_chinese_corpus_keeps_jieba_pos_and_snownlp_and_saves_its_language() -> None:
    out, vocab = prepare_text_split(_one_part(CHINESE), {"min_count": 1})
    utterances = out.train[0].utterances
    assert [u.features["pos"] for u in utterances] == [
        pos_ids(tokenize_with_pos(u.text or "")[1]) for u in CHINESE.utterances
    ]
    assert [u.features["sentiment_score"] for u in utterances] == [
        snownlp_probability(u.text or "") for u in CHINESE.utterances
    ]
    assert utterances[2].features["sentiment_score"] == 0.5  # "ok": SnowNLP's neutral, not VADER
    assert vocab.text_options["corpus_language"] == "zh"
    assert (
        vocab.text_options["sentiment_negative_below"],
        vocab.text_options["sentiment_positive_above"],
    ) == (
        0.4,
        0.6,
    )


def test_a_vocabulary_without_a_corpus_language_keeps_the_path_it_was_built_with() -> None:
    # Vocabularies saved before the corpus language existed were built on the SnowNLP / jieba
    # POS path, English runs included (POS eng/m/x, sentiment 0.5): they must keep it.
    out, vocab = prepare_text_split(_one_part(ENGLISH), {"min_count": 1, "language": "en"})
    legacy = dict(vocab.text_options)
    del legacy["corpus_language"]
    legacy.update(
        features=["tf", "pos", "sentiment_score"], sentiment_negative_below=0.4, sentiment_positive_above=0.6
    )
    old = Vocabulary(vocab.tokens, vocab.term_frequency, legacy)
    (again,) = apply_text([ENGLISH], old)
    assert [u.features["pos"] for u in again.utterances] == [
        pos_ids(tokenize_with_pos(u.text or "", "en")[1]) for u in ENGLISH.utterances
    ]
    assert {u.features["sentiment_score"] for u in again.utterances} == {0.5}
    assert [u.token_ids for u in again.utterances] == [u.token_ids for u in out.test[0].utterances]


def test_the_corpus_language_follows_the_training_majority() -> None:
    from mhch.text.prepare import corpus_language

    assert corpus_language(["我要转人工", "ok", "好的"], "auto") == "zh"
    assert corpus_language(["hello", "我要转人工", "thanks"], "auto") == "en"
    assert corpus_language(["hello"], "zh") == "zh" and corpus_language(["你好"], "en") == "en"


def test_every_text_option_is_in_the_help_with_its_default() -> None:
    from mhch.text.prepare import TextOptions, text_options_help

    lines = text_options_help().splitlines()
    assert [line.split(" ", 1)[0] for line in lines] == list(TextOptions.model_fields)
    assert "min_count (default 2): drop tokens" in lines[2]
    assert lines[0].startswith("language (default auto): auto, zh or en.")


def test_train_help_lists_every_text_option() -> None:
    from typer.testing import CliRunner

    from mhch.cli.main import app
    from mhch.text.prepare import TextOptions

    result = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for name in TextOptions.model_fields:
        assert f"{name} (default " in result.output


def test_a_misspelt_text_option_is_answered_with_the_key_meant() -> None:
    from mhch.text.prepare import parse_text_options

    with pytest.raises(ValueError, match=r"langauge: no such text option \(did you mean 'language'\?\)"):
        parse_text_options({"langauge": "en"})
    with pytest.raises(ValueError, match=r"zzz: no such text option \(the keys are language, lowercase"):
        parse_text_options({"zzz": 1})

"""What a finished run's meta.json and metrics.json warn of, as lines: the one list both
``mhch train`` (on stderr) and :func:`mhch.train` (as UserWarnings) give."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mhch.data.label_checks import split_label_warnings
from mhch.evaluation.evaluate import degenerate_warning

# language=auto gives a corpus one path; a share of Chinese utterances in this band is a mixed corpus
MIXED_LANGUAGE_BAND = (0.1, 0.9)


def mixed_language_note(meta: dict[str, Any], text: dict[str, Any]) -> str | None:
    """A note where language=auto chose one language path for a corpus that mixes both."""
    language = meta.get("text_language") or {}
    share = language.get("chinese_share")
    if text.get("language", "auto") != "auto" or share is None:
        return None
    low, high = MIXED_LANGUAGE_BAND
    if not low <= share <= high:
        return None
    corpus = language.get("corpus")
    path = "VADER sentiment, no POS feature" if corpus == "en" else "SnowNLP sentiment and jieba POS"
    other = "zh" if corpus == "en" else "en"
    return (
        f"note: {100 * share:.0f}% of the training utterances hold Chinese characters, and language=auto "
        f"gave the whole corpus the {corpus!r} path ({path}); where the other language matters more, "
        f"retrain with --text language={other} (docs/own-data.md)"
    )


def extra_train_lines(meta: dict[str, Any]) -> list[str]:
    """What a run's meta.json says of its extra training dialogues, for the terminal: how many,
    with which handoff labels, and a note where they can teach the model little."""
    extra = meta.get("extra_train")
    if not extra:
        return []
    silver = extra.get("handoff_labels") == "silver"
    labels = "silver (the sentiment rule, docs/data.md §11.3)" if silver else "none (handoff loss masked)"
    lines = [f"extra training dialogues: {extra['dialogues']} of {extra['data']}, handoff labels {labels}"]
    corpus = ((meta.get("pretraining") or {}).get("corpus") or {}).get("extra_train") or {}
    if corpus.get("in_fine_tuning_epochs") is False:
        lines.append("note: they join the masked-LM pretraining only, not the fine-tuning epochs")
    config = meta.get("model_config") or {}
    weight = config.get("sentiment_loss_weight", (config.get("backbone") or {}).get("sentiment_loss_weight"))
    if not silver and weight == 0:
        lines.append(
            "note: sentiment_loss_weight is 0, so they train the satisfaction head only "
            "(--param sentiment_loss_weight=0.3 adds their sentiment labels, as docs/results.md's "
            "issue-15 runs do)"
        )
    return lines


def run_warnings(
    meta: dict[str, Any], metrics: dict[str, Any], text: dict[str, Any], threshold: float, run_dir: Path | str
) -> list[str]:
    """Every warning and note of a finished run: a mixed-language corpus, extra dialogues that can
    teach little, what its split parts can teach and test, and degenerate predictions (with the
    fix that applies: a threshold chosen on validation, unless validation has no transfer)."""
    lines = []
    mixed = mixed_language_note(meta, text)
    if mixed:
        lines.append(mixed)
    lines += [line for line in extra_train_lines(meta) if line.startswith("note:")]
    lines += split_label_warnings(meta.get("split_labels") or {})
    # metrics.json's flags (test and validation, at the run's threshold): a degenerate run's F1 is
    # 0 or its precision the base rate, however good its accuracy looks.
    validation_labels = (meta.get("split_labels") or {}).get("validation") or {}
    thresholdable = validation_labels.get("transferable", 1) > 0  # older runs: not recorded
    for key, where in (("degenerate", "the test split"), ("validation_degenerate", "the validation split")):
        kind = metrics.get(key)
        if kind:
            lines.append(degenerate_warning(kind, where, threshold, run_dir, thresholdable=thresholdable))
    return lines

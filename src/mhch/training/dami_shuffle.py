"""Reproduction of the original DAMI trainer's shuffle bug (docs/design/dami.md §3 "Data
order" and docs/design/dami.md D13), used only when a run sets ``dami_shuffle_bug``.

The original shuffles its per-dialogue arrays with an aliased in-place slice assignment, so
the term-frequency and sentiment-score rows of about half of the dialogues end up paired
with another dialogue's utterances. :func:`dami_misaligned_epoch` builds that epoch's
dialogue list, so the generic trainer only has to batch it in the given order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from mhch.data.schema import FEATURE_SENTIMENT_SCORE, FEATURE_TERM_FREQUENCY, Dialogue


def dami_feature_sources(order: Sequence[int]) -> list[int]:
    """docs/design/dami.md §3 "Data order": after the original's aliased in-place slice
    assignment, TF/sentiment row i holds original row f(i), f(i) = π(i) if π(i) >= i else
    f(π(i))."""
    sources: list[int] = []
    for i, p in enumerate(order):
        # p < i means row p was already overwritten, with row f(p), before row i copied it.
        sources.append(p if p >= i else sources[p])
    return sources


def _donor_features(receiver: Dialogue, donor: Dialogue) -> Dialogue:
    """``receiver`` with the TF and sentiment-score features of ``donor``, position by
    position, as the original's [N, 30, 50] / [N, 30] rows would pair them (zeros where the
    donor has no utterance or no token there)."""
    utterances = []
    for t, u in enumerate(receiver.utterances):
        source = donor.utterances[t] if t < len(donor.utterances) else None
        features = dict(u.features)
        if FEATURE_TERM_FREQUENCY in features:
            width = len(features[FEATURE_TERM_FREQUENCY])
            donor_tf = [] if source is None else list(source.features.get(FEATURE_TERM_FREQUENCY, []))[:width]
            features[FEATURE_TERM_FREQUENCY] = donor_tf + [0.0] * (width - len(donor_tf))
        if FEATURE_SENTIMENT_SCORE in features:
            value = None if source is None else source.features.get(FEATURE_SENTIMENT_SCORE)
            features[FEATURE_SENTIMENT_SCORE] = 0.0 if value is None else value
        utterances.append(replace(u, features=features))
    return replace(receiver, utterances=utterances)


def dami_misaligned_epoch(dialogues: Sequence[Dialogue], order: Sequence[int]) -> list[Dialogue]:
    """The epoch's dialogue list in ``order`` with TF/sentiment features taken from the
    rows the original's buggy shuffle leaves there (docs/design/dami.md D13)."""
    sources = dami_feature_sources(order)
    return [
        dialogues[p] if sources[i] == p else _donor_features(dialogues[p], dialogues[sources[i]])
        for i, p in enumerate(order)
    ]

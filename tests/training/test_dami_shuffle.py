"""docs/design/dami.md §3 "Data order" / D13: the original's per-epoch shuffle mis-pairs the
TF/sentiment rows."""

from __future__ import annotations

import random

import numpy as np
import pytest
from training_helpers import make_dialogues

from mhch.data.batching import collate
from mhch.training.dami_shuffle import dami_feature_sources, dami_misaligned_epoch
from mhch.training.trainer import epoch_order


def original_loader_rows(n: int, seed: int, epoch: int) -> tuple[list[int], np.ndarray]:
    """The original's code path (data_loader.py:177-180) on index-valued data: list fields
    hold row ids, the TF array row r holds r everywhere. Returns (list order, TF row ids)."""
    ids = list(range(n))
    tf = np.repeat(np.arange(n, dtype=np.float32)[:, None, None], 3, axis=1).repeat(4, axis=2)
    pack = list(zip(ids, tf, strict=True))
    random.seed(epoch + seed)
    random.shuffle(pack)
    ids[:], tf[:] = zip(*pack, strict=True)  # aliased slice assignment: rows may be read after overwrite
    assert np.all(tf == tf[:, :1, :1])  # every row is still one whole original row
    return ids, tf[:, 0, 0].astype(int)


@pytest.mark.parametrize(("n", "seed", "epoch"), [(7, 7, 1), (50, 7, 3), (128, 0, 2), (2800, 7, 1)])
def test_feature_sources_match_numpy_aliasing(n: int, seed: int, epoch: int) -> None:
    order = epoch_order(n, seed, epoch)
    list_order, tf_rows = original_loader_rows(n, seed, epoch)
    assert order == list_order  # random.Random(seed + epoch) is the originals' random.seed(epoch + 7)
    assert dami_feature_sources(order) == tf_rows.tolist()


def test_feature_sources_hand_example() -> None:
    # pi = [2, 0, 1]: row 0 copies original row 2; row 1 reads row 0, already overwritten with
    # row 2; row 2 reads row 1, which by then holds row 2 too.
    assert dami_feature_sources([2, 0, 1]) == [2, 2, 2]
    # pi = [1, 2, 0]: 1 >= 0 -> 1; 2 >= 1 -> 2; 0 < 2 -> f(0) = 1.
    assert dami_feature_sources([1, 2, 0]) == [1, 2, 1]
    assert dami_feature_sources([0, 1, 2]) == [0, 1, 2]


def test_about_half_of_the_rows_are_mispaired_at_original_size() -> None:
    order = epoch_order(2800, 7, 1)
    sources = dami_feature_sources(order)
    wrong = sum(s != p for s, p in zip(sources, order, strict=True)) / len(order)
    assert 0.4 < wrong < 0.6  # docs/design/dami.md: "about 50%"


def test_misaligned_epoch_takes_tf_and_sentiment_from_the_source_rows() -> None:
    dialogues = make_dialogues(40, seed=3, dami_features=True)
    order = epoch_order(len(dialogues), 7, 2)
    sources = dami_feature_sources(order)
    epoch = dami_misaligned_epoch(dialogues, order)
    assert [d.id for d in epoch] == [dialogues[p].id for p in order]
    for i, d in enumerate(epoch):
        own, donor = dialogues[order[i]], dialogues[sources[i]]
        for t, u in enumerate(d.utterances):
            # Everything but the two array fields follows the permutation.
            assert u.token_ids == own.utterances[t].token_ids
            assert u.label == own.utterances[t].label
            assert u.role == own.utterances[t].role
            n = len(u.token_ids)
            if t < len(donor.utterances):
                donor_tf = donor.utterances[t].features["tf"][:n]
                expected_tf = donor_tf + [0.0] * (n - len(donor_tf))
                expected_score = donor.utterances[t].features["sentiment_score"]
            else:  # the donor's [30, 50] row is padding there
                expected_tf, expected_score = [0.0] * n, 0.0
            assert u.features["tf"] == expected_tf
            assert u.features["sentiment_score"] == expected_score
    # The input dialogues are left untouched.
    assert dialogues == make_dialogues(40, seed=3, dami_features=True)


def test_misaligned_batch_equals_the_original_padded_arrays() -> None:
    """Collate the misaligned epoch and compare with the original's [N, 30, 50] TF array
    after its aliased shuffle, cut to each utterance's length."""
    dialogues = make_dialogues(25, seed=5, dami_features=True)
    n = len(dialogues)
    tf = np.zeros((n, 30, 50), dtype=np.float32)
    senti = np.zeros((n, 30), dtype=np.float64)
    for d_i, d in enumerate(dialogues):
        for t, u in enumerate(d.utterances):
            tf[d_i, t, : len(u.token_ids)] = u.features["tf"]
            senti[d_i, t] = u.features["sentiment_score"]
    ids = list(range(n))
    pack = list(zip(ids, tf, senti, strict=True))
    random.seed(1 + 7)
    random.shuffle(pack)
    ids[:], tf[:], senti[:] = zip(*pack, strict=True)

    order = epoch_order(n, 7, 1)
    assert order == ids
    batch = collate(dami_misaligned_epoch(dialogues, order))
    row = 0
    for i, d in enumerate(dialogues[p] for p in order):
        for t, u in enumerate(d.utterances):
            width = len(u.token_ids)
            np.testing.assert_array_equal(batch.term_frequency[row, :width].numpy(), tf[i, t, :width])
            assert batch.sentiment_score[i, t].item() == pytest.approx(senti[i, t], rel=1e-6)
            row += 1

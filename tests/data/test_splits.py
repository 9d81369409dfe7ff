from __future__ import annotations

import random
from collections import Counter

import numpy as np
import pytest

from mhch.data.registry import LoadedDataset
from mhch.data.schema import Dialogue, Handoff, Role, Utterance
from mhch.data.splits import FOLD_SEED, content_key, make_split


def _ids(dialogues: list[Dialogue]) -> list[str]:
    return [d.id for d in dialogues]


def test_clothing_folds_are_disjoint_covering_and_balanced(clothing) -> None:
    all_ids = set(_ids(clothing.all_dialogues()))
    assert len(all_ids) == 700
    test_folds = []
    for fold in range(5):
        split = make_split(clothing, fold=fold)
        train, val, test = (set(_ids(p)) for p in (split.train, split.validation, split.test))
        assert (len(train), len(val), len(test)) == (498, 62, 140)
        assert not (train & val or train & test or val & test)
        assert train | val | test == all_ids
        assert (split.protocol, split.fold, split.n_folds) == ("public-subset", fold, 5)
        assert str(FOLD_SEED) in split.description
        test_folds.append(test)
    assert Counter(i for fold in test_folds for i in fold) == Counter(all_ids)  # each id tested exactly once


def test_splits_ignore_the_global_seed(clothing) -> None:
    random.seed(1)
    np.random.seed(1)
    first = make_split(clothing, fold=2)
    random.seed(99)
    np.random.seed(99)
    second = make_split(clothing, fold=2)
    for part in ("train", "validation", "test"):
        assert _ids(getattr(first, part)) == _ids(getattr(second, part))
    # file order is kept within a part
    assert _ids(first.test) == sorted(_ids(first.test), key=_ids(clothing.all_dialogues()).index)


def test_clothing_duplicate_pairs_stay_together(clothing) -> None:
    """docs/data.md §4.1: eval #76 = #263 and test #127 = #252 (same word ids, different labels)."""
    pairs = [("eval_76", "eval_263"), ("test_127", "test_252")]
    by_id = {d.id: d for d in clothing.all_dialogues()}
    for a, b in pairs:
        assert content_key(by_id[a]) == content_key(by_id[b])
    keys = Counter(content_key(d) for d in clothing.all_dialogues())
    assert sorted(keys.values(), reverse=True)[:3] == [2, 2, 1]
    for fold in range(5):
        split = make_split(clothing, fold=fold)
        side = {i: name for name in ("train", "validation", "test") for i in _ids(getattr(split, name))}
        for a, b in pairs:
            assert side[a] == side[b]


def _toy(n_unique: int, copies: int) -> LoadedDataset:
    dialogues = [
        Dialogue(f"d{k}_{c}", [Utterance(Role.CUSTOMER, token_ids=[k + 2], label=Handoff(c % 2))])
        for k in range(n_unique)
        for c in range(copies)
    ]
    return LoadedDataset("toy", "synth", {"all": dialogues}, None, 64, "x", [], True)


def test_groups_of_copies_are_never_split() -> None:
    dataset = _toy(n_unique=30, copies=3)
    for fold in range(3):
        split = make_split(dataset, fold=fold, n_folds=3)
        side = {i: name for name in ("train", "validation", "test") for i in _ids(getattr(split, name))}
        for k in range(30):
            assert len({side[f"d{k}_{c}"] for c in range(3)}) == 1
        assert len(split.test) == 30 and len(split.validation) in (6, 9)


def test_original_protocol_uses_the_published_parts(ssa_makeup) -> None:
    split = make_split(ssa_makeup, fold=3)
    assert split.protocol == "original" and (split.fold, split.n_folds) == (0, 1)
    assert (len(split.train), len(split.validation), len(split.test)) == (2832, 354, 354)
    assert split.validation[0].id == "dev_0"


def test_bad_fold_arguments(clothing) -> None:
    with pytest.raises(ValueError, match=r"fold must be in 0\.\.4, got 5"):
        make_split(clothing, fold=5)
    with pytest.raises(ValueError, match="n_folds must be at least 2"):
        make_split(clothing, fold=0, n_folds=1)

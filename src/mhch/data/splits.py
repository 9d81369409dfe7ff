"""Train / validation / test splits.

"original": a dataset that ships its train part is used as published (train, eval, test).
"public-subset": the public copies of Clothing and Makeup2 hold only eval + test, so
those (or any file without parts) are pooled and cut into ``n_folds`` folds. Folds depend
on a fixed seed, never on the training seed, so every run of every model sees the same
folds; identical dialogues are kept together so none is both trained and tested on.
"""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass
from typing import Literal

from mhch.data.registry import DATASETS, LoadedDataset
from mhch.data.schema import Dialogue

FOLD_SEED = 20221207
VALIDATION_SEED = FOLD_SEED + 1
VALIDATION_FRACTION = 1 / 9  # of the non-test folds: with 5 folds, 71/9/20 of the pool
POOL_ORDER = ("train", "eval", "test", "all")

Protocol = Literal["original", "public-subset"]


@dataclass
class Split:
    train: list[Dialogue]
    validation: list[Dialogue]
    test: list[Dialogue]
    protocol: Protocol
    fold: int
    n_folds: int
    description: str


def content_key(dialogue: Dialogue) -> str:
    """Hash of what a model sees of the dialogue (roles and tokens or text), not its labels."""
    digest = hashlib.sha256()
    for u in dialogue.utterances:
        content = u.token_ids if u.token_ids is not None else u.text
        digest.update(f"{u.role.value}|{content!r}\n".encode())
    return digest.hexdigest()


def _groups(indices: list[int], keys: list[str]) -> list[list[int]]:
    """Indices grouped by content key, groups in order of first appearance."""
    by_key: dict[str, list[int]] = {}
    for i in indices:
        by_key.setdefault(keys[i], []).append(i)
    return list(by_key.values())


def assign_folds(dialogues: list[Dialogue], n_folds: int) -> list[int]:
    """Fold number of each dialogue: shuffled content groups dealt to the smallest fold."""
    keys = [content_key(d) for d in dialogues]
    groups = _groups(list(range(len(dialogues))), keys)
    random.Random(FOLD_SEED).shuffle(groups)
    sizes = [0] * n_folds
    fold_of = [0] * len(dialogues)
    for group in groups:
        fold = min(range(n_folds), key=lambda k: (sizes[k], k))
        sizes[fold] += len(group)
        for i in group:
            fold_of[i] = fold
    return fold_of


def _validation_indices(pool: list[int], keys: list[str], fold: int) -> set[int]:
    groups = _groups(pool, keys)
    random.Random(VALIDATION_SEED + fold).shuffle(groups)
    target = round(len(pool) * VALIDATION_FRACTION)
    if target == 0 and len(groups) > 1:
        target = 1  # tiny files: model selection still needs one validation dialogue
    chosen: set[int] = set()
    for group in groups:
        if len(chosen) >= target:
            break
        if len(chosen) + len(group) <= target:
            chosen.update(group)
    return chosen


def make_split(dataset: LoadedDataset, fold: int = 0, n_folds: int = 5) -> Split:
    """The split for ``fold``; with the original protocol ``fold``/``n_folds`` are ignored."""
    parts = dataset.parts
    if "train" in parts:
        missing = [p for p in ("eval", "test") if p not in parts]
        if missing:
            spec = DATASETS.get(dataset.name)
            extends = spec.extends if spec is not None else None
            hint = (
                f" (it extends {extends!r}: add it to a run on that one with extra_train)" if extends else ""
            )
            raise ValueError(
                f"dataset {dataset.name!r} has a train part but no {' or '.join(missing)} part{hint}"
            )
        return Split(
            train=list(parts["train"]),
            validation=list(parts["eval"]),
            test=list(parts["test"]),
            protocol="original",
            fold=0,
            n_folds=1,
            description=f"{dataset.name}: original train/eval/test parts",
        )
    if n_folds < 2:
        raise ValueError(f"n_folds must be at least 2, got {n_folds}")
    if not 0 <= fold < n_folds:
        raise ValueError(f"fold must be in 0..{n_folds - 1}, got {fold}")
    unknown = [p for p in parts if p not in POOL_ORDER]
    if unknown:
        raise ValueError(f"dataset {dataset.name!r} has unexpected parts {unknown}")
    pooled = [d for p in POOL_ORDER if p in parts for d in parts[p]]
    if len(pooled) < n_folds:
        raise ValueError(f"dataset {dataset.name!r} has {len(pooled)} dialogues, fewer than {n_folds} folds")
    fold_of = assign_folds(pooled, n_folds)
    keys = [content_key(d) for d in pooled]
    rest = [i for i in range(len(pooled)) if fold_of[i] != fold]
    validation = _validation_indices(rest, keys, fold)
    pooled_names = "+".join(p for p in POOL_ORDER if p in parts)
    return Split(
        train=[pooled[i] for i in rest if i not in validation],
        validation=[pooled[i] for i in rest if i in validation],
        test=[pooled[i] for i in range(len(pooled)) if fold_of[i] == fold],
        protocol="public-subset",
        fold=fold,
        n_folds=n_folds,
        description=(
            f"{dataset.name}: {pooled_names} pooled ({len(pooled)} dialogues), fold {fold} of {n_folds} "
            f"as test (fold seed {FOLD_SEED}), 1/9 of the rest as validation"
        ),
    )

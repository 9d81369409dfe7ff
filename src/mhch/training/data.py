"""From a RunConfig to the dialogues of one split and the DataInfo a model is built from.

Raw-text dialogues (no token ids) are tokenised here by ``mhch.text`` with a vocabulary
built on the training part only; the vocabulary is returned so the run can save it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from mhch.data.schema import FEATURE_POS, FEATURE_SENTIMENT_SCORE, FEATURE_TERM_FREQUENCY, Dialogue
from mhch.models.registry import DataInfo
from mhch.training.config import RunConfig

DEFAULT_POS_VOCAB = 52  # DAMI's one-hot width (jieba tag set of clothing's pos2id)


@dataclass
class PreparedData:
    dataset_name: str
    dataset_format: str
    split: Any  # mhch.data.splits.Split (train / validation / test lists, protocol, fold, description)
    data_info: DataInfo
    fingerprint: str
    vocab: Any | None  # mhch.text Vocabulary for raw-text data, else None
    extra: Any | None = None  # mhch.training.extra_train.ExtraTrain: dialogues added to training
    # sha256 of the dialogues read from a .json/.jsonl file (LoadedDataset.details), else None: the
    # same data re-saved (line endings, BOM, name) still matches where the fingerprint does not
    content_digest: str | None = None

    @property
    def training_dialogues(self) -> list[Dialogue]:
        """What the trainer's epochs train on: the split's train part, then any extra dialogues
        that join the epochs (ExtraTrain.in_epochs)."""
        extra = self.extra.dialogues if self.extra is not None and self.extra.in_epochs else []
        return [*self.split.train, *extra]

    @property
    def pretraining_dialogues(self) -> list[Dialogue]:
        """What a masked-LM phase reads (mhch.training.pretraining): the split's train part,
        then every extra dialogue; never validation or test."""
        return [*self.split.train, *(self.extra.dialogues if self.extra is not None else [])]

    @property
    def protocol(self) -> str:
        return str(self.split.protocol)

    @property
    def description(self) -> str:
        return str(self.split.description)


def _all_dialogues(split: Any) -> list[Dialogue]:
    return [*split.train, *split.validation, *split.test]


def needs_text_preparation(dialogues: list[Dialogue]) -> bool:
    return any(u.token_ids is None for d in dialogues for u in d.utterances)


def _every_utterance_has(dialogues: list[Dialogue], feature: str) -> bool:
    utterances = [u for d in dialogues for u in d.utterances]
    return bool(utterances) and all(feature in u.features for u in utterances)


def build_data_info(dialogues: list[Dialogue], vocab_size: int, embeddings: np.ndarray | None) -> DataInfo:
    """DataInfo from what the dialogues actually carry; a feature counts only when every
    utterance has it, because a batch without it could not be collated with it."""
    max_token = max((max(u.token_ids) for d in dialogues for u in d.utterances if u.token_ids), default=0)
    has_pos = _every_utterance_has(dialogues, FEATURE_POS)
    max_pos = 0
    if has_pos:
        max_pos = max(
            (max(u.features[FEATURE_POS], default=0) for d in dialogues for u in d.utterances), default=0
        )
    return DataInfo(
        vocab_size=max(int(vocab_size), int(max_token) + 1, 2),
        embeddings=embeddings,
        pos_vocab_size=max(DEFAULT_POS_VOCAB, int(max_pos) + 1),
        has_term_frequency=_every_utterance_has(dialogues, FEATURE_TERM_FREQUENCY),
        has_pos=has_pos,
        has_sentiment_score=_every_utterance_has(dialogues, FEATURE_SENTIMENT_SCORE),
        has_satisfaction=any(d.satisfaction is not None for d in dialogues),
        has_sentiment_labels=any(u.sentiment is not None for d in dialogues for u in d.utterances),
    )


def data_info_to_dict(info: DataInfo) -> dict[str, Any]:
    """JSON form for meta.json: the embedding matrix is reduced to its shape, enough to
    rebuild the model before loading trained weights over it."""
    return {
        "vocab_size": info.vocab_size,
        "embeddings_shape": None if info.embeddings is None else list(info.embeddings.shape),
        "pos_vocab_size": info.pos_vocab_size,
        "has_term_frequency": info.has_term_frequency,
        "has_pos": info.has_pos,
        "has_sentiment_score": info.has_sentiment_score,
        "has_satisfaction": info.has_satisfaction,
        "has_sentiment_labels": info.has_sentiment_labels,
    }


def data_info_from_dict(raw: dict[str, Any]) -> DataInfo:
    shape = raw.get("embeddings_shape")
    return DataInfo(
        vocab_size=int(raw["vocab_size"]),
        embeddings=None if shape is None else np.zeros(tuple(shape), dtype=np.float32),
        pos_vocab_size=int(raw.get("pos_vocab_size", DEFAULT_POS_VOCAB)),
        has_term_frequency=bool(raw.get("has_term_frequency", False)),
        has_pos=bool(raw.get("has_pos", False)),
        has_sentiment_score=bool(raw.get("has_sentiment_score", False)),
        has_satisfaction=bool(raw.get("has_satisfaction", False)),
        has_sentiment_labels=bool(raw.get("has_sentiment_labels", False)),
    )


def _vocab_length(vocab: Any) -> int:
    try:
        return len(vocab)
    except TypeError:
        return int(getattr(vocab, "size", 0))


def prepare_data(config: RunConfig) -> PreparedData:
    """Load the dataset, split it (fold, n_folds), tokenise raw text if needed, and add the
    ``extra_train`` dialogues to the training part."""
    from mhch.training.extra_train import load_extra_train

    prepared = prepare_split(config.data, config.data_dir, config.fold, config.n_folds, config.text)
    extra = load_extra_train(config, prepared.dataset_name, prepared.split)
    if extra is None:
        return prepared
    # The vocabulary grows by the extra data's fresh ids.
    vocab_size = max(prepared.data_info.vocab_size, extra.vocab_size)
    embeddings = prepared.data_info.embeddings
    if embeddings is not None and embeddings.shape[0] < vocab_size:
        raise ValueError(
            f"extra_train {extra.name!r} needs {vocab_size} embedding rows but {prepared.dataset_name!r} "
            f"has pretrained vectors for {embeddings.shape[0]}; give vectors that cover it"
        )
    info = build_data_info(_all_dialogues(prepared.split) + list(extra.dialogues), vocab_size, embeddings)
    return replace(prepared, data_info=info, extra=extra)


def split_key(config: RunConfig) -> tuple[object, ...]:
    """What :func:`prepare_data` reads from a config: equal keys give equal prepared data."""
    text = tuple(sorted((config.text or {}).items()))
    return (config.data, config.data_dir, config.fold, config.n_folds, repr(text), config.extra_train,
            config.extra_train_labels)  # fmt: skip


class PreparedCache:
    """:func:`prepare_data` once per distinct split (:func:`split_key`): planning a grid reads
    each dataset and fold once, however many models and settings run on it."""

    def __init__(self) -> None:
        self._prepared: dict[tuple[object, ...], PreparedData] = {}

    def get(self, config: RunConfig) -> PreparedData:
        key = split_key(config)
        if key not in self._prepared:
            self._prepared[key] = prepare_data(config)
        return self._prepared[key]


def prepare_split(
    data: str, data_dir: str | None, fold: int, n_folds: int, text: dict[str, Any] | None = None
) -> PreparedData:
    """:func:`prepare_data` from its parts: what a run's data is, without the rest of a run
    (``mhch embeddings train`` reads the same split and token ids as a run)."""
    from mhch.data.registry import load_dataset
    from mhch.data.splits import make_split

    dataset = load_dataset(data, data_dir=data_dir)
    split = make_split(dataset, fold=fold, n_folds=n_folds)
    for part in ("train", "validation", "test"):
        if not getattr(split, part):
            raise ValueError(f"dataset {dataset.name!r}: the {part} part of the split is empty")

    vocab = None
    vocab_size = int(dataset.vocab_size)
    if needs_text_preparation(_all_dialogues(split)):
        from mhch.text.prepare import prepare_text_split  # only raw-text runs need jieba & co.

        split, vocab = prepare_text_split(split, dict(text or {}))
        vocab_size = max(vocab_size, _vocab_length(vocab))
    elif text:
        raise ValueError(
            f"text options {json.dumps(dict(text), sort_keys=True)} prepare raw text, and dataset "
            f"{dataset.name!r} has token ids: they would change nothing; leave them out"
        )

    if not any(u.label is not None for d in split.train for u in d.utterances):
        raise ValueError(
            f"dataset {dataset.name!r} has no handoff labels in its training part; "
            "mhch train needs transferable/normal labels"
        )
    info = build_data_info(_all_dialogues(split), vocab_size, dataset.embeddings)
    return PreparedData(
        dataset_name=dataset.name,
        dataset_format=dataset.format,
        split=split,
        data_info=info,
        fingerprint=dataset.fingerprint,
        vocab=vocab,
        content_digest=dataset.content_digest,
    )


def matches_trained_data(
    fingerprint: str, content_digest: str | None, trained_fingerprint: str | None, trained_digest: str | None
) -> bool:
    """Whether data read now is what a run trained on: the same fingerprint, or (a dialogue file
    saved again with other line endings, a BOM or another name) the same dialogues read."""
    if trained_fingerprint is None or fingerprint == trained_fingerprint:
        return True
    return content_digest is not None and content_digest == trained_digest


SPLIT_PARTS = ("train", "validation", "test")


def _same_file(a: str, b: str) -> bool:
    """Whether two --data values name one dialogue file (./logs.jsonl and logs.jsonl)."""
    pa, pb = Path(a).expanduser(), Path(b).expanduser()
    return pa.is_file() and pb.is_file() and pa.resolve() == pb.resolve()


def split_part_of_run(
    run: Any,
    part: str = "test",
    data: str | None = None,
    data_dir: str | None = None,
    *,
    same_data: bool = False,
    relocate_option: str | None = None,
) -> list[Dialogue]:
    """:func:`split_part_for_run` for a loaded run (``mhch.training.rundir.LoadedRun``), checked
    against the data its meta.json records (fingerprint and content digest)."""
    return split_part_for_run(
        run.config,
        run.vocab,
        part,
        data,
        data_dir,
        trained_fingerprint=run.meta.get("data_fingerprint"),
        trained_digest=run.meta.get("data_content_digest"),
        same_data=same_data,
        relocate_option=relocate_option,
    )


def _is_relative_file(name: str) -> bool:
    path = Path(name)
    return path.suffix in (".json", ".jsonl") and not path.expanduser().is_absolute()


def _dialogue_key(dialogue: Dialogue) -> tuple[Any, ...]:
    """What makes two dialogues the same for a leak check: their turns' roles and words."""
    return tuple(
        (u.role.value, u.text if u.text is not None else tuple(u.token_ids or ()))
        for u in dialogue.utterances
    )


def _refuse_trained_on(
    dialogues: list[Dialogue],
    config: RunConfig,
    data: str,
    part: str,
    data_dir: str | None,
    trained_fingerprint: str,
    trained_digest: str | None,
) -> None:
    """Refuse other data whose ``part`` holds dialogues the run trained on or selected its epoch
    on (an edited copy of its own file, mostly), so its metrics would not be held-out ones. Checked
    where the run's own data is still there as it trained on it; else there is nothing to check
    against."""
    from mhch.data.readers import DatasetError
    from mhch.data.registry import load_dataset
    from mhch.data.splits import make_split

    try:
        own = load_dataset(config.data, data_dir=data_dir if data_dir is not None else config.data_dir)
    except (DatasetError, OSError):
        return
    if not matches_trained_data(own.fingerprint, own.content_digest, trained_fingerprint, trained_digest):
        return
    own_split = make_split(own, fold=config.fold, n_folds=config.n_folds)
    seen = {_dialogue_key(d) for d in (*own_split.train, *own_split.validation)}
    leaked = [d for d in dialogues if _dialogue_key(d) in seen]
    if leaked:
        raise ValueError(
            f"{data}: {len(leaked)} of the {len(dialogues)} dialogues of its {part} part (the first "
            f"{leaked[0].id!r}) are dialogues the run trained on or selected its epoch on (the train and "
            f"validation parts of {config.data}), so its metrics would not be held out; if this is the run's "
            "file edited, retrain on it, and evaluate on dialogues the run has not seen"
        )


def split_part_for_run(
    config: RunConfig,
    vocab: Any | None,
    part: str = "test",
    data: str | None = None,
    data_dir: str | None = None,
    *,
    trained_fingerprint: str | None = None,
    trained_digest: str | None = None,
    same_data: bool = False,
    relocate_option: str | None = None,
) -> list[Dialogue]:
    """One part of the split a run was trained with (or of the same split protocol on
    another dataset ``data``), tokenised with the run's saved vocabulary where needed.

    With ``trained_fingerprint`` (the run's meta.json ``data_fingerprint``), the run's own data
    must still be what it trained on: a changed file splits differently, so its "test" part
    could hold dialogues the run trained on. ``same_data`` says ``data`` is the run's own file
    at another path (checked like it); ``trained_digest`` (meta.json ``data_content_digest``)
    accepts a dialogue file saved again with the same dialogues. ``relocate_option`` names the
    caller's option that gives the run's own file at another path, if it has one."""
    from mhch.data.registry import MissingDataError, load_dataset
    from mhch.data.splits import make_split

    if part not in SPLIT_PARTS:
        raise ValueError(f"unknown split part {part!r}; choose one of {', '.join(SPLIT_PARTS)}")
    try:
        dataset = load_dataset(
            data or config.data, data_dir=data_dir if data_dir is not None else config.data_dir
        )
    except MissingDataError as err:
        if data is None and _is_relative_file(config.data):
            elsewhere = f", or give {relocate_option} with its path now" if relocate_option else ""
            raise MissingDataError(
                f"{err} (the run's config.json names it relative to the directory it trained in: run "
                f"from there{elsewhere})"
            ) from None
        raise
    own_data = same_data or data is None or data == config.data or _same_file(data, config.data)
    if own_data and not matches_trained_data(
        dataset.fingerprint, dataset.content_digest, trained_fingerprint, trained_digest
    ):
        was = (trained_fingerprint or "")[:12]
        raise ValueError(
            f"{data or config.data}: the data changed since the run trained on it (fingerprint "
            f"{was} -> {dataset.fingerprint[:12]}), so its {part} part is no longer "
            "the one held out from training; retrain on the new file, or point --data at the original"
        )
    split = make_split(dataset, fold=config.fold, n_folds=config.n_folds)
    dialogues = list(getattr(split, part))
    if not dialogues:
        raise ValueError(f"dataset {dataset.name!r}: the {part} part of the split is empty")
    if not own_data and part != "train" and trained_fingerprint is not None:
        _refuse_trained_on(dialogues, config, data or "", part, data_dir, trained_fingerprint, trained_digest)
    if needs_text_preparation(dialogues):
        if vocab is None:
            raise ValueError(
                f"dataset {dataset.name!r} holds raw text but the run has no vocabulary (vocab.json); "
                "it was trained on tokenised data"
            )
        from mhch.text.prepare import apply_text

        dialogues = apply_text(dialogues, vocab, dict(config.text) or None)
    return dialogues

"""Extra training dialogues without handoff labels (RunConfig.extra_train), for semi-supervised runs.

A dataset that declares ``extends`` (``ssa-makeup-train`` extends ``makeup2``) is in that dataset's
word-id space; its dialogues are added to the training part of a run on it, never to validation or
test. They carry sentiment and satisfaction, which train a user network (RSSN's, CEM's); their
handoff labels are absent (IGNORE in a batch), so the handoff loss skips them, unless the run asks
for silver labels (``extra_train_labels="silver"``, :mod:`mhch.data.silver`). Their utterances also
join the masked-LM corpus of a model the trainer pretrains (``ModelSpec.masked_lm``,
:mod:`mhch.training.pretraining`); for such a model without a user network, unlabelled extra
dialogues train nothing in the fine-tuning epochs, so they join the MLM phase only.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from mhch.catalog import get_spec as get_model_spec
from mhch.catalog import model_names
from mhch.data.registry import DATASETS, load_dataset
from mhch.data.schema import Dialogue
from mhch.data.silver import with_silver_labels
from mhch.data.splits import Split, content_key
from mhch.training.config import RunConfig


@dataclass
class ExtraTrain:
    name: str
    dialogues: list[Dialogue]
    fingerprint: str
    vocab_size: int
    labels: str | None  # None: no handoff labels; "silver": the sentiment rule's
    # sha256 of the derived dialogues: the fingerprint covers the inputs and the derivation's
    # version, this the output, so a resume also refuses a derivation changed without a bump
    content_digest: str | None = None
    # Whether the dialogues join the fine-tuning epochs (PreparedData.training_dialogues): not for
    # a masked-LM model without a user network and without silver labels (MLM corpus only).
    in_epochs: bool = True

    def to_meta(self) -> dict[str, Any]:
        return {
            "data": self.name,
            "fingerprint": self.fingerprint,
            "dialogues": len(self.dialogues),
            "utterances": sum(len(d) for d in self.dialogues),
            "vocab_size": self.vocab_size,
            "handoff_labels": self.labels or "none",
            "content_digest": self.content_digest,
        }


def _unlabelled(dialogues: list[Dialogue]) -> list[Dialogue]:
    return [replace(d, utterances=[replace(u, label=None) for u in d.utterances]) for d in dialogues]


def _learns_without_labels(model: str) -> bool:
    spec = get_model_spec(model)
    return spec.user_network or spec.masked_lm


def check_extra_train_model(model: str, labels: str | None = None) -> None:
    """Extra dialogues without handoff labels train a user network or a masked-LM pretraining
    only: refuse a model with neither, unless ``labels`` gives them handoff labels (silver), which
    every model trains on."""
    if labels is None and not _learns_without_labels(model):
        usable = ", ".join(n for n in model_names() if _learns_without_labels(n))
        raise ValueError(
            f"extra_train: model {model!r} has no user network (sentiment/satisfaction heads) and no "
            "masked-LM pretraining, so dialogues without handoff labels would train nothing in it; "
            f"models that use them: {usable} (or give them silver handoff labels: "
            "extra_train_labels='silver', which every model trains on)"
        )


def check_extension_name(option: str, name: str, dataset: str) -> None:
    """Refuse ``name`` (the run config's ``option`` names it) unless it is a registry dataset that
    extends ``dataset`` (is in its word ids). Reads no file, so a grid checks it before it runs."""
    spec = DATASETS.get(name)
    if spec is None or spec.extends is None:
        usable = ", ".join(s.name for s in DATASETS.values() if s.extends is not None)
        raise ValueError(f"{option} {name!r} is not a dataset that extends another (usable: {usable})")
    if spec.extends != dataset:
        raise ValueError(
            f"{option} {name!r} is in the word ids of {spec.extends!r}, not of {dataset!r}; "
            f"it can only extend runs on {spec.extends!r}"
        )


def check_extra_data(config: RunConfig, dataset: str) -> None:
    """The extra-data options of ``config`` for a run on ``dataset``, checked without reading a file:
    ``extra_train`` and ``word2vec_extra_text`` name datasets that extend it, and extra training
    dialogues go to a model that learns from them."""
    if config.extra_train is not None:
        check_extension_name("extra_train", config.extra_train, dataset)
        check_extra_train_model(config.model, config.extra_train_labels)
    if config.word2vec_extra_text is not None:
        check_extension_name("word2vec_extra_text", config.word2vec_extra_text, dataset)


def load_extension(option: str, name: str, dataset: str, split: Split, data_dir: str | None) -> Any:
    """The dataset ``name`` (the run config's ``option`` names it), which must extend ``dataset``
    (be in its word ids), checked for dialogues equal to one of the split's validation or test
    ones; the loaded dataset (its ``all_dialogues()``, ``fingerprint`` and ``vocab_size``)."""
    check_extension_name(option, name, dataset)
    extension = load_dataset(name, data_dir=data_dir)
    # The derivation drops eval/test duplicates; this guards every fold's validation and test.
    held_out = {content_key(d) for d in (*split.validation, *split.test)}
    leaked = [d.id for d in extension.all_dialogues() if content_key(d) in held_out]
    if leaked:
        raise ValueError(
            f"{option} {name!r}: {len(leaked)} dialogue(s) equal a validation or test dialogue of "
            f"{dataset!r} (first: {leaked[0]}); refusing to train on them"
        )
    return extension


def load_extra_train(config: RunConfig, dataset: str, split: Split) -> ExtraTrain | None:
    """The extra training dialogues of ``config`` for a run on the dataset named ``dataset``, or None."""
    name = config.extra_train
    if name is None:
        return None
    check_extension_name("extra_train", name, dataset)  # the dataset's mistake before the model's
    check_extra_train_model(config.model, config.extra_train_labels)
    extra = load_extension("extra_train", name, dataset, split, config.data_dir)
    dialogues = extra.all_dialogues()
    labelled = (
        with_silver_labels(dialogues) if config.extra_train_labels == "silver" else _unlabelled(dialogues)
    )
    in_epochs = get_model_spec(config.model).user_network or config.extra_train_labels is not None
    digest = extra.details.get("content_digest") or None
    return ExtraTrain(
        name,
        labelled,
        extra.fingerprint,
        int(extra.vocab_size),
        config.extra_train_labels,
        in_epochs=in_epochs,
        content_digest=digest,
    )

"""The masked-language-model (MLM) phase of a run whose model is a
:class:`~mhch.models.base.MaskedLMModel` (``bert``, ``bert-lstm``): before the first epoch, the
trainer pretrains the model on unlabelled utterances, then fine-tunes it on handoff labels.

The corpus is every non-empty utterance of the run's training part, plus those of its
``extra_train`` dialogues (``ssa-makeup-train`` for Makeup2), each cut at the model's token
limit as a batch would cut it. Validation and test utterances never enter it. The phase is seeded
by the run seed alone (utterance order per pass, masks), so the same run repeats bit for bit; its
settings come from the model's config (``masked_lm_settings``). meta.json's ``pretraining`` says
what it ran on; epochs.jsonl holds one line per MLM pass (``"phase": "mlm"``) before the
fine-tuning epochs. A run that resumes from a checkpoint does not pretrain again: the checkpoint's
weights already hold the pretrained encoder.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from mhch.data.schema import Dialogue
from mhch.models.base import MaskedLMModel, MHCHModel, is_masked_lm

PHASE = "mlm"


def mlm_corpus(dialogues: Sequence[Dialogue], max_tokens: int | None) -> list[list[int]]:
    """The token ids of every non-empty utterance, in dialogue order, cut at ``max_tokens``."""
    out = []
    for d in dialogues:
        for u in d.utterances:
            ids = list(u.token_ids or [])[:max_tokens]
            if ids:
                out.append(ids)
    return out


def _part_record(dialogues: Sequence[Dialogue], max_tokens: int | None) -> dict[str, int]:
    sequences = mlm_corpus(dialogues, max_tokens)
    return {
        "dialogues": len(dialogues),
        "utterances": len(sequences),
        "tokens": sum(len(s) for s in sequences),
    }


def pretraining_meta(
    model: MHCHModel,
    train: Sequence[Dialogue],
    extra: Any | None,
    extra_in_epochs: bool,
) -> dict[str, Any] | None:
    """meta.json's record of the MLM phase (None for a model without one): its settings and
    the corpus, by part. ``extra`` is the run's ExtraTrain or None; ``extra_in_epochs`` says
    whether its dialogues also join the fine-tuning epochs (they do only where they carry
    something to train there: silver handoff labels, or a user network)."""
    limit = model.truncation.max_tokens  # read before the TypeGuard narrows model to the protocol
    if not is_masked_lm(model):
        return None
    settings = model.masked_lm_settings()
    corpus: dict[str, Any] = {"train": _part_record(train, limit), "extra_train": None}
    if extra is not None:
        corpus["extra_train"] = {
            "data": extra.name,
            **_part_record(extra.dialogues, limit),
            "in_fine_tuning_epochs": extra_in_epochs,
        }
    return {
        "phase": PHASE,
        "epochs": settings.epochs,
        "batch_size": settings.batch_size,
        "lr": settings.lr,
        "weight_decay": settings.weight_decay,
        "max_steps_per_epoch": settings.max_steps_per_epoch,
        "max_tokens": limit,
        "corpus": corpus,  # validation and test never: the training part and extra_train only
    }


def pad_rows(rows: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
    width = max(len(r) for r in rows)
    ids = torch.zeros(len(rows), width, dtype=torch.long)
    for i, r in enumerate(rows):
        ids[i, : len(r)] = torch.tensor(r, dtype=torch.long)
    return ids, torch.tensor([len(r) for r in rows], dtype=torch.long)


def pass_order(n: int, seed: int, epoch: int) -> list[int]:
    """The utterance order of MLM pass ``epoch`` (1-based), a stream of its own (not the
    fine-tuning epochs' ``random.Random(seed + epoch)``)."""
    order = list(range(n))
    random.Random(f"mlm:{seed}:{epoch}").shuffle(order)
    return order


def pretrain_masked_lm(
    model: MaskedLMModel,
    sequences: Sequence[Sequence[int]],
    seed: int,
    device: torch.device,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the model's MLM phase on ``sequences`` (token-id lists, each non-empty) with its own
    Adam; returns one record per pass (and hands each to ``on_epoch`` as it ends). Masks come
    from a generator seeded with ``seed``; dropout draws from torch's global generator, which
    the trainer has seeded."""
    settings = model.masked_lm_settings()
    if settings.epochs == 0:
        return []
    if not sequences:
        raise ValueError("the MLM corpus is empty: the training part has no non-empty utterance")
    assert isinstance(model, torch.nn.Module)
    optimizer = torch.optim.Adam(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    generator = torch.Generator().manual_seed(seed)
    records = []
    model.train()
    for epoch in range(1, settings.epochs + 1):
        started = time.perf_counter()
        order = pass_order(len(sequences), seed, epoch)
        steps, total, utterances = 0, 0.0, 0
        for start in range(0, len(order), settings.batch_size):
            if settings.max_steps_per_epoch is not None and steps >= settings.max_steps_per_epoch:
                break
            rows = [list(sequences[i]) for i in order[start : start + settings.batch_size]]
            ids, lengths = pad_rows(rows)
            loss = model.masked_lm_loss(ids.to(device), lengths.to(device), generator)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"MLM loss became {float(loss)} at pass {epoch}, step {steps + 1}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            steps += 1
            utterances += len(rows)
            total += float(loss.detach())
        record = {
            "phase": PHASE,
            "mlm_epoch": epoch,
            "mlm_loss": total / steps,
            "steps": steps,
            "utterances": utterances,
            "seconds": round(time.perf_counter() - started, 3),
        }
        records.append(record)
        if on_epoch is not None:
            on_epoch(record)
    optimizer.zero_grad(set_to_none=True)
    return records

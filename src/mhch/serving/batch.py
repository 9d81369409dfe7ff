"""Offline handoff decisions: whole dialogues in batches (any model, causal or not), and
``mhch predict``'s file of one JSON line per utterance.

For a causal model these decisions equal the streamed ones utterance by utterance.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mhch.atomic import atomic_path
from mhch.data.batching import Truncation, iterate_batches
from mhch.data.schema import Dialogue
from mhch.models.base import MHCHModel
from mhch.serving.decisions import UtteranceDecision, decisions_from_output

if TYPE_CHECKING:
    from mhch.training.rundir import LoadedRun


def predict_dialogues(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    truncation: Truncation,
    threshold: float,
    batch_size: int = 32,
) -> list[list[UtteranceDecision]]:
    """Batch decisions per dialogue, for the utterances the model sees (a dialogue longer
    than ``truncation.max_utterances`` is scored on its first utterances only)."""
    out: list[list[UtteranceDecision]] = []
    if not dialogues:
        return out
    model.eval()
    with torch.no_grad():
        start = 0
        for batch in iterate_batches(dialogues, batch_size, truncation):
            output = model(batch)
            for b, n in enumerate(batch.dialogue_lengths.tolist()):
                roles = [u.role for u in dialogues[start + b].utterances[:n]]
                out.append(decisions_from_output(output, b, n, roles, threshold))
            start += batch.batch_size
    return out


def prediction_rows(
    dialogues: Sequence[Dialogue], decisions: Sequence[list[UtteranceDecision]], threshold: float
) -> Iterator[dict[str, Any]]:
    """One row per input utterance in the predictions schema (docs/serving.md); those past the
    model's limit are unscored."""
    for dialogue, scored_part in zip(dialogues, decisions, strict=True):
        for i, utterance in enumerate(dialogue.utterances):
            row: dict[str, Any] = {"dialogue_id": dialogue.id, "scored": i < len(scored_part)}
            if i < len(scored_part):
                row.update(scored_part[i].to_dict())
            else:
                row.update(
                    index=i, role=utterance.role.value, transfer_probability=None, transfer=None,
                    threshold=threshold, user_state=None,
                )  # fmt: skip
            row["label"] = None if utterance.label is None else utterance.label.name.lower()
            yield row


def prepare_dialogues(run: LoadedRun, dialogues: Sequence[Dialogue], source: str) -> list[Dialogue]:
    """Dialogues as the run's model takes them: text tokenised with the run's vocabulary, or
    a clear error naming ``source`` when a token-id run gets text only."""
    if run.vocab is not None:
        from mhch.text.prepare import apply_text

        return list(apply_text(dialogues, run.vocab))
    if any(u.token_ids is None for d in dialogues for u in d.utterances):
        raise ValueError(
            f"{source}: has utterances without token ids, but run {run.config.model!r} was trained on "
            "token ids (no vocabulary to tokenise text with)"
        )
    return list(dialogues)


def predict_file(
    run: LoadedRun | str | Path,
    input_path: Path,
    out_path: Path,
    threshold: float | None = None,
    batch_size: int = 32,
) -> tuple[int, int]:
    """``mhch predict``: read dialogues (raw RSSN JSON/JSONL or mhch JSONL), write one JSON
    line per utterance atomically. Utterances past the model's utterance limit get
    ``"scored": false`` and null outputs. Returns (rows written, rows scored)."""
    from mhch.data.registry import load_dataset

    if isinstance(run, str | Path):
        from mhch.training.rundir import load_run

        run = load_run(Path(run))
    threshold = float(run.threshold if threshold is None else threshold)
    dialogues = prepare_dialogues(run, list(load_dataset(Path(input_path)).parts["all"]), str(input_path))
    decisions = predict_dialogues(run.model, dialogues, run.model.truncation, threshold, batch_size)
    rows = scored = 0
    # Streamed row by row into the temp file: a large input never needs its output in memory.
    with atomic_path(out_path) as tmp, open(tmp, "w", encoding="utf-8") as handle:
        for row in prediction_rows(dialogues, decisions, threshold):
            handle.write(json.dumps(row, ensure_ascii=False) + "\n")
            rows += 1
            scored += row["scored"]
    return rows, scored

"""Offline handoff decisions: whole dialogues in batches (any model, causal or not), and
``mhch predict``'s file of one JSON line per utterance.

For a causal model these decisions equal the streamed ones utterance by utterance, at any
dialogue length: utterances past the model's slot count N are scored with a sliding window
of the last N utterances (docs/design/general.md D1). A model that is not causal keeps the
original's cut, and its rows past N say so (``scored`` false, ``reason``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mhch.atomic import atomic_path, dumps_json
from mhch.data.batching import BeyondLimit, Truncation, beyond_limit, collate, iterate_batches
from mhch.data.schema import Dialogue, Utterance
from mhch.models.base import MHCHModel, ModelOutput
from mhch.serving.decisions import UtteranceDecision, decisions_at_last, decisions_from_output
from mhch.serving.errors import ModelOutputError
from mhch.text.vocab import UNK_ID

if TYPE_CHECKING:
    from mhch.training.rundir import LoadedRun


def window_size(model: MHCHModel, truncation: Truncation) -> int | None:
    """N of docs/design/general.md D1 for a causal model with a slot count (its utterances
    past N are scored on a window of the last N); None when nothing is cut (no slot count)
    or the model is not causal (the original's cut is kept)."""
    return truncation.max_utterances if model.is_causal else None


def unscored_reason(model: MHCHModel, truncation: Truncation) -> str | None:
    """Why the utterances past a model's cut are left unscored, or None when every utterance
    of any dialogue is scored (a causal model, or one without a slot count)."""
    limit = truncation.max_utterances
    if limit is None or model.is_causal:
        return None
    mode = model.describe().get("mode")
    what = f"mode {mode!r}" if mode else type(model).__name__
    return (
        f"past utterance {limit}, the model's slot count: a model that is not causal ({what}) keeps the "
        "original's cut (docs/design/general.md D1); train it with mode=causal (`--param mode=causal`, "
        'model_params={"mode": "causal"} from Python) to score every utterance'
    )


# Utterances per encode_utterances call in encode_each: bounds the memory of a very long dialogue.
ENCODE_BATCH = 256


def window_output(
    model: MHCHModel,
    windows: Sequence[Sequence[Utterance]],
    truncation: Truncation,
    encoded: Sequence[torch.Tensor] | None = None,
) -> ModelOutput:
    """The model run on each window as a fresh dialogue, in one batch (docs/design/general.md
    D1); the offline and the live path both score utterances past N here. ``encoded[i]``, when
    given, holds window i's utterance encodings ([len(window), d], :func:`encode_each`): then
    only the model's dialogue part runs (``MHCHModel.forward_encoded``)."""
    batch = collate([Dialogue(f"window-{i}", list(w)) for i, w in enumerate(windows)], truncation)
    if encoded is None:
        return model(batch)
    return model.forward_encoded(torch.cat(list(encoded)), batch)


def encode_each(
    model: MHCHModel, utterances: Sequence[Utterance], truncation: Truncation
) -> torch.Tensor | None:
    """Each utterance's own encoding ([len(utterances), d], ``MHCHModel.encode_utterances``),
    or None for a model without one. The encodings do not depend on the dialogue around an
    utterance, so a window past the slot count reuses its utterances' encodings."""
    parts = []
    for start in range(0, len(utterances), ENCODE_BATCH):
        chunk = utterances[start : start + ENCODE_BATCH]
        batch = collate([Dialogue(f"utterance-{i}", [u]) for i, u in enumerate(chunk)], truncation)
        vectors = model.encode_utterances(batch)
        if vectors is None:
            return None
        parts.append(vectors)
    return torch.cat(parts) if parts else None


def _windowed_decisions(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    n: int,
    truncation: Truncation,
    threshold: float,
    batch_size: int,
) -> Iterator[tuple[int, UtteranceDecision]]:
    """(dialogue number, decision) for every utterance t > N (1-based) of every dialogue: the
    output at the last position of the window t-N+1..t, ``batch_size`` windows per forward."""
    todo = [(i, t) for i, d in enumerate(dialogues) for t in range(n, len(d.utterances))]
    # every utterance of a long dialogue encoded once, not once per window it is in; a dialogue's
    # encodings are dropped after its last window (``todo`` is in dialogue order)
    encoded: dict[int, torch.Tensor | None] = {}
    has_encodings = True
    for start in range(0, len(todo), batch_size):
        chunk = todo[start : start + batch_size]
        windows = [dialogues[i].utterances[t - n + 1 : t + 1] for i, t in chunk]
        for i in dict.fromkeys(i for i, _ in chunk):
            if has_encodings and i not in encoded:
                encoded[i] = encode_each(model, dialogues[i].utterances, truncation)
                has_encodings = encoded[i] is not None  # a model without them: never ask again
        rows = _window_rows([(encoded.get(i), t) for i, t in chunk], n) if has_encodings else None
        for i in [i for i in encoded if i < chunk[-1][0]]:
            del encoded[i]
        output = window_output(model, windows, truncation, rows)
        roles = [dialogues[i].utterances[t].role for i, t in chunk]
        decisions = decisions_at_last(output, len(chunk), n - 1, roles, threshold, [t for _, t in chunk])
        yield from ((i, d) for (i, _), d in zip(chunk, decisions, strict=True))


def _window_rows(encoded: list[tuple[torch.Tensor | None, int]], n: int) -> list[torch.Tensor] | None:
    """Rows t-N+1..t of each (dialogue encodings, t); None where a model has no encodings."""
    rows = []
    for vectors, t in encoded:
        if vectors is None:
            return None
        rows.append(vectors[t - n + 1 : t + 1])
    return rows


def predict_dialogues(
    model: MHCHModel,
    dialogues: Sequence[Dialogue],
    truncation: Truncation,
    threshold: float,
    batch_size: int = 32,
) -> list[list[UtteranceDecision]]:
    """Batch decisions per dialogue. A causal model scores every utterance: the first N
    (``truncation.max_utterances``) in one pass as before, each later one on its window
    (docs/design/general.md D1; positions <= N are not recomputed). A model that is not causal
    is scored on the first N utterances only (the original's cut; see :func:`unscored_reason`)."""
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
        window = window_size(model, truncation)
        if window is not None:
            windowed = _windowed_decisions(model, dialogues, window, truncation, threshold, batch_size)
            for i, decision in windowed:
                out[i].append(decision)  # in position order: windows are listed by (dialogue, t)
    return out


def prediction_rows(
    dialogues: Sequence[Dialogue],
    decisions: Sequence[list[UtteranceDecision]],
    threshold: float,
    reason: str | None = None,
    *,
    with_index: bool = False,
) -> Iterator[dict[str, Any]]:
    """One row per input utterance in the predictions schema (docs/serving.md); those past a
    non-causal model's cut are unscored, with ``reason`` (:func:`unscored_reason`) saying why.
    ``with_index`` adds ``dialogue_index``, the dialogue's place in the input: in a flat file of
    rows it is the join key even where ids repeat."""
    for number, (dialogue, scored_part) in enumerate(zip(dialogues, decisions, strict=True)):
        for i, utterance in enumerate(dialogue.utterances):
            row: dict[str, Any] = {"dialogue_id": dialogue.id}
            if with_index:
                row["dialogue_index"] = number
            row["scored"] = i < len(scored_part)
            if i < len(scored_part):
                decision = scored_part[i]
                if not decision.is_finite():
                    raise ModelOutputError(
                        f"the model gave a non-finite output for dialogue {number} ({dialogue.id!r}) "
                        f"utterance {i} (transfer probability {decision.probability}): its weights may "
                        "have diverged; retrain the run (nothing was written)"
                    )
                row.update(decision.to_dict(), reason=None)
            else:
                row.update(
                    index=i, role=utterance.role.value, transfer_probability=None, transfer=None,
                    threshold=threshold, user_state=None,
                    reason=reason or "not scored by the model",
                )  # fmt: skip
            row["label"] = None if utterance.label is None else utterance.label.name.lower()
            yield row


def prepare_dialogues(run: LoadedRun, dialogues: Sequence[Dialogue], source: str) -> list[Dialogue]:
    """Dialogues as the run's model takes them, checked utterance by utterance as the service
    checks a request (:class:`~mhch.serving.inputs.UtteranceChecker`), so a file and a live
    conversation get the same decisions or the same refusal: text tokenised with the run's
    vocabulary, or token ids and features within what the model was trained on. An error names
    ``source``, the dialogue and the utterance."""
    from mhch.serving.inputs import InvalidUtteranceError, UtteranceChecker

    # what the live path computes: the trained features the model reads, no sentiment label
    checker = UtteranceChecker(run.vocab, run.data_info, run.model.input_features())
    checked = []
    for i, dialogue in enumerate(dialogues):
        utterances = []
        for j, u in enumerate(dialogue.utterances):
            # a feature the run never trained with (raw_length, which readers of the published
            # data add) is left out, as a model ignores it; a request is told to leave it out
            features = {k: v for k, v in u.features.items() if k in checker.trained}
            try:
                if run.vocab is not None:
                    checker.check_text(u.text, u.token_ids, features)
                    utterances.append(replace(u, features=features))
                else:
                    made = checker.make_utterance(u.role, u.text, u.token_ids, features)
                    utterances.append(replace(u, token_ids=made.token_ids, features=made.features))
            except InvalidUtteranceError as err:
                raise ValueError(f"{source}: dialogue {i} ({dialogue.id!r}) utterance {j}: {err}") from None
        checked.append(replace(dialogue, utterances=utterances))
    if run.vocab is None:
        return checked
    from mhch.text.prepare import apply_text

    return list(apply_text(checked, run.vocab, features=checker.required, sentiment_labels=False))


# Notes a text share past this as unknown to the run's vocabulary. Measured with
# benchmarks/unknown_share.py (docs/own-data.md "Text unlike the training data"): a vocabulary of
# English service chats leaves ~2% of its own held-out tokens unknown, 7-14% of other English
# domains' and all of Chinese text's.
UNKNOWN_SHARE_NOTE = 0.10


def unknown_tokens(dialogues: Sequence[Dialogue]) -> tuple[int, int]:
    """(tokens mapped to the unknown id, all tokens) over the dialogues' token ids."""
    ids = [i for d in dialogues for u in d.utterances for i in (u.token_ids or ())]
    return sum(i == UNK_ID for i in ids), len(ids)


def unknown_note(unknown: int, tokens: int) -> str | None:
    """One line when more than UNKNOWN_SHARE_NOTE of the tokens are unknown, or None."""
    if not tokens or unknown / tokens <= UNKNOWN_SHARE_NOTE:
        return None
    return (
        f"{100 * unknown / tokens:.0f}% of the input's {tokens} tokens are not in the run's vocabulary "
        "(built on its training text), so the model reads them all as one unknown word: is this text "
        "of another language or domain than the training data? Decisions on it may be far worse than "
        "the run's test metrics"
    )


@dataclass(frozen=True)
class PredictSummary:
    """What ``mhch predict`` wrote: ``rows`` (one per input utterance), ``scored`` of them, and
    the dialogues past the model's slot count (``beyond``), which a causal model scored on
    windows (``window`` = N) and any other model left unscored (``reason``); for a raw-text run,
    the input's ``tokens`` and how many of them its vocabulary left ``unknown``."""

    rows: int
    scored: int
    beyond: BeyondLimit
    window: int | None
    reason: str | None
    unknown: int = 0
    tokens: int = 0

    def vocabulary_note(self) -> str | None:
        """One line when much of the text is unknown to the run's vocabulary, or None."""
        return unknown_note(self.unknown, self.tokens)

    def note(self) -> str | None:
        """One line for the user about the utterances past the slot count, or None."""
        b = self.beyond
        if not b.dialogues:
            return None
        counts = (
            f"{b.dialogues} of {b.total_dialogues} dialogues are longer than the model's {b.limit} "
            f"utterance slots ({b.utterances} utterances past them, {b.labelled} labelled)"
        )
        if self.window is not None:
            return f"{counts}: scored with a sliding window of the last {self.window} utterances"
        return f'{counts}: left unscored ("scored": false): {self.reason}'


def predict_file(
    run: LoadedRun | str | Path,
    input_path: Path,
    out_path: Path,
    threshold: float | None = None,
    batch_size: int = 32,
) -> PredictSummary:
    """``mhch predict``: read dialogues (raw RSSN JSON/JSONL or mhch JSONL), write one JSON
    line per utterance atomically. A causal model scores every utterance (docs/design/general.md
    D1); for any other model, utterances past its slot count get ``"scored": false``, null
    outputs and a ``reason``."""
    from mhch.data.registry import load_dataset

    if isinstance(run, str | Path):
        from mhch.training.rundir import load_run

        run = load_run(Path(run))
    threshold = float(run.threshold if threshold is None else threshold)
    dialogues = prepare_dialogues(run, list(load_dataset(Path(input_path)).parts["all"]), str(input_path))
    truncation = run.model.truncation
    decisions = predict_dialogues(run.model, dialogues, truncation, threshold, batch_size)
    reason = unscored_reason(run.model, truncation)
    rows = scored = 0
    # Streamed row by row into the temp file: a large input never needs its output in memory.
    with atomic_path(out_path) as tmp, open(tmp, "w", encoding="utf-8") as handle:
        for row in prediction_rows(dialogues, decisions, threshold, reason, with_index=True):
            handle.write(dumps_json(row) + "\n")
            rows += 1
            scored += row["scored"]
    unknown, tokens = unknown_tokens(dialogues) if run.vocab is not None else (0, 0)
    return PredictSummary(
        rows=rows,
        scored=scored,
        beyond=beyond_limit(dialogues, truncation.max_utterances),
        window=window_size(run.model, truncation),
        reason=reason,
        unknown=unknown,
        tokens=tokens,
    )

"""The Python API: the same library the CLI calls, in four names.

- :func:`load` a run directory -> :class:`Predictor` (``predict(dialogues)``, ``stream()``)
- :func:`train` -> :class:`TrainResult` (the run directory and its test metrics)
- :func:`evaluate` -> a dict of metrics (``mhch evaluate --json``'s)
- :mod:`metrics` = :mod:`mhch.evaluation.metrics`, the metric functions

Decisions are dicts in the predictions schema of ``mhch predict`` and the service
(docs/serving.md "Predictions schema"). Everything heavy (torch, the models) is imported on
first use, so ``import mhch`` stays light.
"""

from __future__ import annotations

import contextlib
import numbers
import uuid
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mhch.evaluation import metrics

if TYPE_CHECKING:
    from mhch.data.schema import Dialogue
    from mhch.serving.predictor import HandoffPredictor
    from mhch.training.rundir import LoadedRun

__all__ = ["Predictor", "Stream", "TrainResult", "evaluate", "load", "metrics", "train"]

# A dialogue as the API takes it: an mhch Dialogue, an mhch JSONL record ({"id", "utterances":
# [{"role", "text" or "token_ids", ...}]}; the "mhch": 1 marker may be left out), or a raw RSSN
# record ({"session": [...]}).
DialogueLike = Any


def _token_list(value: Any) -> Any:
    """Token ids as a notebook has them (a tuple, a numpy array or tensor, numpy integers) as the
    list of ints the readers take; anything that is not a 1-D run of integers is left as it is,
    for the reader's own error."""
    if value is None or (isinstance(value, list) and all(type(t) is int for t in value)):
        return value
    import numpy as np

    try:
        array = np.asarray(value)
    except (TypeError, ValueError, RuntimeError):
        return value
    if array.ndim != 1 or (array.size and not np.issubdtype(array.dtype, np.integer)):
        return value
    return [int(t) for t in array]


def _as_dialogue(value: DialogueLike, i: int) -> Dialogue:
    from mhch.data.readers.jsonl import FORMAT_KEY, FORMAT_VERSION, record_to_dialogue
    from mhch.data.readers.raw_json import raw_record_to_dialogue
    from mhch.data.schema import Dialogue

    where = f"dialogues[{i}]"
    if isinstance(value, Dialogue):
        return value
    if isinstance(value, str):
        raise TypeError(f"{where}: got a str; a JSON line is a dialogue once parsed: pass json.loads(line)")
    if not isinstance(value, Mapping):
        raise TypeError(f"{where}: expected a Dialogue or a dict, got {type(value).__name__}")
    if "session" in value:
        return raw_record_to_dialogue(dict(value), where, f"dialogue-{i}")
    record = {"id": f"dialogue-{i}", FORMAT_KEY: FORMAT_VERSION, **value}  # a marker given is checked
    utterances = record.get("utterances")
    if isinstance(utterances, list):
        record["utterances"] = [
            {**u, "token_ids": _token_list(u["token_ids"])}
            if isinstance(u, Mapping) and "token_ids" in u
            else u
            for u in utterances
        ]
    return record_to_dialogue(record, where)


def _dialogue_list(dialogues: Any) -> list[Any]:
    """``dialogues`` as a list, refusing the one-dialogue mistake (a dict, a Dialogue or a JSON
    line where a list of them belongs) before it is iterated as keys or characters."""
    from mhch.data.schema import Dialogue

    if isinstance(dialogues, Mapping | Dialogue | str | bytes):
        kind = "a str" if isinstance(dialogues, str | bytes) else "one dialogue"
        raise TypeError(f"predict takes a list of dialogues, got {kind}: pass [dialogue]")
    return list(dialogues)


class Stream:
    """One live conversation: :meth:`add` an utterance, get its decision (the service's
    streaming path: one model step per utterance; past the model's slot count, one pass over
    the window of the last N utterances, docs/design/general.md D1). From :meth:`Predictor.stream`."""

    def __init__(self, predictor: HandoffPredictor) -> None:
        self._predictor = predictor
        self.id = f"stream-{uuid.uuid4().hex}"
        self.decisions: list[dict[str, Any]] = []
        self._closed = False

    def add(
        self,
        role: str,
        text: str | None = None,
        token_ids: Sequence[int] | None = None,
        features: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """Score the next utterance and return its decision. ``role``: ``customer`` or ``agent``
        (any case, as in a dialogue file); ``token_ids`` (any 1-D integer sequence or array) for a
        run trained on word ids (where ``text`` is given too, the ids are scored), ``text`` alone
        for a raw-text run; ``features``: the per-token features a run trained with them needs.
        A conversation holds at most ``max_utterances`` utterances (:func:`load`'s, 1000 by
        default; ConversationLimitError past it)."""
        if self._closed:
            raise RuntimeError(f"{self.id} was closed; start another with Predictor.stream()")
        decision = self._predictor.add_utterance(
            self.id,
            role.lower() if isinstance(role, str) else role,
            text,
            _token_list(token_ids),
            features,
            expected_index=len(self.decisions),  # a conversation the predictor dropped raises
        )
        row = {"dialogue_id": self.id, "scored": True, **decision.to_dict(), "reason": None, "label": None}
        self.decisions.append(row)
        return row

    def close(self) -> None:
        """Forget the conversation's state (a second call does nothing)."""
        if not self._closed:
            from mhch.serving.errors import UnknownConversationError

            # no utterance yet, or already dropped: nothing held
            with contextlib.suppress(UnknownConversationError):
                self._predictor.delete(self.id)
            self._closed = True


class Predictor:
    """A trained run, ready to score dialogues. From :func:`load`."""

    def __init__(
        self, run: LoadedRun, threshold: float | None = None, max_utterances: int | None = None
    ) -> None:
        self.run = run
        self.threshold = float(run.threshold if threshold is None else threshold)
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if max_utterances is not None and (
            isinstance(max_utterances, bool) or not isinstance(max_utterances, numbers.Integral)
        ):
            raise TypeError(f"max_utterances must be an int, got {type(max_utterances).__name__}")
        max_utterances = None if max_utterances is None else int(max_utterances)  # a numpy integer too
        if max_utterances is not None and max_utterances < 1:
            raise ValueError(f"max_utterances must be >= 1, got {max_utterances}")
        self.max_utterances = max_utterances
        self._streaming: HandoffPredictor | None = None

    @property
    def model_name(self) -> str:
        return self.run.config.model

    def predict(self, dialogues: Iterable[DialogueLike], batch_size: int = 32) -> list[list[dict[str, Any]]]:
        """One list of decisions per dialogue, one decision per utterance (the rows of
        ``mhch predict``). A causal model scores every utterance, past its slot count on a
        sliding window (docs/design/general.md D1); any other model's utterances past the slot
        count have ``"scored": False`` and a ``reason``. Warns (UserWarning) when much of the
        text is unknown to a raw-text run's vocabulary, as ``mhch predict`` notes it."""
        from mhch.serving.batch import (
            predict_dialogues,
            prediction_rows,
            prepare_dialogues,
            unknown_note,
            unknown_tokens,
            unscored_reason,
        )

        given = [_as_dialogue(d, i) for i, d in enumerate(_dialogue_list(dialogues))]
        prepared = prepare_dialogues(self.run, given, "dialogues")
        note = unknown_note(*unknown_tokens(prepared)) if self.run.vocab is not None else None
        if note is not None:  # as `mhch predict` notes it
            warnings.warn(note, UserWarning, stacklevel=2)
        model, truncation = self.run.model, self.run.model.truncation
        decisions = predict_dialogues(model, prepared, truncation, self.threshold, batch_size)
        reason = unscored_reason(model, truncation)
        rows = list(prediction_rows(prepared, decisions, self.threshold, reason))
        out: list[list[dict[str, Any]]] = []
        for dialogue in prepared:
            out.append(rows[: len(dialogue.utterances)])
            rows = rows[len(dialogue.utterances) :]
        return out

    def stream(self) -> Stream:
        """A new live conversation (causal models only, as ``mhch serve``)."""
        if self._streaming is None:
            from mhch.serving.predictor import HandoffPredictor

            # No idle expiry: a library caller decides when a conversation ends (Stream.close).
            self._streaming = HandoffPredictor(
                self.run,
                self.threshold,
                idle_seconds=float("inf"),
                max_utterances=self.max_utterances,
                limit_hint="the most a stream takes (mhch.load(..., max_utterances={n}) sets it)",
            )
        return Stream(self._streaming)


def load(
    run_dir: str | Path, threshold: float | None = None, *, max_utterances: int | None = None
) -> Predictor:
    """A run directory written by ``mhch train`` (or :func:`train`); ``threshold`` overrides
    the run's own (RUN/threshold.json, else its config's). ``max_utterances``: the most
    utterances a :meth:`Predictor.stream` conversation takes (default 1000, the service's guard:
    a stream's state grows with its utterances)."""
    from mhch.training.rundir import load_run

    return Predictor(load_run(Path(run_dir)), threshold, max_utterances)


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    metrics: dict[str, Any] = field(default_factory=dict)  # metrics.json: test metrics and flags

    def __hash__(self) -> int:  # by directory (the dict field has no hash): a run is its directory
        return hash(self.run_dir)


def train(model: str, data: str | Path, out: str | Path, **options: Any) -> TrainResult:
    """Train one run as ``mhch train`` does (resuming ``out`` when it holds the same run).
    ``options`` are the fields of :class:`mhch.training.RunConfig`: fold, seed, epochs,
    batch_size, lr, threshold, model_params={...} (each model's own keys, listed by
    ``mhch models NAME``), text={...}, handoff_class_weight, device, ...

    The run seeds Python's, numpy's and torch's global generators (CPU and CUDA) from ``seed``,
    and puts back their earlier state when it returns. What ``mhch train`` warns of (no transfer
    to learn in the training part, few in validation, degenerate predictions, a mixed-language
    corpus) comes as a ``UserWarning``."""
    import random

    import numpy as np
    import torch

    from mhch.training.config import RunConfig
    from mhch.training.run_notes import run_warnings
    from mhch.training.rundir import META, read_json
    from mhch.training.trainer import train_run

    config = RunConfig(model=model, data=str(data), **options)
    python_state, numpy_state = random.getstate(), np.random.get_state()
    try:
        # the run seeds every CUDA device's generator too (torch.manual_seed)
        cuda = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=cuda):
            result = TrainResult(Path(out), train_run(config, Path(out), progress=False))
    finally:
        random.setstate(python_state)
        np.random.set_state(numpy_state)
    meta = read_json(result.run_dir / META, "run metadata")
    for message in run_warnings(meta, result.metrics, config.text, config.threshold, result.run_dir):
        warnings.warn(message, UserWarning, stacklevel=2)
    return result


def evaluate(
    run_dir: str | Path,
    split: str = "test",
    data: str | Path | None = None,
    data_dir: str | Path | None = None,
    threshold: float | None = None,
) -> dict[str, Any]:
    """All metrics of a run on a split of its data (or of ``data``), as ``mhch evaluate``,
    with ``degenerate`` ("never_transfers" / "always_transfers" / None)."""
    from mhch.evaluation.evaluate import degenerate, metrics_from_predictions, predict
    from mhch.training.data import split_part_of_run
    from mhch.training.rundir import load_run

    run = load_run(Path(run_dir))
    cut = run.threshold if threshold is None else threshold
    if not 0.0 <= cut <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {cut}")
    # ``data`` is other data: refused where its part holds dialogues the run trained on
    dialogues = split_part_of_run(
        run, split, None if data is None else str(data), None if data_dir is None else str(data_dir)
    )
    preds = predict(run.model, dialogues, run.truncation)
    result: dict[str, Any] = dict(metrics_from_predictions(preds, cut))
    result["degenerate"] = degenerate(preds, cut)
    result["threshold"] = cut  # the run's (RUN/threshold.json, else its config's) unless given
    return result

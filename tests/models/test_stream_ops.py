"""The single-utterance stream kernels equal their batched counterparts, and the stream steps
built on them equal the offline forward on real dialogues in float64 (the kernels change the
order of the arithmetic, so float32 agreement alone would hide a real difference)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mhch.catalog import DataInfo, build_model
from mhch.data.batching import collate
from mhch.data.schema import Dialogue
from mhch.models.encoders import PackedBiLSTM
from mhch.models.stream_ops import bilstm_row, lstm_cell_step

TOLERANCE = 1e-9
TINY_DAMI = {"embedding_dim": 16, "rnn_dim": 8, "dense_dim": 8}
TINY_RSSN = {
    "embedding_dim": 16,
    "rnn_dim": 8,
    "dense_dim": 16,
    "attention_size": 8,
    "heads": 2,
    "ff_dim": 16,
}


@pytest.mark.parametrize("separate", [False, True])
def test_bilstm_row_equals_the_packed_encoder(separate: bool) -> None:
    torch.manual_seed(0)
    encoder = PackedBiLSTM(5, 4, separate_direction_inputs=separate).double().eval()
    with torch.no_grad():
        for length in (1, 2, 7):
            row = torch.randn(length, 5, dtype=torch.float64)
            # a batch of three rows of which ours is the middle one, padded to a wider width
            batch = torch.zeros(3, 9, 5, dtype=torch.float64)
            batch[0, :3], batch[1, :length], batch[2, :9] = torch.randn(3, 5), row, torch.randn(9, 5)
            outputs, final = encoder(batch, torch.tensor([3, length, 9]))
            row_outputs, row_final = bilstm_row(encoder, row)
            torch.testing.assert_close(row_outputs, outputs[1, :length], atol=1e-12, rtol=0)
            torch.testing.assert_close(row_final, final[1], atol=1e-12, rtol=0)


def test_lstm_cell_step_equals_nn_lstm_steps() -> None:
    torch.manual_seed(1)
    lstm = nn.LSTM(6, 3, batch_first=True).double()
    inputs = torch.randn(1, 5, 6, dtype=torch.float64)
    with torch.no_grad():
        expected, _ = lstm(inputs)
        state = None
        for t in range(5):
            state = lstm_cell_step(lstm, inputs[:, t], state)
            torch.testing.assert_close(state[0], expected[:, t], atol=1e-12, rtol=0)


def _stream_vs_offline(model: nn.Module, dialogues: list[Dialogue]) -> dict[str, float]:
    """Largest |stream - offline| per output over every position of ``dialogues``."""
    truncation = model.truncation
    worst = {"handoff": 0.0, "sentiment": 0.0, "attention": 0.0}
    with torch.no_grad():
        for dialogue in dialogues:
            utterances = dialogue.utterances[: truncation.max_utterances]
            offline = model(collate([Dialogue("o", utterances)], truncation))
            state = model.init_stream()
            for t, u in enumerate(utterances):
                step, state = model.stream_step(state, collate([Dialogue("s", [u])], truncation))
                pairs = {"handoff": (step.handoff_probs[0, 0], offline.handoff_probs[0, t])}
                if offline.sentiment_probs is not None:
                    pairs["sentiment"] = (step.sentiment_probs[0, 0], offline.sentiment_probs[0, t])
                if "context_attention" in offline.extras:
                    pairs["attention"] = (
                        step.extras["context_attention"][0, 0],
                        offline.extras["context_attention"][0, t],
                    )
                for name, (a, b) in pairs.items():
                    assert a.dtype == torch.float64
                    worst[name] = max(worst[name], float((a - b).abs().max()))
    return worst


@pytest.mark.parametrize(
    ("name", "params", "dataset"),
    [
        ("dami", TINY_DAMI, "clothing"),
        ("cem-dami-c", {"backbone": TINY_DAMI}, "clothing"),
        ("rssn", {**TINY_RSSN, "mode": "causal"}, "makeup2"),
        ("cem-rssn-c", {"backbone": {**TINY_RSSN, "mode": "causal"}}, "makeup2"),
        (
            "cem-rssn-full",
            {"backbone": {**TINY_RSSN, "mode": "causal"}, "us_length": "slots"},
            "makeup2",
        ),
    ],
)
def test_stream_step_equals_offline_in_float64_on_real_dialogues(
    name: str, params: dict, dataset: str, request: pytest.FixtureRequest
) -> None:
    data = request.getfixturevalue(dataset)  # the session-wide datasets of tests/conftest.py
    first = data.parts["test"][0].utterances[0].features
    info = DataInfo(vocab_size=data.vocab_size, has_term_frequency="tf" in first, has_pos="pos" in first)
    torch.manual_seed(0)
    model, _ = build_model(name, params, info)
    model.double().eval()
    # the longest of the first test dialogues (past the slots for Makeup2) and two ordinary ones
    dialogues = [max(data.parts["test"][:40], key=len), *data.parts["test"][:2]]
    worst = _stream_vs_offline(model, dialogues)
    assert max(worst.values()) < TOLERANCE, worst

"""Guard for issue 17 (docs/design/cem.md D19): after its cost-simulator pretraining, CEM-DAMI(C)
must still learn the handoff labels, as DAMI does from scratch.

Crafted dialogues with a learnable signal (every transferable utterance contains token 45), a tiny
DAMI without dropout, DAMI's optimiser (Adam 7.5e-3, coupled L2 1e-4), and the trainer's
``on_epoch_start`` contract (a True return clears the optimiser state). "Learnt" means a training
handoff NLL under half the entropy of the label marginal; a model stuck at the base rate sits at
the entropy itself.
"""

from __future__ import annotations

import math
import random

import pytest
import torch

from mhch.catalog import build_model
from mhch.data.batching import iterate_batches
from mhch.data.schema import Dialogue, Handoff, Role, Utterance
from mhch.models.base import handoff_nll
from mhch.models.registry import DataInfo

SIGNAL = 45
TINY = {
    "embedding_dim": 16,
    "rnn_dim": 16,
    "dense_dim": 16,
    "dropout": 0.0,
    "slots": 12,
    "token_slots": 8,
    "pos_dim": 4,
}
PRE_EPOCHS = 3
MAIN_EPOCHS = 4


def signal_dialogues(n: int = 160, seed: int = 0, rate: float = 0.18) -> list[Dialogue]:
    rng = random.Random(seed)
    out = []
    for i in range(n):
        utts = []
        for t in range(rng.randint(4, 12)):
            label = int(rng.random() < rate)
            ids = [rng.randint(2, 39) for _ in range(rng.randint(2, 6))]
            if label:
                ids[rng.randrange(len(ids))] = SIGNAL
            role = Role.CUSTOMER if t % 2 == 0 else Role.AGENT
            utts.append(Utterance(role=role, token_ids=ids, label=Handoff(label)))
        out.append(Dialogue(f"d{i}", utts))
    return out


def marginal_entropy(dialogues: list[Dialogue]) -> float:
    labels = [int(u.label) for d in dialogues for u in d.utterances if u.label is not None]
    p = sum(labels) / len(labels)
    return -(p * math.log(p) + (1 - p) * math.log(1 - p))


def train_nll_per_epoch(name: str, params: dict, epochs: int, seed: int = 0) -> list[float]:
    """Mean training handoff NLL of each epoch (computed in both CEM phases)."""
    torch.manual_seed(seed)
    data = signal_dialogues(seed=seed)
    model, _ = build_model(name, params, DataInfo(vocab_size=50))
    optimizer = torch.optim.Adam(model.parameters(), lr=7.5e-3, weight_decay=1e-4)
    history = []
    for epoch in range(1, epochs + 1):
        if model.on_epoch_start(epoch):
            optimizer.state.clear()  # what the trainer does (mhch.training.trainer._run_epoch)
        model.train()
        order = list(range(len(data)))
        random.Random(seed + epoch).shuffle(order)
        total, steps = 0.0, 0
        for batch in iterate_batches(data, 8, model.truncation, order=order):
            output = model(batch)
            loss = model.loss(output, batch).total
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(handoff_nll(output.handoff_probs.detach(), batch))
            steps += 1
        history.append(total / steps)
    return history


@pytest.fixture(scope="module")
def entropy() -> float:
    return marginal_entropy(signal_dialogues())


def test_dami_learns_the_signal(entropy: float) -> None:
    history = train_nll_per_epoch("dami", TINY, MAIN_EPOCHS)
    assert min(history) < 0.5 * entropy, (history, entropy)


@pytest.mark.parametrize("weight", [0.1])
def test_cem_dami_c_with_the_nll_remedy_learns_after_pretraining(entropy: float, weight: float) -> None:
    params = {"backbone": TINY, "pre_epochs": PRE_EPOCHS, "pretrain_nll_weight": weight}
    history = train_nll_per_epoch("cem-dami-c", params, PRE_EPOCHS + MAIN_EPOCHS)
    assert min(history[PRE_EPOCHS:]) < 0.5 * entropy, (history, entropy)


@pytest.mark.xfail(
    strict=True, reason="docs/design/cem.md D19: the paper's count-only pretraining stalls here"
)
def test_cem_dami_c_paper_preset_learns_after_pretraining(entropy: float) -> None:
    """The faithful method on this seed sits at the label-marginal entropy for the whole main
    phase (the Clothing collapse in small). Strict: if it ever learns, revisit D19."""
    history = train_nll_per_epoch(
        "cem-dami-c", {"backbone": TINY, "pre_epochs": PRE_EPOCHS}, PRE_EPOCHS + MAIN_EPOCHS
    )
    assert min(history[PRE_EPOCHS:]) < 0.5 * entropy, (history, entropy)

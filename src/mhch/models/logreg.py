"""The simplest handoff baseline: per-utterance logistic regression on bag-of-words counts.

z = sum of one weight per token occurrence + a customer/agent weight + a bias, and
p(transferable) = sigmoid(z). Every utterance is scored on its own, so the model is causal
and streaming is just scoring the new utterance.
"""

from __future__ import annotations

import torch
from torch import nn

from mhch.data.batching import Batch
from mhch.models.base import MHCHModel, ModelOutput
from mhch.models.layers import check_id_range
from mhch.models.registry import DataInfo, ModelConfig, ModelSpec, TrainingDefaults, register


class LogRegConfig(ModelConfig):
    use_role: bool = True  # add the customer/agent indicator feature


class LogisticRegression(MHCHModel):
    is_causal = True

    def __init__(self, vocab_size: int, use_role: bool = True) -> None:
        super().__init__()
        if vocab_size < 1:
            raise ValueError(f"vocab_size must be >= 1, got {vocab_size}")
        # padding_idx=0 keeps pad tokens out of the counts; mode="sum" makes repeated tokens count.
        self.token_weights = nn.EmbeddingBag(vocab_size, 1, mode="sum", padding_idx=0)
        nn.init.zeros_(self.token_weights.weight)
        self.use_role = use_role
        self.role_weight = nn.Parameter(torch.zeros(1))
        self.bias = nn.Parameter(torch.zeros(1))

    def forward(self, batch: Batch) -> ModelOutput:
        check_id_range(batch, batch.token_ids, self.token_weights.num_embeddings)
        flat_logits = self.token_weights(batch.token_ids).squeeze(-1) + self.bias
        if self.use_role:
            flat_logits = flat_logits + self.role_weight * batch.is_customer[batch.mask].to(flat_logits.dtype)
        logits = flat_logits.new_zeros(batch.mask.shape)
        logits[batch.mask] = flat_logits
        # sigmoid(-z) rather than 1 - sigmoid(z): keeps p(normal) accurate when p(transferable) is near 1.
        probs = torch.stack([torch.sigmoid(-logits), torch.sigmoid(logits)], dim=-1)
        return ModelOutput(handoff_probs=probs)

    def init_stream(self) -> None:
        return None

    def stream_step(self, state: None, utterance: Batch) -> tuple[ModelOutput, None]:
        """Score one new utterance; the model keeps no context, so the state stays empty."""
        return self.forward(utterance), state


def build(config: ModelConfig, data: DataInfo) -> LogisticRegression:
    if not isinstance(config, LogRegConfig):
        raise TypeError(f"logistic regression needs a LogRegConfig, got {type(config).__name__}")
    return LogisticRegression(data.vocab_size, use_role=config.use_role)


TRAINING = TrainingDefaults(lr=1e-2, weight_decay=1e-5, epochs=20, batch_size=32, selection_metric="f1")

register(
    ModelSpec(
        name="logreg",
        description="per-utterance logistic regression on token counts and speaker role (causal baseline)",
        config_cls=LogRegConfig,
        build=build,
        training=TRAINING,
    )
)

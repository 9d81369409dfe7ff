"""CEM, the Causal-Enhance Module (Zhong et al., EMNLP 2022), as a wrapper around any MHCH model.

CEM adds no parameters (docs/design/cem.md §0.1). It reads the backbone's output and
  (U) rescales the handoff distribution by a user state built from the backbone's local
      sentiment (mhch.cem.user_state, mhch.cem.adjustment), and/or
  (C) adds the cost simulator's losses on the (adjusted) transfer probabilities (mhch.cem.cost).
The loss is L = L_h + eta_s L_s + eta_c L_c (+ the backbone's optional sentiment CE); the L2 term is
the optimiser's coupled weight decay. With the cost part on and ``pre_epochs > 0`` the first
epochs minimise L_cpre + eta_s L_s instead (docs/design/cem.md D9); the trainer switches phases through
``on_epoch_start(epoch)`` with epochs numbered from 1, as the trainer numbers them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from mhch.cem.adjustment import adjust, decision_distribution, deneutralise
from mhch.cem.config import CEMConfig, CEMSettings
from mhch.cem.cost import cost_loss, cost_pretrain_loss
from mhch.cem.handoff_loss import handoff_loss
from mhch.cem.user_state import MissingUserNetworkError, RunningUserState, compute_user_state
from mhch.data.batching import Batch, Truncation
from mhch.models.base import (
    LossTerms,
    MHCHModel,
    ModelOutput,
    StreamingModel,
    customer_sentiment_nll,
    is_batch_streaming,
    is_streaming,
    satisfaction_nll,
)

# extras key of the raw adjusted product under adjust_norm "none" (the code preset): what its loss sees
ADJUSTED_PRODUCT = "adjusted_product"


@dataclass(frozen=True)
class CEMStreamState:
    backbone: Any  # the backbone's own opaque stream state
    user_state: RunningUserState | None


class CEM(MHCHModel):
    """``CEM(backbone, config)`` is itself an MHCHModel.

    forward returns the adjusted ``handoff_probs`` (what metrics, AUC and decisions use), the
    backbone's other outputs, and in ``extras``: ``raw_handoff_probs`` (the backbone's) and,
    for the U/full variants, ``user_state`` [B, T, 3] and ``user_state_factors`` [B, T, 2]
    (the de-neutralised channels, ordered (normal, transferable)). Under ``adjust_norm="none"``
    (the code preset) ``handoff_probs`` is the product normalised for decisions and the raw product,
    which the loss sees, is ``extras[ADJUSTED_PRODUCT]`` (docs/design/cem.md D22).
    """

    def __init__(self, backbone: MHCHModel, config: CEMConfig | None = None) -> None:
        super().__init__()
        self.backbone = backbone
        self.config = config if config is not None else CEMConfig()
        self.settings: CEMSettings = self.config.settings()
        self.slots = self._slot_count() if self._needs_slots() else self.settings.us_slots
        self.pretraining = self._in_pretraining(1)

    # ----- configuration ------------------------------------------------------------------
    @property
    def preset(self) -> str:
        return self.settings.preset

    def describe(self) -> dict[str, Any]:
        """What produced this model's results: the backbone's mode, preset, variant and every
        resolved switch."""
        backbone = self.backbone.describe()
        return {
            **self.settings.describe(),
            "mode": backbone.get("mode"),
            "backbone": backbone,
            "us_slots": self.slots,
            "causal": self.is_causal,
        }

    @property
    def truncation(self) -> Truncation:
        return self.backbone.truncation

    def input_features(self) -> frozenset[str] | None:
        return self.backbone.input_features()  # CEM's user state reads only the backbone's outputs

    @property
    def is_causal(self) -> bool:  # type: ignore[override]
        """Causal only with a causal backbone and a user state that ignores later utterances:
        none at all (variant "c") or ``us_mode="paper"`` with ``us_length="slots"``."""
        return bool(getattr(self.backbone, "is_causal", False)) and self._user_state_is_causal()

    def _user_state_is_causal(self) -> bool:
        s = self.settings
        return not s.uses_user_state or (s.us_mode == "paper" and s.us_length == "slots")

    def _needs_slots(self) -> bool:
        return self.settings.uses_user_state and self.settings.us_length == "slots"

    def _slot_count(self) -> int:
        if self.settings.us_slots is not None:
            return self.settings.us_slots
        slots = getattr(getattr(self.backbone, "config", None), "slots", None)
        if not isinstance(slots, int):
            raise ValueError(
                f"us_length='slots' needs a slot count, but {type(self.backbone).__name__} has no "
                "config.slots; set us_slots in the CEM config"
            )
        return slots

    # ----- training phases ----------------------------------------------------------------
    def _in_pretraining(self, epoch: int) -> bool:
        return self.settings.uses_cost and epoch <= self.settings.pre_epochs

    def on_epoch_start(self, epoch: int) -> bool:
        """Trainer hook: epochs ``1 .. pre_epochs`` pretrain the cost simulator (docs/design/cem.md D9).

        Returns True (clear the optimiser state) at the first main-phase epoch when
        ``reset_optimizer_at_switch`` is set (docs/design/cem.md D19), or when the backbone asks.
        """
        self.pretraining = self._in_pretraining(epoch)
        s = self.settings
        switched = s.uses_cost and s.pre_epochs > 0 and epoch == s.pre_epochs + 1
        reset = s.reset_optimizer_at_switch and switched
        hook = getattr(self.backbone, "on_epoch_start", None)
        if callable(hook):
            reset = bool(hook(epoch)) or reset
        return reset

    def selectable_epoch(self, epoch: int) -> bool:
        """A pretraining epoch's weights are never selected: its handoff output was not the
        objective (docs/design/cem.md D20), even with a small ``pretrain_nll_weight``."""
        return not self._in_pretraining(epoch)

    # ----- forward ------------------------------------------------------------------------
    def forward(self, batch: Batch) -> ModelOutput:
        return self._adjusted(self.backbone(batch), batch)

    def encode_utterances(self, batch: Batch) -> torch.Tensor | None:
        return self.backbone.encode_utterances(batch)  # CEM reads no utterance of its own

    def forward_encoded(self, encoded: torch.Tensor, batch: Batch) -> ModelOutput:
        return self._adjusted(self.backbone.forward_encoded(encoded, batch), batch)

    def stream_encodings(self, state: CEMStreamState) -> torch.Tensor | None:
        return self.backbone.stream_encodings(state.backbone)

    def _adjusted(self, output: ModelOutput, batch: Batch) -> ModelOutput:
        """The backbone's output with CEM's user-state adjustment (when the variant has one)."""
        extras = dict(output.extras)
        extras["raw_handoff_probs"] = output.handoff_probs
        probs = output.handoff_probs
        if self.settings.uses_user_state:
            s = self.settings
            try:
                state = compute_user_state(output, batch, s.us_mode, s.us_roles, s.us_length, self.slots)
            except MissingUserNetworkError as err:
                raise MissingUserNetworkError(
                    f"CEM variant {s.variant!r} on {type(self.backbone).__name__}: {err}"
                ) from None
            factors = deneutralise(state.values, s.pairing)
            probs = adjust(probs, factors, state.has_state, state.force_normal, s.adjust_norm)
            probs = self._for_decisions(probs, extras)
            extras["user_state"] = state.values
            extras["user_state_factors"] = factors
        return ModelOutput(
            handoff_probs=probs,
            sentiment_probs=output.sentiment_probs,
            satisfaction_probs=output.satisfaction_probs,
            pooling_weights=output.pooling_weights,
            extras=extras,
        )

    def _for_decisions(self, adjusted: torch.Tensor, extras: dict[str, torch.Tensor]) -> torch.Tensor:
        """Under adjust_norm "none" keep the raw product for the loss and return the distribution that
        decides and scores as the code's argmax does (docs/design/cem.md D22); otherwise ``adjusted``."""
        if self.settings.adjust_norm != "none":
            return adjusted
        extras[ADJUSTED_PRODUCT] = adjusted
        return decision_distribution(adjusted)

    # ----- loss ---------------------------------------------------------------------------
    def _loss_probs(self, output: ModelOutput) -> torch.Tensor:
        """The probabilities the losses see: the raw product under adjust_norm "none", as the original's
        loss saw it (docs/design/cem.md D22), else ``handoff_probs``."""
        s = self.settings
        if not (s.uses_user_state and s.adjust_norm == "none"):
            return output.handoff_probs
        try:
            return output.extras[ADJUSTED_PRODUCT]
        except KeyError:
            raise ValueError(
                f"CEM loss with adjust_norm='none' needs extras[{ADJUSTED_PRODUCT!r}] (the raw adjusted "
                "product) from CEM.forward; this ModelOutput has none"
            ) from None

    def loss(self, output: ModelOutput, batch: Batch) -> LossTerms:
        s = self.settings
        probs = self._loss_probs(output)
        user_terms, parts = self._user_network_loss(output, batch)
        if self.pretraining:
            pretrain = cost_pretrain_loss(probs, batch, s.pretrain_loss)
            total = pretrain + user_terms
            parts["cost_pretrain"] = float(pretrain.detach())
            if s.pretrain_nll_weight:  # docs/design/cem.md D19: keep the handoff signal alive
                handoff = handoff_loss(probs, batch, s.handoff_loss)
                total = total + s.pretrain_nll_weight * handoff
                parts["handoff"] = float(handoff.detach())
        else:
            handoff = handoff_loss(probs, batch, s.handoff_loss, self.handoff_class_weight)
            total = handoff + user_terms
            parts["handoff"] = float(handoff.detach())
            if s.uses_cost:
                cost = cost_loss(probs, batch, s.cost_loss)
                total = total + s.eta_c * cost
                parts["cost"] = float(cost.detach())
                with torch.no_grad():  # the simulator's fit, logged as the code did
                    parts["cost_pretrain"] = float(cost_pretrain_loss(probs, batch, s.pretrain_loss))
        parts["pretrain_phase"] = 1.0 if self.pretraining else 0.0
        parts["total"] = float(total.detach())
        return LossTerms(total=total, parts=parts)

    def _user_network_loss(self, output: ModelOutput, batch: Batch) -> tuple[torch.Tensor, dict[str, float]]:
        """eta_s * L_s on the backbone's satisfaction head (when it has one), plus the backbone's
        optional customer-sentiment CE, weighted by its config's ``sentiment_loss_weight``
        (docs/design/rssn.md D12), exactly as the backbone's own loss adds it."""
        total = output.handoff_probs.new_zeros(())
        parts: dict[str, float] = {}
        if output.satisfaction_probs is not None:
            satisfaction = satisfaction_nll(output.satisfaction_probs, batch)
            total = total + self.settings.eta_s * satisfaction
            parts["satisfaction"] = float(satisfaction.detach())
        weight = getattr(getattr(self.backbone, "config", None), "sentiment_loss_weight", 0.0)
        if weight and output.sentiment_probs is not None:
            sentiment = customer_sentiment_nll(output.sentiment_probs, batch)
            total = total + weight * sentiment
            parts["sentiment"] = float(sentiment.detach())
        return total, parts

    # ----- streaming ----------------------------------------------------------------------
    def init_stream(self) -> CEMStreamState:
        if not self.is_causal:
            raise NotImplementedError(self._not_causal_reason())
        running = None
        if self.settings.uses_user_state:
            # A causal user state is us_length="slots", which always resolves a slot count.
            assert self.slots is not None
            running = RunningUserState(slots=self.slots, roles=self.settings.us_roles)
        return CEMStreamState(backbone=self._streaming_backbone().init_stream(), user_state=running)

    @torch.inference_mode()
    def stream_step(self, state: CEMStreamState, utterance: Batch) -> tuple[ModelOutput, CEMStreamState]:
        """One new utterance (B = 1, T = 1); outputs equal the offline forward at its position."""
        output, backbone_state = self._streaming_backbone().stream_step(state.backbone, utterance)
        adjusted, running = self._adjust_streamed(output, [state.user_state], utterance, "stream_step")
        return adjusted, CEMStreamState(backbone=backbone_state, user_state=running[0])

    @torch.inference_mode()
    def stream_step_many(
        self, states: Sequence[CEMStreamState], utterances: Batch
    ) -> tuple[ModelOutput, list[CEMStreamState]]:
        """:meth:`stream_step` for B conversations (``utterances`` [B, 1], ``states[b]``
        conversation b's): the backbone's ``stream_step_many``, then each conversation's running
        user state and the adjustment, row by row as :meth:`stream_step` does it."""
        backbone = self._streaming_backbone()
        if not is_batch_streaming(backbone):
            raise NotImplementedError(f"the backbone {type(backbone).__name__} has no stream_step_many")
        output, backbone_states = backbone.stream_step_many([s.backbone for s in states], utterances)
        running = [s.user_state for s in states]
        adjusted, running = self._adjust_streamed(output, running, utterances, "stream_step_many")
        new_states = [
            CEMStreamState(backbone=backbone_state, user_state=user_state)
            for backbone_state, user_state in zip(backbone_states, running, strict=True)
        ]
        return adjusted, new_states

    def _adjust_streamed(
        self,
        output: ModelOutput,
        running: list[RunningUserState | None],
        utterances: Batch,
        step_name: str,
    ) -> tuple[ModelOutput, list[RunningUserState | None]]:
        """The backbone's streamed output for B conversations ([B, 1, ...]) -> CEM's: each
        conversation's running user state advanced by its new utterance, then the adjustment.
        Returns the output and the B new running states (the given ones are not changed)."""
        extras = dict(output.extras)
        extras["raw_handoff_probs"] = output.handoff_probs
        probs = output.handoff_probs
        running = list(running)
        if self.settings.uses_user_state:
            if output.sentiment_probs is None:
                raise MissingUserNetworkError(
                    f"CEM variant {self.settings.variant!r} needs the backbone's local sentiment, "
                    f"but {type(self.backbone).__name__}.{step_name} returned none"
                )
            rows, has_rows = [], []
            for b, state in enumerate(running):
                assert state is not None  # init_stream gives every conversation one
                running[b], value, has_state = state.step(
                    output.sentiment_probs[b, 0], bool(utterances.is_customer[b, 0])
                )
                rows.append(value)
                has_rows.append(has_state)
            values = torch.stack(rows)[:, None, :]  # [B, 1, 3]
            factors = deneutralise(values, self.settings.pairing)
            has = torch.tensor(has_rows)[:, None]
            probs = adjust(probs, factors, has, torch.zeros_like(has), self.settings.adjust_norm)
            probs = self._for_decisions(probs, extras)
            extras["user_state"] = values
            extras["user_state_factors"] = factors
        adjusted = ModelOutput(
            handoff_probs=probs,
            sentiment_probs=output.sentiment_probs,
            satisfaction_probs=output.satisfaction_probs,
            pooling_weights=output.pooling_weights,
            extras=extras,
        )
        return adjusted, running

    def _streaming_backbone(self) -> StreamingModel:
        # Every causal backbone streams; this only narrows the type (and names the culprit otherwise).
        if not is_streaming(self.backbone):
            raise NotImplementedError(f"the backbone {type(self.backbone).__name__} cannot stream")
        return self.backbone

    def _not_causal_reason(self) -> str:
        if not getattr(self.backbone, "is_causal", False):
            return (
                f"the backbone {type(self.backbone).__name__} is not causal; train it with mode=causal "
                "to serve live"
            )
        s = self.settings
        return (
            f"CEM's user state (us_mode={s.us_mode!r}, us_length={s.us_length!r}) depends on later "
            "utterances; train with us_mode='paper' and us_length='slots' to serve live"
        )

"""CEM hyperparameters and the two presets of docs/design/cem.md §9.

``paper`` (default) is the method as the paper describes it, with the obvious fixes;
``code`` is what the authors' code actually trained (the pre-release "score" mode). Every
switch left at ``None`` takes its preset's value; an explicit value overrides the preset.
:meth:`CEMConfig.settings` returns the resolved switches, and :meth:`CEMSettings.describe`
is what results record so that each number says which preset produced it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Literal

from pydantic import Field, model_validator

from mhch.models.registry import ModelConfig

Preset = Literal["paper", "code"]
Variant = Literal["u", "c", "full"]
UserStateMode = Literal["paper", "paper_literal", "score", "code_final"]
UserStateRoles = Literal["all", "customer"]
UserStateLength = Literal["dialogue", "slots"]
Pairing = Literal["paper", "code"]
AdjustNorm = Literal["renormalise", "none", "softmax_literal"]
HandoffLoss = Literal["nll", "sqrt_weighted"]
CostLoss = Literal["mean", "code_index"]
PretrainLoss = Literal["dialogue", "utterance"]


@dataclass(frozen=True)
class CEMSettings:
    """Every CEM switch with its preset applied; nothing is ``None`` here except
    ``us_slots`` (then the backbone's slot count is used)."""

    preset: Preset
    variant: Variant
    eta_c: float
    eta_s: float
    pre_epochs: int
    us_mode: UserStateMode
    us_roles: UserStateRoles
    us_length: UserStateLength
    us_slots: int | None
    pairing: Pairing
    adjust_norm: AdjustNorm
    handoff_loss: HandoffLoss
    cost_loss: CostLoss
    pretrain_loss: PretrainLoss
    pretrain_nll_weight: float = 0.0
    reset_optimizer_at_switch: bool = False

    @property
    def uses_user_state(self) -> bool:
        return self.variant in ("u", "full")

    @property
    def uses_cost(self) -> bool:
        return self.variant in ("c", "full")

    def describe(self) -> dict[str, Any]:
        """Plain-JSON record of the configuration (for meta.json and report rows)."""
        return asdict(self)


# docs/design/cem.md §9 "Preset summary" plus D2-D11.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "pre_epochs": 20,  # docs/design/cem.md D9/D11: 20 of 80 epochs on L_cpre (the April 2022 config)
        "us_mode": "paper",  # docs/design/cem.md D2: causal running beta over k <= t
        "us_roles": "all",  # docs/design/cem.md D3: the paper's US uses every utterance
        "us_length": "dialogue",  # docs/design/cem.md D2: L = dia_len, as the paper writes it
        "pairing": "paper",  # docs/design/cem.md D4: normal <-> positive, transferable <-> negative
        "adjust_norm": "renormalise",  # docs/design/cem.md D5
        "handoff_loss": "nll",  # docs/design/cem.md D6
        "cost_loss": "mean",  # docs/design/cem.md D8
        "pretrain_loss": "dialogue",  # docs/design/cem.md D9
    },
    "code": {
        "pre_epochs": 0,  # docs/design/cem.md D9: the code's pretraining was a no-op, so one phase
        "us_mode": "score",  # docs/design/cem.md §4.3: what ran before 2022-10-09
        "us_roles": "customer",  # the code's pooling weights only see customers
        "us_length": "dialogue",
        "pairing": "code",  # docs/design/cem.md §4.2: normal <-> channel 0, transferable <-> channel 2
        "adjust_norm": "none",  # raw product, no renormalisation
        "handoff_loss": "sqrt_weighted",  # docs/design/cem.md §5.2, with D6's safe sqrt
        "cost_loss": "code_index",  # docs/design/cem.md D8: mean of p~[:, 1, :], the index bug kept
        "pretrain_loss": "utterance",  # only logged in the code; unused with pre_epochs 0
    },
}


class CEMConfig(ModelConfig):
    """Configuration of :class:`mhch.cem.module.CEM`.

    ``variant``: "u" (user-state adjustment only), "c" (cost simulator only) or "full".
    ``backbone``: parameters passed to the backbone's own config (used by the registered
    ``cem-*`` names; ignored when a backbone object is handed to ``CEM`` directly).

    ``us_length``: "dialogue" (paper preset default, docs/design/cem.md D2) uses L = dialogue length in
    beta's exp(k/L), so US_t depends on how long the dialogue will become and the model is
    not causal; "slots" uses the backbone's fixed slot count as L, which is fully causal and
    streamable. A model meant for live serving should be trained with ``us_length="slots"``.
    The code preset's "score" user state is dialogue-level, so ``us_length`` does not apply
    there and such a model is never causal.

    ``pre_epochs``: how many epochs (numbered from 1) pretrain the cost simulator; paper preset
    20 (of 80, docs/design/cem.md D11), code preset 0 (the code's pretraining was a no-op, D9).

    Remedies for the CEM-DAMI(C) collapse (docs/design/cem.md D19), off in both presets:
    ``pretrain_nll_weight`` adds that weight times the handoff loss L_h to L_cpre during
    pretraining; ``reset_optimizer_at_switch`` asks the trainer to clear the optimiser's state
    (Adam's moments and step count) when the main phase starts.
    """

    # The paper preset's pretraining length; a subclass may set its own (cem-dami-c).
    paper_pre_epochs: ClassVar[int] = 20

    preset: Preset = "paper"
    variant: Variant = "full"
    eta_c: float = Field(0.01, ge=0.0)
    eta_s: float = Field(0.3, ge=0.0)
    pre_epochs: int | None = Field(None, ge=0)
    us_mode: UserStateMode | None = None
    us_roles: UserStateRoles | None = None
    us_length: UserStateLength | None = None
    us_slots: int | None = Field(None, ge=1)
    pairing: Pairing | None = None
    adjust_norm: AdjustNorm | None = None
    handoff_loss: HandoffLoss | None = None
    cost_loss: CostLoss | None = None
    pretrain_loss: PretrainLoss | None = None
    pretrain_nll_weight: float = Field(0.0, ge=0.0)
    reset_optimizer_at_switch: bool = False
    backbone: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check_combinations(self) -> CEMConfig:
        settings = self.settings()
        if settings.us_mode == "code_final" and settings.us_roles != "customer":
            raise ValueError(
                "us_mode='code_final' reweights by the satisfaction pooling weights, which cover "
                "customer utterances only; set us_roles='customer' (or leave it unset)"
            )
        return self

    def settings(self) -> CEMSettings:
        preset = PRESETS[self.preset]
        chosen = {name: getattr(self, name) for name in preset}
        resolved = {name: preset[name] if value is None else value for name, value in chosen.items()}
        if self.pre_epochs is None and self.preset == "paper":
            resolved["pre_epochs"] = self.paper_pre_epochs
        if self.us_mode == "code_final" and self.us_roles is None:
            resolved["us_roles"] = "customer"
        return CEMSettings(
            preset=self.preset,
            variant=self.variant,
            eta_c=self.eta_c,
            eta_s=self.eta_s,
            us_slots=self.us_slots,
            pretrain_nll_weight=self.pretrain_nll_weight,
            reset_optimizer_at_switch=self.reset_optimizer_at_switch,
            **resolved,
        )

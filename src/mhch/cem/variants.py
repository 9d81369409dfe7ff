"""The registered CEM models: cem-rssn-u, cem-rssn-c, cem-rssn-full and cem-dami-c, and their
like-for-like backbones rssn-cem-backbone and dami-cem-backbone (docs/design/cem.md D21).

Each name fixes the backbone and the variant; ``model_params`` are the CEM switches
(``preset``, ``eta_c``, ...) plus ``backbone: {...}``, the backbone's own parameters.
The RSSN variants use the 640-d CEM utterance vector (docs/design/cem.md D1;
``mhch.models.rssn.FusedUtteranceHead``, chosen by the backbone parameter
``utterance_vector="cem"``) unless ``backbone`` says otherwise. DAMI has no user network, so
only its cost variant exists.

Training defaults are the paper preset's (docs/design/cem.md §6, D11, D12: selection on
validation handoff Macro-F1 for every CEM model, including CEM-DAMI(C), whose DAMI trainer used
F1). The code preset trained 120 epochs with batch 64; defaults are per model name, so select
them on the command line:
``mhch train --model cem-rssn-full --param 'preset="code"' --epochs 120 --batch-size 64``
(or ``epochs``/``batch_size`` in the run config).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar, Literal

from pydantic import ValidationError

from mhch.cem.config import CEMConfig
from mhch.cem.module import CEM
from mhch.models import dami, rssn  # the backbones: importing them registers "dami" and "rssn"
from mhch.models.registry import DataInfo, ModelConfig, ModelSpec, TrainingDefaults, get_spec, register
from mhch.validation import describe_errors


class CEMRSSNUConfig(CEMConfig):
    variant: Literal["u"] = "u"


class CEMRSSNCConfig(CEMConfig):
    variant: Literal["c"] = "c"


class CEMRSSNFullConfig(CEMConfig):
    variant: Literal["full"] = "full"


class CEMDAMICConfig(CEMConfig):
    """The paper gives no pretraining length for DAMI's 30 epochs; the paper preset keeps
    RSSN's share (20 of 80 epochs, a quarter), i.e. 8 of 30."""

    paper_pre_epochs: ClassVar[int] = 8
    variant: Literal["c"] = "c"


# The backbones' documented defaults, with CEM's own batch size (paper: 32 for CEM-RSSN) and
# selection on validation handoff Macro-F1 (docs/design/cem.md D12).
RSSN_TRAINING = rssn.TRAINING.model_copy(update={"batch_size": 32, "selection_metric": "macro_f1"})
DAMI_TRAINING = dami.TRAINING.model_copy(update={"selection_metric": "macro_f1"})


def _backbone_config(name: str, backbone: str, config: CEMConfig) -> ModelConfig:
    params = dict(config.backbone)
    if backbone == "rssn":
        params.setdefault("utterance_vector", "cem")
        # CEM computes L_s itself with its own eta_s; keep the backbone's record consistent.
        if params.setdefault("eta_s", config.eta_s) != config.eta_s:
            raise ValueError(
                f"{name}: set the satisfaction weight as the CEM parameter eta_s, not backbone.eta_s "
                f"(got eta_s={config.eta_s} and backbone.eta_s={params['eta_s']})"
            )
    spec = get_spec(backbone)
    try:
        return spec.config_cls.model_validate(params)
    except ValidationError as err:
        problems = describe_errors(err.errors(), unnamed="config")
        raise ValueError(f"{name}: invalid backbone parameters for {backbone!r}: {problems}") from None


def _builder(name: str, backbone: str) -> Callable[[ModelConfig, DataInfo], CEM]:
    def build(config: ModelConfig, data: DataInfo) -> CEM:
        if not isinstance(config, CEMConfig):
            raise TypeError(f"{name} expects a CEMConfig, got {type(config).__name__}")
        backbone_config = _backbone_config(name, backbone, config)
        model = get_spec(backbone).build(backbone_config, data)
        return CEM(model, config)

    return build


class RSSNCEMBackboneConfig(rssn.RSSNConfig):
    """RSSN exactly as every cem-rssn-* model builds it: the 640-d CEM utterance vector."""

    utterance_vector: Literal["rssn", "cem"] = "cem"


def _register(
    name: str, backbone: str, config_cls: type[CEMConfig], training: TrainingDefaults, what: str
) -> None:
    register(
        ModelSpec(
            name=name,
            description=f"CEM ({what}) on {backbone.upper()}; preset 'paper' (default) or 'code'",
            config_cls=config_cls,
            build=_builder(name, backbone),
            training=training,
            backbone=backbone,
            like_for_like=f"{backbone}-cem-backbone",
            user_network=get_spec(backbone).user_network,  # CEM's user state reads the backbone's
        )
    )


# The like-for-like baselines: the backbone alone, with everything a CEM run changes in the
# backbone (utterance vector) and in training (batch, selection), so a comparison with it
# credits CEM alone (docs/design/cem.md D1, D21).
register(
    ModelSpec(
        name="rssn-cem-backbone",
        description=(
            "RSSN as the cem-rssn-* models run it, without CEM: CEM utterance vector, batch 32, "
            "selection on handoff Macro-F1 (the like-for-like baseline)"
        ),
        config_cls=RSSNCEMBackboneConfig,
        build=rssn.build,
        training=RSSN_TRAINING,
        user_network=True,
    )
)
register(
    ModelSpec(
        name="dami-cem-backbone",
        description=(
            "DAMI as cem-dami-c runs it, without CEM: selection on handoff Macro-F1 "
            "(the like-for-like baseline)"
        ),
        config_cls=dami.DamiConfig,
        build=dami.build,
        training=DAMI_TRAINING,
    )
)


_register("cem-rssn-u", "rssn", CEMRSSNUConfig, RSSN_TRAINING, "user-state adjustment")
_register("cem-rssn-c", "rssn", CEMRSSNCConfig, RSSN_TRAINING, "cost simulator")
_register("cem-rssn-full", "rssn", CEMRSSNFullConfig, RSSN_TRAINING, "user state and cost simulator")
_register("cem-dami-c", "dami", CEMDAMICConfig, DAMI_TRAINING, "cost simulator")

"""Live handoff decisions: the streaming HandoffPredictor, threshold choice, the HTTP app."""

from mhch.serving.batch import predict_dialogues
from mhch.serving.decisions import UtteranceDecision
from mhch.serving.predictor import HandoffPredictor
from mhch.serving.threshold import ThresholdChoice, choose_threshold

__all__ = [
    "HandoffPredictor",
    "ThresholdChoice",
    "UtteranceDecision",
    "choose_threshold",
    "predict_dialogues",
]

"""Live handoff decisions: the streaming HandoffPredictor, threshold choice, the HTTP app."""

from mhch.serving.predictor import HandoffPredictor, UtteranceDecision, predict_dialogues
from mhch.serving.threshold import ThresholdChoice, choose_threshold

__all__ = [
    "HandoffPredictor",
    "ThresholdChoice",
    "UtteranceDecision",
    "choose_threshold",
    "predict_dialogues",
]

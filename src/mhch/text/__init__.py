"""Raw text: tokenisers (jieba / English), vocabulary, SnowNLP sentiment, DAMI features."""

from mhch.text.prepare import TextOptions, apply_text, prepare_text_split, prepare_utterance
from mhch.text.vocab import PAD_ID, UNK_ID, Vocabulary

__all__ = [
    "PAD_ID",
    "UNK_ID",
    "TextOptions",
    "Vocabulary",
    "apply_text",
    "prepare_text_split",
    "prepare_utterance",
]

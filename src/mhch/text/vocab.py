"""Token <-> id vocabulary built from the training split, saved with the model as JSON.

Ids: 0 = padding (never produced for a real token), 1 = unknown; then tokens by descending
training count, ties broken by the token string, so the same corpus always gives the same
ids. ``min_count`` drops rarer tokens (RSSN and DAMI used 2); ``max_size`` caps the total
number of ids, the two special ones included.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from mhch.atomic import write_text_atomic
from mhch.text.features import TermFrequencyTable

PAD_ID = 0
UNK_ID = 1
PAD_TOKEN = "<pad>"
UNK_TOKEN = "<unk>"
FORMAT = "mhch-vocabulary"
FORMAT_VERSION = 1


class Vocabulary:
    """``tokens[i]`` is the token with id i (``tokens[0]`` = pad, ``tokens[1]`` = unk).

    Raw-text runs also keep the frozen term-frequency table (DAMI's TF feature) and the text
    options the vocabulary was built with, so prediction prepares text exactly as training did.
    """

    def __init__(
        self,
        tokens: Sequence[str],
        term_frequency: TermFrequencyTable | None = None,
        text_options: dict[str, Any] | None = None,
    ) -> None:
        tokens = list(tokens)
        if tokens[:2] != [PAD_TOKEN, UNK_TOKEN]:
            raise ValueError(f"a vocabulary must start with {PAD_TOKEN!r}, {UNK_TOKEN!r}")
        index: dict[str, int] = {}
        for i, token in enumerate(tokens):
            if token in index:
                raise ValueError(f"token {token!r} appears twice in the vocabulary (ids {index[token]}, {i})")
            index[token] = i
        self.tokens = tokens
        self._index = index
        self.term_frequency = term_frequency
        self.text_options = dict(text_options or {})

    @classmethod
    def build(
        cls,
        token_lists: Iterable[Sequence[str]],
        min_count: int = 2,
        max_size: int = 50000,
        term_frequency: TermFrequencyTable | None = None,
        text_options: dict[str, Any] | None = None,
    ) -> Vocabulary:
        if min_count < 1:
            raise ValueError(f"min_count must be >= 1, got {min_count}")
        if max_size < 2:
            raise ValueError(f"max_size must be >= 2 (pad and unk), got {max_size}")
        counts = Counter(token for tokens in token_lists for token in tokens)
        for special in (PAD_TOKEN, UNK_TOKEN):
            counts.pop(special, None)  # a literal "<unk>" in the text is just unknown
        kept = sorted((t for t, c in counts.items() if c >= min_count), key=lambda t: (-counts[t], t))
        return cls([PAD_TOKEN, UNK_TOKEN, *kept[: max_size - 2]], term_frequency, text_options)

    def __len__(self) -> int:
        return len(self.tokens)

    def __contains__(self, token: object) -> bool:
        return token in self._index

    def token_id(self, token: str) -> int:
        found = self._index.get(token, UNK_ID)
        return UNK_ID if found == PAD_ID else found

    def encode(self, tokens: Sequence[str]) -> list[int]:
        return [self.token_id(t) for t in tokens]

    def decode(self, ids: Sequence[int]) -> list[str]:
        return [self.tokens[i] for i in ids]

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "tokens": self.tokens,
            "term_frequency": None if self.term_frequency is None else self.term_frequency.to_dict(),
            "text_options": self.text_options,
        }

    @classmethod
    def from_dict(cls, data: Any, where: str = "vocabulary") -> Vocabulary:
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise ValueError(f"{where}: not an mhch vocabulary (no JSON object with format {FORMAT!r})")
        if data.get("version") != FORMAT_VERSION:
            raise ValueError(f"{where}: unsupported vocabulary version {data.get('version')!r}")
        tokens = data.get("tokens")
        if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
            raise ValueError(f"{where}: 'tokens' must be a list of strings")
        try:
            tf = data.get("term_frequency")
            table = None if tf is None else TermFrequencyTable.from_dict(tf)
            return cls(tokens, table, data.get("text_options") or {})
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None

    def save(self, path: Path | str) -> None:
        """Write atomically (compact JSON, as vocab.json files have always been written)."""
        write_text_atomic(path, json.dumps(self.to_dict(), ensure_ascii=False))

    @classmethod
    def load(cls, path: Path | str) -> Vocabulary:
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"{path}: vocabulary file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{path}: not valid JSON ({err})") from None
        return cls.from_dict(data, where=str(path))

"""Synthetic customer-service dialogues with a known causal structure.

The embedded default dataset for demos and offline runs, and scale data for benchmarks.
Dialogue ``i`` depends only on ``(seed, i)`` (its own ``numpy`` generator seeded with
``SeedSequence([seed, i])``), so any slice is reproducible on its own and generation can be
split across processes; streaming keeps memory bounded.

The generative story of one dialogue (all knobs in :class:`SynthParams`):

1. Roles alternate customer, agent, customer, ... starting with the customer; the length
   is uniform in ``[min_utterances, max_utterances]``.
2. The customer carries a latent frustration ``f`` in [0, 1], starting uniform in
   ``[0, initial_frustration_max]``.
3. Each agent (bot) turn fails with probability
   ``min(max_failure, failure_base + failure_per_frustration * f)``: frustrated customers
   ask harder questions. After a failure ``f`` rises by ``frustration_after_failure``,
   after a success it falls by ``frustration_after_success``; Gaussian drift is added.
4. Customer sentiment is drawn from ``f``: a softmax over (negative, neutral, positive)
   scores ``sharpness * (f - negative_center)``, 0, ``sharpness * (positive_center - f)``.
   Agents are neutral, or positive after some successes.
5. Handoff labels have two causes, both present: a failed agent turn is transferable with
   probability ``handoff_after_failure``; a customer turn whose frustration is at least
   ``high_frustration`` is transferable with probability ``handoff_when_frustrated``.
   Any other turn is transferable with probability ``handoff_noise``.
6. Satisfaction comes from the customer sentiment trajectory (values -1, 0, +1):
   ``(1 - last_turn_weight) * mean + last_turn_weight * last``, cut at the two thresholds.

Tokens: a fixed vocabulary of :data:`VOCAB_SIZE` ids (0 = padding, never used; 1 = unknown).
Each category of turn (agent success, agent failure, customer positive / neutral /
negative) has its own contiguous id range; an utterance draws each token from its
category's range with probability ``signal_tokens``, from a random content range with
``leak_tokens``, is unknown with ``unk_tokens``, and otherwise a shared common word. Each
utterance also gets English ``text``: the tokens' words joined by spaces, unknown tokens
rendered as a made-up word, so the raw-text path can train on the same data.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mhch.data.schema import Dialogue, Handoff, Role, Satisfaction, Sentiment, Utterance

PAD_ID = 0
UNK_ID = 1


def _words(block: str) -> list[str]:
    return block.split()


# Word lists per category, in id order. Every word is lower-case letters only, so the
# English tokeniser gives back exactly these words.
_COMMON_WORDS = _words("""
the a an and or but to of in on at for with from by about as is are was were be been it
this that these those i you we they me my your our their them us what which who when where
why how can could would should will do does did have has had not no yes if then so just
also very really there here some any all more other only same than too now well get got
make take go come see know think want need tell ask say said still again today tomorrow
yesterday week day time one two three first last next new old before after long much many
order delivery package parcel shipping courier tracking number refund return exchange size
color price discount coupon payment invoice account address item product shirt dress jacket
coat jeans trousers skirt shoes boots socks scarf hat bag lipstick foundation mascara cream
lotion serum perfume shampoo brush palette powder blush store shop seller warehouse stock
model fabric cotton wool leather material sleeve collar button zipper pocket waist length
morning evening afternoon weekend month year hour minute pair piece set box gift card phone
email message chat website app online
""")

_AGENT_SUCCESS_WORDS = _words("""
certainly sure absolutely glad happy help checked confirmed arranged shipped dispatched
processed approved updated resolved fixed booked reserved located found available ready
included covered guaranteed free complimentary expedited prioritised scheduled estimated
arriving delivered tracked registered credited reimbursed issued sent emailed link
done completed recommend suggest suitable ideal fits matches standard regular
petite plus chart measurements guide instructions steps simply click select choose
tap page menu settings option orders section system record details verified welcome
refunded replaced restocked upgraded waived
""")

_AGENT_FAILURE_WORDS = _words("""
sorry apologize apologies understand understood unclear unsure rephrase repeat clarify
confused confusing unable cannot recognise recognize question meaning sense
mean unknown error failed failure unavailable pardon oops hmm uncertain unclearly
misunderstood misunderstand lost try trying another different reword later rephrasing
keywords keyword simpler shorter specific wording phrase phrasing detect detected answer
answers match matched faq topic topics supported
rephrased misread garbled incomplete ambiguous
""")

_CUSTOMER_POSITIVE_WORDS = _words("""
great thanks thank awesome perfect lovely nice wonderful excellent good amazing fantastic
brilliant appreciate appreciated helpful quick fast smooth easy pleased satisfied love
loved like liked beautiful gorgeous comfortable soft fine cool super happily kind friendly
patient clear solved sorted works worked cheers yay brilliantly neat
delighted grateful impressed superb thrilled
""")

_CUSTOMER_NEUTRAL_WORDS = _words("""
hello hi hey please wondering check status possible
curious confirm learn trace change cancel modify update deliver ship arrive usually
normally options prefer either difference between small medium large colour black white
blue red green grey pink beige navy brown inquiry enquiry info information regarding
thinking planning interested considering deciding
""")

_CUSTOMER_NEGATIVE_WORDS = _words("""
terrible awful horrible useless ridiculous angry annoyed frustrated upset disappointed
unacceptable worst bad poor broken damaged wrong missing late delayed never nobody human
person agent manager complaint complain waste wasted stupid nonsense pointless hopeless
rubbish joke scam fraud disgusting furious hate hated slow stuck lied lying cheated
repeatedly already seriously enough stop robot bot real
pathetic incompetent outrageous fed sick
""")

# Content categories; their id ranges follow the common words, in this order.
CATEGORY_AGENT_SUCCESS = 0
CATEGORY_AGENT_FAILURE = 1
CATEGORY_CUSTOMER_POSITIVE = 2
CATEGORY_CUSTOMER_NEUTRAL = 3
CATEGORY_CUSTOMER_NEGATIVE = 4
_CATEGORY_WORDS = (
    _AGENT_SUCCESS_WORDS,
    _AGENT_FAILURE_WORDS,
    _CUSTOMER_POSITIVE_WORDS,
    _CUSTOMER_NEUTRAL_WORDS,
    _CUSTOMER_NEGATIVE_WORDS,
)
_CUSTOMER_CATEGORY = {
    Sentiment.POSITIVE: CATEGORY_CUSTOMER_POSITIVE,
    Sentiment.NEUTRAL: CATEGORY_CUSTOMER_NEUTRAL,
    Sentiment.NEGATIVE: CATEGORY_CUSTOMER_NEGATIVE,
}


def _build_vocabulary() -> tuple[list[str], tuple[range, ...], range]:
    words = ["<pad>", "<unk>"]
    common = range(len(words), len(words) + len(_COMMON_WORDS))
    words.extend(_COMMON_WORDS)
    ranges = []
    for cat_words in _CATEGORY_WORDS:
        ranges.append(range(len(words), len(words) + len(cat_words)))
        words.extend(cat_words)
    if len(set(words)) != len(words):
        dupes = sorted({w for w in words if words.count(w) > 1})
        raise RuntimeError(f"synthetic vocabulary has duplicate words: {dupes}")
    return words, tuple(ranges), common


WORDS, CATEGORY_RANGES, COMMON_RANGE = _build_vocabulary()
VOCAB_SIZE = len(WORDS)  # embedding rows a model needs (ids 0..VOCAB_SIZE-1)


class SynthParams(BaseModel):
    """The knobs of the generative story (module docstring). The defaults give about 10%
    transferable utterances and satisfaction roughly 21% / 39% / 40%."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    min_utterances: int = Field(5, ge=1)
    max_utterances: int = Field(30, ge=1)
    min_tokens: int = Field(3, ge=1, description="tokens per utterance, uniform in [min, max]")
    max_tokens: int = Field(12, ge=1)

    initial_frustration_max: float = Field(0.35, ge=0, le=1)
    failure_base: float = Field(0.08, ge=0, le=1)
    failure_per_frustration: float = Field(0.55, ge=0)
    max_failure: float = Field(0.9, ge=0, le=1)
    frustration_after_failure: float = Field(0.22, ge=0, le=1)
    frustration_after_success: float = Field(0.08, ge=0, le=1)
    frustration_noise: float = Field(0.03, ge=0, description="std of the drift per agent turn")

    sentiment_sharpness: float = Field(8.0, ge=0)
    negative_center: float = Field(0.5, ge=0, le=1)
    positive_center: float = Field(0.1, ge=0, le=1)
    agent_positive_rate: float = Field(0.25, ge=0, le=1, description="P(positive | agent success)")

    handoff_after_failure: float = Field(0.8, ge=0, le=1)
    high_frustration: float = Field(0.65, ge=0, le=1)
    handoff_when_frustrated: float = Field(0.6, ge=0, le=1)
    handoff_noise: float = Field(0.02, ge=0, le=1)

    signal_tokens: float = Field(0.35, ge=0, le=1)
    leak_tokens: float = Field(0.08, ge=0, le=1)
    unk_tokens: float = Field(0.03, ge=0, le=1)

    last_turn_weight: float = Field(0.4, ge=0, le=1)
    unsatisfied_below: float = Field(0.0)
    well_satisfied_above: float = Field(0.6)

    @model_validator(mode="after")
    def _check_ranges(self) -> SynthParams:
        if self.min_utterances > self.max_utterances:
            raise ValueError(f"min_utterances {self.min_utterances} > max_utterances {self.max_utterances}")
        if self.min_tokens > self.max_tokens:
            raise ValueError(f"min_tokens {self.min_tokens} > max_tokens {self.max_tokens}")
        if self.signal_tokens + self.leak_tokens + self.unk_tokens > 1:
            raise ValueError("signal_tokens + leak_tokens + unk_tokens must not exceed 1")
        if self.unsatisfied_below > self.well_satisfied_above:
            raise ValueError("unsatisfied_below must not exceed well_satisfied_above")
        return self


@dataclass(frozen=True)
class DialogueTrace:
    """The latent truth behind one synthetic dialogue, per utterance."""

    bot_failure: list[bool]  # agent turn failed (always False on customer turns)
    frustration: list[float]  # customer frustration when the turn was produced


_SYLLABLES = ("ka", "zo", "ri", "mu", "te", "xa", "pli", "dro", "ven", "qu", "sn", "bo")


def _unknown_word(code: int) -> str:
    """A made-up, deterministic word for an unknown token; it ends in "x", which no
    vocabulary word does, so it never collides with one."""
    parts = []
    for _ in range(3):
        parts.append(_SYLLABLES[code % len(_SYLLABLES)])
        code //= len(_SYLLABLES)
    return "".join(parts) + "x"


def _sentiment_from_frustration(f: float, draw: float, p: SynthParams) -> Sentiment:
    # Plain floats: this runs once per customer turn, where numpy's call overhead dominates.
    negative = p.sentiment_sharpness * (f - p.negative_center)
    positive = p.sentiment_sharpness * (p.positive_center - f)
    top = max(negative, 0.0, positive)
    weights = (math.exp(negative - top), math.exp(-top), math.exp(positive - top))
    threshold = draw * sum(weights)
    if threshold < weights[0]:
        return Sentiment.NEGATIVE
    if threshold < weights[0] + weights[1]:
        return Sentiment.NEUTRAL
    return Sentiment.POSITIVE


def _satisfaction(customer_sentiments: list[Sentiment], p: SynthParams) -> Satisfaction:
    values = [int(s) - 1 for s in customer_sentiments]  # negative -1, neutral 0, positive +1
    mean = sum(values) / len(values)
    score = (1 - p.last_turn_weight) * mean + p.last_turn_weight * values[-1]
    if score < p.unsatisfied_below:
        return Satisfaction.UNSATISFIED
    if score > p.well_satisfied_above:
        return Satisfaction.WELL_SATISFIED
    return Satisfaction.MET


# Token sources, indexed like CATEGORY_RANGES and then the common words and the unknown id.
_SOURCE_START = np.array([r.start for r in CATEGORY_RANGES] + [COMMON_RANGE.start, UNK_ID])
_SOURCE_SIZE = np.array([len(r) for r in CATEGORY_RANGES] + [len(COMMON_RANGE), 1])
_COMMON_SOURCE, _UNK_SOURCE = len(CATEGORY_RANGES), len(CATEGORY_RANGES) + 1


def _uniform_int(u: float, low: int, high: int) -> int:
    """An integer in [low, high] from one uniform [0, 1) draw. Generator.integers costs
    several float draws per call, and generation is dominated by per-call overhead."""
    return low + int(u * (high - low + 1))


def _utterance_tokens(
    categories: list[int], count_draws: list[float], rng: np.random.Generator, p: SynthParams
) -> list[tuple[list[int], str]]:
    """(token ids, text) of utterances of the given categories, drawn in one vectorised pass."""
    span = p.max_tokens - p.min_tokens + 1
    counts = [p.min_tokens + int(u * span) for u in count_draws]
    total = sum(counts)
    own = np.repeat(categories, counts)
    leak_draw, choice, pick_draw = rng.random((3, total))
    leak = (leak_draw * len(CATEGORY_RANGES)).astype(np.int64)

    # 0: own category, 1: leaked category, 2: unknown, 3: common word.
    cuts = [p.signal_tokens, p.signal_tokens + p.leak_tokens, p.signal_tokens + p.leak_tokens + p.unk_tokens]
    kind = np.searchsorted(cuts, choice, side="right")
    source = np.choose(kind, [own, leak, _UNK_SOURCE, _COMMON_SOURCE])
    ids = (_SOURCE_START[source] + (pick_draw * _SOURCE_SIZE[source]).astype(np.int64)).tolist()

    rows = []
    offset = 0
    for count in counts:
        row = ids[offset : offset + count]
        if UNK_ID in row:
            # The token's own draw names its made-up word, so the text stays a function of the ids' draws.
            words = [
                _unknown_word(int(pick_draw[offset + k] * (1 << 30))) if t == UNK_ID else WORDS[t]
                for k, t in enumerate(row)
            ]
        else:
            words = [WORDS[t] for t in row]
        rows.append((row, " ".join(words)))
        offset += count
    return rows


def simulate_dialogue(
    index: int, seed: int = 0, params: SynthParams | None = None
) -> tuple[Dialogue, DialogueTrace]:
    """Dialogue ``synth_{index}`` of the set drawn with ``seed``, with its latent trace."""
    if index < 0 or seed < 0:
        raise ValueError(f"index and seed must be non-negative, got index={index}, seed={seed}")
    p = params or SynthParams()
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    length_draw, start_draw = rng.random(2).tolist()
    n = _uniform_int(length_draw, p.min_utterances, p.max_utterances)
    frustration = start_draw * p.initial_frustration_max
    # Per turn: failure, label, sentiment, agent-positive, token count.
    draws = rng.random((n, 5)).tolist()
    drift = rng.normal(0.0, p.frustration_noise, size=n).tolist()

    roles, labels, sentiments, categories = [], [], [], []
    failures, levels = [], []
    for t in range(n):
        fail_draw, label_draw, sentiment_draw, positive_draw, _ = draws[t]
        levels.append(frustration)
        if t % 2 == 0:  # customer
            sentiment = _sentiment_from_frustration(frustration, sentiment_draw, p)
            frustrated = frustration >= p.high_frustration
            p_transfer = p.handoff_when_frustrated if frustrated else p.handoff_noise
            roles.append(Role.CUSTOMER)
            categories.append(_CUSTOMER_CATEGORY[sentiment])
            failures.append(False)
        else:  # agent
            p_fail = min(p.max_failure, p.failure_base + p.failure_per_frustration * frustration)
            failed = fail_draw < p_fail
            p_transfer = p.handoff_after_failure if failed else p.handoff_noise
            positive = not failed and positive_draw < p.agent_positive_rate
            sentiment = Sentiment.POSITIVE if positive else Sentiment.NEUTRAL
            roles.append(Role.AGENT)
            categories.append(CATEGORY_AGENT_FAILURE if failed else CATEGORY_AGENT_SUCCESS)
            failures.append(failed)
            step = p.frustration_after_failure if failed else -p.frustration_after_success
            frustration = min(1.0, max(0.0, frustration + step + drift[t]))
        labels.append(Handoff.TRANSFERABLE if label_draw < p_transfer else Handoff.NORMAL)
        sentiments.append(sentiment)

    token_rows = _utterance_tokens(categories, [d[4] for d in draws], rng, p)
    utterances = []
    for role, label, sentiment, (token_ids, text) in zip(roles, labels, sentiments, token_rows, strict=True):
        utterances.append(
            Utterance(role=role, token_ids=token_ids, text=text, label=label, sentiment=sentiment)
        )
    customer_sentiments = [s for s, r in zip(sentiments, roles, strict=True) if r is Role.CUSTOMER]
    dialogue = Dialogue(
        id=f"synth_{index}", utterances=utterances, satisfaction=_satisfaction(customer_sentiments, p)
    )
    return dialogue, DialogueTrace(bot_failure=failures, frustration=levels)


def iter_dialogues(n: int, seed: int = 0, *, start: int = 0, **params: object) -> Iterator[Dialogue]:
    """Stream dialogues ``start .. start + n - 1`` one at a time (bounded memory)."""
    if n < 0 or start < 0:
        raise ValueError(f"n and start must be non-negative, got n={n}, start={start}")
    p = SynthParams(**params)
    for index in range(start, start + n):
        yield simulate_dialogue(index, seed, p)[0]


def generate_dialogues(n: int, seed: int = 0, **params: Any) -> list[Dialogue]:
    """``n`` synthetic dialogues ``synth_0 .. synth_{n-1}`` as a list. ``params`` go on to
    ``iter_dialogues`` (``start`` or SynthParams fields, which pydantic validates)."""
    return list(iter_dialogues(n, seed, **params))

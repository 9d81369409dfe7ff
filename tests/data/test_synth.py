"""Synthetic dialogues: reproducibility, format, the causal structure, streaming."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from mhch.data.readers.jsonl import iter_jsonl, write_jsonl
from mhch.data.schema import Handoff, Role, Sentiment
from mhch.data.synth import (
    CATEGORY_AGENT_FAILURE,
    CATEGORY_CUSTOMER_NEGATIVE,
    CATEGORY_RANGES,
    COMMON_RANGE,
    UNK_ID,
    VOCAB_SIZE,
    WORDS,
    SynthParams,
    generate_dialogues,
    iter_dialogues,
    simulate_dialogue,
)
from mhch.text.tokenize import tokenize_english


@pytest.fixture(scope="module")
def simulated():
    """1500 dialogues with their latent traces (about half a second)."""
    params = SynthParams()
    return [simulate_dialogue(i, seed=1, params=params) for i in range(1500)]


def test_same_seed_same_dialogues_other_seed_differs():
    a = generate_dialogues(30, seed=5)
    assert a == generate_dialogues(30, seed=5)
    b = generate_dialogues(30, seed=6)
    assert [d.utterances for d in a] != [d.utterances for d in b]
    assert [d.id for d in a] == [f"synth_{i}" for i in range(30)]


def test_dialogue_depends_only_on_seed_and_index():
    batch = generate_dialogues(40, seed=2)
    assert simulate_dialogue(17, seed=2)[0] == batch[17]
    assert list(iter_dialogues(10, seed=2, start=30)) == batch[30:]
    # a bigger batch does not change the earlier dialogues
    assert generate_dialogues(60, seed=2)[:40] == batch


def test_dialogue_format(simulated):
    lengths = set()
    for d, trace in simulated[:300]:
        lengths.add(len(d))
        assert 5 <= len(d) <= 30
        assert [u.role for u in d.utterances] == [Role.CUSTOMER, Role.AGENT] * (len(d) // 2) + [
            Role.CUSTOMER
        ] * (len(d) % 2)
        assert d.satisfaction is not None
        assert len(trace.bot_failure) == len(trace.frustration) == len(d)
        for u in d.utterances:
            assert u.label is not None and u.sentiment is not None
            assert u.token_ids and all(1 <= t < VOCAB_SIZE for t in u.token_ids)  # 0 (pad) never used
            # the text is the tokens' words: the English tokeniser gives one word per token
            words = tokenize_english(u.text)
            assert len(words) == len(u.token_ids)
            for t, w in zip(u.token_ids, words, strict=True):
                if t == UNK_ID:
                    assert w not in WORDS  # a made-up out-of-vocabulary word
                else:
                    assert w == WORDS[t]
    assert min(lengths) == 5 and max(lengths) == 30  # the whole length range is used


def test_vocabulary_ranges():
    assert 450 <= VOCAB_SIZE <= 550
    assert len(set(WORDS)) == len(WORDS) == VOCAB_SIZE
    ids = [set(r) for r in CATEGORY_RANGES] + [set(COMMON_RANGE)]
    assert sum(len(s) for s in ids) == VOCAB_SIZE - 2  # all but pad and unk, no overlap
    assert set().union(*ids) == set(range(2, VOCAB_SIZE))


def _share_in(tokens: list[list[int]], id_range: range) -> float:
    flat = [t for row in tokens for t in row]
    return sum(t in id_range for t in flat) / len(flat)


def test_failures_cause_transfers(simulated):
    on_failure, on_success = [], []
    for d, trace in simulated:
        for u, failed in zip(d.utterances, trace.bot_failure, strict=True):
            if u.role is Role.AGENT:
                (on_failure if failed else on_success).append(u.label is Handoff.TRANSFERABLE)
    # defaults: 0.8 after a failure, 0.02 noise otherwise
    assert len(on_failure) > 1000
    assert np.mean(on_failure) > 0.7
    assert np.mean(on_success) < 0.04
    assert np.mean(on_failure) > 15 * np.mean(on_success)


def test_frustration_causes_transfers_and_negative_sentiment(simulated):
    high, low, neg_high, neg_low = [], [], [], []
    threshold = SynthParams().high_frustration
    for d, trace in simulated:
        for u, f in zip(d.utterances, trace.frustration, strict=True):
            if u.role is Role.CUSTOMER:
                is_transfer = u.label is Handoff.TRANSFERABLE
                is_negative = u.sentiment is Sentiment.NEGATIVE
                (high if f >= threshold else low).append(is_transfer)
                (neg_high if f >= threshold else neg_low).append(is_negative)
    assert len(high) > 500
    assert np.mean(high) > 0.5  # 0.6 when frustrated
    assert np.mean(low) < 0.04  # 0.02 noise
    assert np.mean(neg_high) > 0.5 > 0.2 > np.mean(neg_low)


def test_frustration_dynamics(simulated):
    after_failure, after_success, fail_when_calm, fail_when_frustrated = [], [], [], []
    for _, trace in simulated:
        f = trace.frustration
        for t in range(1, len(f) - 1, 2):  # agent turns; f[t + 1] is after the turn
            (after_failure if trace.bot_failure[t] else after_success).append(f[t + 1] - f[t])
            if f[t] < 0.2:
                fail_when_calm.append(trace.bot_failure[t])
            elif f[t] >= 0.5:
                fail_when_frustrated.append(trace.bot_failure[t])
    assert np.mean(after_failure) > 0.15  # +0.22, clipped at 1
    assert np.mean(after_success) < -0.03  # -0.08, clipped at 0
    # failure probability 0.08 + 0.55 f: below 0.19 when calm, at least 0.355 when frustrated
    assert np.mean(fail_when_frustrated) > 2 * np.mean(fail_when_calm)


def test_satisfaction_falls_with_failures(simulated):
    by_failures: dict[str, list[int]] = {"none": [], "many": []}
    for d, trace in simulated:
        n_failures = sum(trace.bot_failure)
        if n_failures == 0:
            by_failures["none"].append(int(d.satisfaction))
        elif n_failures >= 3:
            by_failures["many"].append(int(d.satisfaction))
    assert len(by_failures["many"]) > 100
    assert np.mean(by_failures["none"]) - np.mean(by_failures["many"]) > 0.8
    counts = np.bincount([int(d.satisfaction) for d, _ in simulated], minlength=3)
    assert counts.min() > 0.1 * len(simulated)  # all three classes well represented


def test_tokens_carry_a_noisy_signal(simulated):
    failure_turns, success_turns, negative_turns, other_customer = [], [], [], []
    for d, trace in simulated:
        for u, failed in zip(d.utterances, trace.bot_failure, strict=True):
            if u.role is Role.AGENT:
                (failure_turns if failed else success_turns).append(u.token_ids)
            else:
                (negative_turns if u.sentiment is Sentiment.NEGATIVE else other_customer).append(u.token_ids)
    failure_range = CATEGORY_RANGES[CATEGORY_AGENT_FAILURE]
    negative_range = CATEGORY_RANGES[CATEGORY_CUSTOMER_NEGATIVE]
    # share = signal 0.35 + leak 0.08 / 5 categories = 0.366 for its own turns; 0.016 for others
    assert 0.3 < _share_in(failure_turns, failure_range) < 0.45
    assert _share_in(success_turns, failure_range) < 0.04
    assert 0.3 < _share_in(negative_turns, negative_range) < 0.45
    assert _share_in(other_customer, negative_range) < 0.04
    # not trivial: a fair share of failure turns hold no failure token at all
    without = np.mean([not any(t in failure_range for t in row) for row in failure_turns])
    assert 0.05 < without < 0.4


def test_params_change_the_story():
    # a bot that never fails and calm customers: frustration stays near 0, so nothing transfers
    calm = generate_dialogues(
        200,
        seed=3,
        failure_base=0.0,
        failure_per_frustration=0.0,
        handoff_noise=0.0,
        initial_frustration_max=0.0,
    )
    labels = [u.label for d in calm for u in d.utterances]
    assert Handoff.TRANSFERABLE not in labels
    failing = generate_dialogues(200, seed=3, failure_base=0.9, max_failure=0.9)
    rate = np.mean([u.label is Handoff.TRANSFERABLE for d in failing for u in d.utterances])
    assert rate > 0.5


def test_bad_params_are_clear_errors():
    with pytest.raises(ValueError, match="no_such_knob"):
        generate_dialogues(1, no_such_knob=3)
    with pytest.raises(ValueError, match="min_utterances 9 > max_utterances 4"):
        generate_dialogues(1, min_utterances=9, max_utterances=4)
    with pytest.raises(ValueError, match="handoff_noise"):
        SynthParams(handoff_noise=1.5)
    with pytest.raises(ValueError, match="non-negative"):
        list(iter_dialogues(-1))


def test_streaming_is_lazy_and_memory_bounded(tmp_path):
    # asking for a trillion dialogues costs nothing until they are consumed
    first = next(iter_dialogues(10**12, seed=4))
    assert first.id == "synth_0"

    def peak_bytes(make) -> int:
        tracemalloc.start()
        write_jsonl(make(), tmp_path / "peak.jsonl")
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        return peak

    peak_bytes(lambda: iter_dialogues(5, seed=4))  # warm-up: first-call allocations
    small = peak_bytes(lambda: iter_dialogues(10, seed=4))
    large = peak_bytes(lambda: iter_dialogues(100, seed=4))
    listed = peak_bytes(lambda: generate_dialogues(100, seed=4))
    assert large < 1.5 * small + 50_000  # ten times the dialogues, not ten times the memory
    assert listed > 4 * large  # the check can tell: holding the dialogues would show


@pytest.mark.slow
def test_stream_20k_dialogues_to_file(tmp_path):
    path = tmp_path / "synth.jsonl"
    began = time.process_time()  # CPU time: robust to other jobs on the machine
    written = write_jsonl(iter_dialogues(20_000, seed=11), path)
    cpu_seconds = time.process_time() - began
    assert written == 20_000
    assert cpu_seconds < 30  # about 0.4 ms a dialogue (generation + JSON), ~8 s
    count = 0
    for i, d in enumerate(iter_jsonl(path)):
        assert d.id == f"synth_{i}"
        count += 1
        if i in (0, 12_345, 19_999):
            assert d == simulate_dialogue(i, seed=11)[0]
    assert count == 20_000

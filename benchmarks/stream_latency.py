"""Per-utterance latency of the streaming HandoffPredictor against re-encoding the dialogue.

    python benchmarks/stream_latency.py --run RUN [--conversations 20] [--length 30]
    python benchmarks/stream_latency.py --demo     # trains a tiny causal DAMI on the fixture first
    python benchmarks/stream_latency.py --model dami --dataset clothing [--params JSON] [--profile]
    python benchmarks/stream_latency.py --model dami --dataset clothing --past-slots 30

``--past-slots K`` (with ``--model``) times the live step past the model's slot count N instead:
each conversation is N + K utterances (the test dialogues' utterances one after another), the
first N streamed untimed, the next K each scored on the window of its last N utterances as
``HandoffPredictor`` does (docs/design/general.md D1): from the kept utterance encodings plus the
new utterance's where the model has them (``MHCHModel.encode_utterances``; the first step past N
takes them from the stream state, ``stream_encodings``, or else encodes its whole window), else by
re-encoding the window (a checkout from before the encodings); checked against the offline
``predict_dialogues`` of the whole conversation.

``--model`` times the model step alone on a freshly built model of the documented sizes (weights
random: latency does not depend on them) over real test dialogues of ``--dataset``
(MHCH_DATA_DIR), see :func:`model_step_report`; it uses only init_stream / stream_step, so the
same script measures an older checkout (PYTHONPATH) for a before/after comparison.

For each conversation (utterances cycled from tests/fixtures/raw_dialogues.jsonl, or random
token ids for id-trained runs) and each position t it times, in eval mode on CPU:
  stream     collate the new utterance + model.stream_step (the predictor's model work)
  re-encode  collate utterances 1..t + a full forward pass (what a service without
             streaming state would do for the same decision; text preparation not counted)
  end-to-end HandoffPredictor.add_utterance (text preparation, locking, bookkeeping included)
and checks that the streamed probability equals the re-encoded one. It prints medians per
position bucket (streaming should stay flat while re-encoding grows with t) and overall
p50 / p99.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mhch.data.batching import collate
from mhch.data.schema import Dialogue, Role

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "raw_dialogues.jsonl"


def train_demo_run(directory: Path) -> Path:
    from mhch.training.config import RunConfig
    from mhch.training.trainer import train_run

    run_dir = directory / "demo-dami"
    config = RunConfig(
        model="dami",
        data=str(FIXTURE),
        epochs=1,
        n_folds=3,
        text={"min_count": 1},
        model_params={"embedding_dim": 32, "rnn_dim": 32, "dense_dim": 32, "mode": "causal"},
    )
    train_run(config, run_dir, progress=False)
    return run_dir


def fixture_turns() -> list[tuple[Role, str]]:
    roles = {"c2b": Role.CUSTOMER, "b2c": Role.AGENT}
    return [
        (roles[t["role"]], t["content"])
        for line in FIXTURE.read_text(encoding="utf-8").splitlines()
        for t in json.loads(line)["session"]
    ]


def _percentiles(values: list[float]) -> dict[str, float]:
    ms = 1000.0
    return {q: round(float(np.percentile(values, p)) * ms, 3) for q, p in (("p50", 50), ("p99", 99))}


def _fresh_model(args: argparse.Namespace) -> tuple[torch.nn.Module, list[Dialogue]]:
    """A freshly initialised ``--model`` (seed 0, eval mode) sized for ``--dataset``, and that
    dataset's test dialogues; the time of a step does not depend on the weights."""
    import os

    from mhch.catalog import DataInfo, build_model
    from mhch.data.registry import load_dataset

    data = load_dataset(args.dataset, Path(os.environ.get("MHCH_DATA_DIR", "data")))
    dialogues = data.parts["test"]
    first = dialogues[0].utterances[0].features
    info = DataInfo(
        vocab_size=data.vocab_size,
        embeddings=data.embeddings,
        has_term_frequency="tf" in first,
        has_pos="pos" in first,
        has_sentiment_score="sentiment_score" in first,
    )
    torch.manual_seed(0)
    model, _ = build_model(args.model, json.loads(args.params), info)
    model.eval()
    return model, list(dialogues)


def _warm_kernels(model: torch.nn.Module, dialogues: list[Dialogue]) -> None:
    """What the service's start-up does (``HandoffPredictor.warm_up``): one utterance of every
    token length through the stream. A checkout from before mhch.serving.warmup gets the same
    lengths from the test dialogues, so before/after comparisons warm alike."""
    features = dialogues[0].utterances[0].features.keys()
    try:
        from mhch.serving.warmup import warm_stream_kernels
    except ImportError:
        truncation = model.truncation
        by_length = {len(u.token_ids or []): u for d in dialogues for u in d.utterances}
        with torch.no_grad():
            for u in by_length.values():
                model.stream_step(model.init_stream(), collate([Dialogue("w", [u])], truncation))
        return
    warm_stream_kernels(model, model.truncation, features)


def model_step_report(args: argparse.Namespace) -> dict:
    """Per-utterance ``collate`` and ``stream_step`` times of one model on real dialogues.

    Every utterance of the first ``--conversations`` test dialogues (up to the model's slots) is
    streamed, after ``--warm-up`` untimed conversations; the streamed handoff probabilities are
    checked against one offline forward of each dialogue.
    """
    model, dialogues = _fresh_model(args)
    truncation = model.truncation
    if not args.cold_kernels:
        _warm_kernels(model, dialogues)
    steps: list[float] = []
    step_cpu: list[float] = []
    collates: list[float] = []
    max_diff = 0.0
    picked = dialogues[: args.warm_up + args.conversations]
    with torch.no_grad():
        for c, dialogue in enumerate(picked):
            utterances = dialogue.utterances[: truncation.max_utterances]
            offline = model(collate([Dialogue("o", utterances)], truncation)).handoff_probs[0]
            state = model.init_stream()
            for t, u in enumerate(utterances):
                start = time.perf_counter()
                batch = collate([Dialogue("s", [u])], truncation)
                middle, cpu = time.perf_counter(), time.thread_time()
                output, state = model.stream_step(state, batch)
                end, cpu_end = time.perf_counter(), time.thread_time()
                if c >= args.warm_up:
                    collates.append(middle - start)
                    steps.append(end - middle)
                    step_cpu.append(cpu_end - cpu)
                diff = float((output.handoff_probs[0, 0] - offline[t]).abs().max())
                max_diff = max(max_diff, diff)
        if args.profile:
            _profile_one_conversation(model, picked[-1].utterances[: truncation.max_utterances], truncation)
    return {
        "model": args.model,
        "params": json.loads(args.params),
        "dataset": args.dataset,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "utterances": len(steps),
        "max_abs_diff_stream_vs_offline": max_diff,
        "stream_step_ms": _percentiles(steps),
        # this thread's CPU time: what the step costs without the waits a loaded machine adds
        "stream_step_cpu_ms": _percentiles(step_cpu),
        "collate_ms": _percentiles(collates),
        "collate_plus_step_ms": _percentiles([a + b for a, b in zip(steps, collates, strict=True)]),
    }


def window_step_report(args: argparse.Namespace) -> dict:
    """Per-utterance time of the windowed live step past the slot count (``--past-slots``)."""
    from mhch.serving.batch import predict_dialogues, window_output
    from mhch.serving.decisions import decisions_at_last

    try:  # the predictor's window step: each utterance encoded once (MHCHModel.encode_utterances)
        from mhch.serving.batch import encode_each
    except ImportError:
        encode_each = None

    model, test_dialogues = _fresh_model(args)
    truncation = model.truncation
    n = truncation.max_utterances
    if not model.is_causal or n is None:
        raise SystemExit(f"{args.model}: --past-slots needs a causal model with a slot count")
    pool = [u for d in test_dialogues for u in d.utterances]
    length = n + args.past_slots
    steps: list[float] = []
    step_cpu: list[float] = []
    later: list[float] = []  # every step but a conversation's first past N (which encodes its window)
    max_diff = 0.0
    with torch.no_grad():
        for c in range(args.warm_up + args.conversations):
            start_at = (c * length) % max(1, len(pool) - length)
            conversation = pool[start_at : start_at + length]
            offline = predict_dialogues(model, [Dialogue("o", conversation)], truncation, 0.5)[0]
            kept = None  # the window's utterance encodings, as the predictor keeps them
            if hasattr(model, "stream_encodings"):  # the first N streamed (untimed): their state's
                state = model.init_stream()
                for u in conversation[:n]:
                    _, state = model.stream_step(state, collate([Dialogue("s", [u])], truncation))
                kept = model.stream_encodings(state)
            for t in range(n, length):
                window = conversation[t - n + 1 : t + 1]
                begin, cpu = time.perf_counter(), time.thread_time()
                if encode_each is None:  # a checkout from before the encodings: re-encode all
                    output = window_output(model, [window], truncation)
                else:
                    fresh = encode_each(model, window if kept is None else window[-1:], truncation)
                    kept = None if fresh is None else fresh if kept is None else torch.cat([kept[1:], fresh])
                    output = window_output(model, [window], truncation, None if kept is None else [kept])
                decision = decisions_at_last(output, 1, n - 1, [window[-1].role], 0.5, [t])[0]
                end, cpu_end = time.perf_counter(), time.thread_time()
                if c >= args.warm_up:
                    steps.append(end - begin)
                    step_cpu.append(cpu_end - cpu)
                    if t > n:
                        later.append(end - begin)
                max_diff = max(max_diff, abs(decision.probability - offline[t].probability))
    return {
        "model": args.model,
        "params": json.loads(args.params),
        "dataset": args.dataset,
        "slots": n,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "utterances_past_slots": len(steps),
        "max_abs_diff_live_vs_offline": max_diff,
        "window_step_ms": _percentiles(steps),
        "window_step_cpu_ms": _percentiles(step_cpu),
        "window_step_after_the_first_ms": _percentiles(later),
    }


def _profile_one_conversation(model: torch.nn.Module, utterances: list, truncation) -> None:
    """torch.profiler table of the stream steps of one conversation (operator self time)."""
    from torch.profiler import ProfilerActivity, profile

    batches = [collate([Dialogue("p", [u])], truncation) for u in utterances]
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        state = model.init_stream()
        for batch in batches:
            _, state = model.stream_step(state, batch)
    print(f"profile: {len(batches)} stream steps")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", type=Path, help="run directory of a causal model")
    source.add_argument("--demo", action="store_true", help="train a tiny causal DAMI on the fixture first")
    source.add_argument("--model", help="time the model step of a fresh model of this name (real data)")
    parser.add_argument("--dataset", default="clothing", help="with --model: dataset of the dialogues")
    parser.add_argument("--params", default="{}", help="with --model: model parameters as JSON")
    parser.add_argument("--warm-up", type=int, default=2, help="with --model: untimed conversations")
    parser.add_argument("--profile", action="store_true", help="with --model: print a torch.profiler table")
    parser.add_argument(
        "--cold-kernels",
        action="store_true",
        help="with --model: skip the service's kernel warm-up (every utterance length once)",
    )
    parser.add_argument("--conversations", type=int, default=20)
    parser.add_argument(
        "--length", type=int, default=30, help="utterances per conversation (capped by the model)"
    )
    parser.add_argument(
        "--past-slots", type=int, default=0, help="with --model: time K windowed steps past the slot count"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.model and args.past_slots > 0:
        report = window_step_report(args)
        if args.json:
            print(json.dumps(report))
            return
        print(f"{report['model']} {json.dumps(report['params'])} on {report['dataset']}: "
              f"{report['utterances_past_slots']} utterances past its {report['slots']} slots, "
              f"{report['threads']} thread(s), torch {report['torch']}, load {report['load_average']}; "
              f"max |live - offline| = {report['max_abs_diff_live_vs_offline']:.2e}")  # fmt: skip
        for name in ("window_step_ms", "window_step_cpu_ms"):
            print(f"{name:>22}: p50 {report[name]['p50']:.3f} ms, p99 {report[name]['p99']:.3f} ms")
        return
    if args.model:
        report = model_step_report(args)
        if args.json:
            print(json.dumps(report))
            return
        print(f"{report['model']} {json.dumps(report['params'])} on {report['dataset']}: "
              f"{report['utterances']} utterances, {report['threads']} thread(s), torch {report['torch']}, "
              f"load {report['load_average']}; max |stream - offline| = "
              f"{report['max_abs_diff_stream_vs_offline']:.2e}")  # fmt: skip
        for name in ("stream_step_ms", "stream_step_cpu_ms", "collate_ms", "collate_plus_step_ms"):
            print(f"{name:>22}: p50 {report[name]['p50']:.3f} ms, p99 {report[name]['p99']:.3f} ms")
        return

    from mhch.serving.predictor import HandoffPredictor

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = train_demo_run(Path(tmp)) if args.demo else args.run
        predictor = HandoffPredictor(run_dir)
    predictor.warm_up()
    model, truncation = predictor.model, predictor.truncation
    # Within the slots: past them a step is windowed (measured by --model ... --past-slots).
    length = min(args.length, truncation.max_utterances or predictor.max_utterances)
    turns = fixture_turns()
    rng = np.random.default_rng(0)
    required = predictor.describe()["required_features"]

    def next_utterance(c: int, t: int) -> dict:
        role, text = turns[(c * 11 + t) % len(turns)]
        if predictor.vocab is not None:
            return {"role": role, "text": text}
        ids = rng.integers(1, predictor.vocab_size, 10).tolist()
        neutral = {"tf": [0.5] * len(ids), "pos": [3] * len(ids), "sentiment_score": 0.5}
        features = {name: neutral[name] for name in required}
        return {"role": role, "token_ids": ids, "features": features}

    stream = np.zeros((args.conversations, length))
    reencode = np.zeros((args.conversations, length))
    end_to_end = np.zeros((args.conversations, length))
    max_diff = 0.0
    with torch.no_grad():
        for c in range(args.conversations):
            state = model.init_stream()
            prefix = []
            for t in range(length):
                item = next_utterance(c, t)
                utterance = predictor.make_utterance(item["role"], item.get("text"), item.get("token_ids"),
                                                     item.get("features"))  # fmt: skip
                prefix.append(utterance)

                start = time.perf_counter()
                output, state = model.stream_step(state, collate([Dialogue("s", [utterance])], truncation))
                stream[c, t] = time.perf_counter() - start

                start = time.perf_counter()
                full = model(collate([Dialogue("r", list(prefix))], truncation))
                reencode[c, t] = time.perf_counter() - start
                diff = abs(float(output.transfer_probability[0, 0]) - float(full.transfer_probability[0, t]))
                max_diff = max(max_diff, diff)

                start = time.perf_counter()
                predictor.add_utterance(f"bench-{c}", item["role"], item.get("text"), item.get("token_ids"),
                                        item.get("features"))  # fmt: skip
                end_to_end[c, t] = time.perf_counter() - start

    ms = 1000.0
    buckets = [(lo, min(lo + 5, length)) for lo in range(0, length, 5)]
    report = {
        "model": predictor.model_name,
        "mode": predictor.mode,
        "conversations": args.conversations,
        "length": length,
        "threads": args.threads,
        "max_abs_diff_stream_vs_reencode": max_diff,
        "by_position_median_ms": [
            {
                "positions": f"{lo + 1}-{hi}",
                "stream": round(float(np.median(stream[:, lo:hi])) * ms, 3),
                "reencode": round(float(np.median(reencode[:, lo:hi])) * ms, 3),
                "end_to_end": round(float(np.median(end_to_end[:, lo:hi])) * ms, 3),
            }
            for lo, hi in buckets
        ],
        "overall_ms": {
            name: {
                "p50": round(float(np.percentile(values, 50)) * ms, 3),
                "p99": round(float(np.percentile(values, 99)) * ms, 3),
            }
            for name, values in (("stream", stream), ("reencode", reencode), ("end_to_end", end_to_end))
        },
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{report['model']} ({report['mode']}), {args.conversations} conversations x {length} utterances, "
          f"{args.threads} thread(s); max |stream - re-encode| = {max_diff:.2e}")  # fmt: skip
    print(f"{'positions':>10} {'stream ms':>10} {'re-encode ms':>13} {'end-to-end ms':>14}")
    for row in report["by_position_median_ms"]:
        cells = f"{row['stream']:>10.3f} {row['reencode']:>13.3f} {row['end_to_end']:>14.3f}"
        print(f"{row['positions']:>10} {cells}")
    for name, stats in report["overall_ms"].items():
        print(f"{name:>10}: p50 {stats['p50']:.3f} ms, p99 {stats['p99']:.3f} ms")


if __name__ == "__main__":
    main()

"""Does ``torch.compile`` speed up a model's live stream step on this CPU?

    MHCH_DATA_DIR=../shared/data OMP_NUM_THREADS=1 python benchmarks/stream_compile.py \
        --model rssn --params '{"mode": "causal"}' --dataset makeup2 [--conversations 20] [--rounds 2]
        [--compile-conversations 4]

Builds a fresh model of the documented sizes (as ``stream_latency.py --model``), warms its
kernels as the service does, compiles ``model.stream_step`` (inductor, dynamic shapes: the
cached history grows by one row per step), then streams the same test dialogues through the
eager and the compiled step, alternating which goes first per conversation so that this
machine's drift hits both alike. Prints the compile time, p50 / p90 / p99 per step of each, and
the largest difference between their handoff probabilities. Where no compiler is available the
compiled side fails; the error is printed and only the eager side is timed.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
from stream_latency import _fresh_model, _warm_kernels

from mhch.data.batching import collate
from mhch.data.schema import Dialogue


def _stream(model: torch.nn.Module, step, dialogue: Dialogue, times: list[float] | None) -> torch.Tensor:
    truncation = model.truncation
    state, probs = model.init_stream(), []
    for utterance in dialogue.utterances[: truncation.max_utterances]:
        batch = collate([Dialogue("s", [utterance])], truncation)
        start = time.perf_counter()
        output, state = step(state, batch)
        if times is not None:
            times.append(time.perf_counter() - start)
        probs.append(output.handoff_probs[0, 0])
    return torch.stack(probs)


def _summary(times: list[float]) -> dict[str, float]:
    ms = np.array(times) * 1000.0
    return {f"p{q}": round(float(np.percentile(ms, q)), 3) for q in (50, 90, 99)}


def _first_line(exc: Exception) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", required=True)
    parser.add_argument("--params", default="{}")
    parser.add_argument("--dataset", default="clothing")
    parser.add_argument("--conversations", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2, help="passes over the conversations")
    parser.add_argument("--compile-conversations", type=int, default=4, help="untimed, to compile on")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.compile_conversations < 1:
        parser.error("--compile-conversations must be >= 1")
    torch.set_num_threads(args.threads)
    model, dialogues = _fresh_model(args)
    _warm_kernels(model, dialogues)
    picked = dialogues[: args.conversations]
    # the cached history's length is a dynamic dimension; every step length recompiles otherwise
    # (recompile_limit is the newer name of cache_size_limit)
    config = torch._dynamo.config
    setattr(config, "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit", 64)
    compiled = torch.compile(model.stream_step, dynamic=True)
    report: dict = {"model": args.model, "params": json.loads(args.params), "torch": torch.__version__}
    error = None
    with torch.no_grad():
        start = time.perf_counter()
        try:
            for dialogue in dialogues[-args.compile_conversations :]:  # compile on other conversations
                _stream(model, compiled, dialogue, None)
        except Exception as exc:  # noqa: BLE001 - any compiler failure: report it, time eager only
            error = _first_line(exc)
        report["compile_s"] = round(time.perf_counter() - start, 1)
        sides = {"eager": model.stream_step} if error else {"eager": model.stream_step, "compiled": compiled}
        times: dict[str, list[float]] = {name: [] for name in sides}
        worst = 0.0
        for r in range(args.rounds):
            for i, dialogue in enumerate(picked):
                order = list(sides) if (i + r) % 2 == 0 else list(reversed(sides))
                try:
                    probs = {name: _stream(model, sides[name], dialogue, times[name]) for name in order}
                except Exception as exc:  # noqa: BLE001 - a recompile failing mid-series
                    error, sides = _first_line(exc), {"eager": model.stream_step}
                    continue
                if "compiled" in probs:
                    worst = max(worst, float((probs["compiled"] - probs["eager"]).abs().max()))
    report.update({name: _summary(t) for name, t in times.items() if t})
    report["steps_each"] = len(times["eager"])
    report["max_abs_diff_compiled_vs_eager"] = worst
    report["compile_error"] = error
    report["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(report))


if __name__ == "__main__":
    main()

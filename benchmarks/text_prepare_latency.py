"""Per-utterance cost of preparing live raw text, everything against only what a model reads.

    python benchmarks/text_prepare_latency.py [--data tests/fixtures/raw_dialogues.jsonl] [--repeats 5]

Builds a vocabulary on the data's fold-0 training part (3 folds) as a raw-text run does, then
times ``mhch.text.prepare.prepare_utterance`` on every utterance of the file, ``--repeats``
times, after one untimed pass (jieba's dictionary, SnowNLP's model), in three settings:

  all          every saved feature and the sentiment label (what the service did before)
  dami         tf, pos and sentiment_score, no label (a DAMI reading all three)
  no-features  token ids only, no label (RSSN, CEM-RSSN, logreg and the baselines)

and prints p50 / p99 per utterance in ms.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from mhch.data.registry import load_dataset
from mhch.data.schema import Role, Utterance
from mhch.data.splits import make_split
from mhch.text import prepare_text_split
from mhch.text.prepare import prepare_utterance

FIXTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "raw_dialogues.jsonl"

SETTINGS: dict[str, dict[str, object]] = {
    "all": {},
    "dami": {"features": ("tf", "pos", "sentiment_score"), "sentiment_labels": False},
    "no-features": {"features": (), "sentiment_labels": False},
}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=FIXTURE, help="raw-text dialogue file")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    data = load_dataset(args.data)
    _, vocab = prepare_text_split(make_split(data, fold=0, n_folds=3), {"min_count": 1})
    texts = [u.text for d in data.all_dialogues() for u in d.utterances if u.text is not None]
    for name, options in SETTINGS.items():
        for text in texts:  # untimed: lazy resources
            prepare_utterance(Utterance(role=Role.CUSTOMER, text=text), vocab, **options)  # type: ignore[arg-type]
        times = []
        for _ in range(args.repeats):
            for text in texts:
                start = time.perf_counter()
                prepare_utterance(Utterance(role=Role.CUSTOMER, text=text), vocab, **options)  # type: ignore[arg-type]
                times.append(time.perf_counter() - start)
        ms = np.array(times) * 1e3
        p50, p99 = np.median(ms), np.percentile(ms, 99)
        print(f"{name:12s} p50 {p50:.3f} ms  p99 {p99:.3f} ms  ({len(ms)} utterances)")


if __name__ == "__main__":
    main()

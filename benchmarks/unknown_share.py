"""How many tokens a raw-text vocabulary leaves unknown, in its own domain and outside it:

    MHCH_DATA_DIR=../shared/data python benchmarks/unknown_share.py [--train SGD]

Builds the vocabulary as ``mhch train`` does (default ``--text`` options, so min_count 2) on the
first 80% of one USS corpus's dialogues, then prints the share of tokens mapped to ``<unk>`` in
that training part, in the held-out 20%, in the other USS corpora (English, other domains) and
in two Chinese customer-service turns (another language). ``mhch predict`` notes the share when
it passes :data:`mhch.serving.batch.UNKNOWN_SHARE_NOTE`; these numbers are where that line sits.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from mhch.data.registry import resolve_data_dir
from mhch.data.schema import Dialogue, Role, Utterance
from mhch.serving.batch import unknown_tokens
from mhch.text.prepare import apply_text, prepare_text_split

USS_CORPORA = ("SGD", "MWOZ", "ReDial", "CCPE")
CHINESE = ["你好，我想问一下这个口红什么时候发货？", "亲，今天下单明天就会发货哦"]


@dataclass
class _Split:  # what prepare_text_split reads
    train: list[Dialogue]
    validation: list[Dialogue]
    test: list[Dialogue]


def read_uss(name: str) -> list[Dialogue]:
    """Dialogues of ``uss/NAME.txt`` (``ROLE<TAB>text<TAB>act<TAB>scores`` lines, blank-line
    separated); only roles and text, which is all a vocabulary needs."""
    dialogues: list[Dialogue] = []
    turns: list[Utterance] = []
    path = resolve_data_dir() / "uss" / f"{name}.txt"
    for line in [*path.read_text(encoding="utf-8").splitlines(), ""]:
        fields = line.split("\t")
        if len(fields) >= 2:
            role = Role.CUSTOMER if fields[0] == "USER" else Role.AGENT
            turns.append(Utterance(role, text=fields[1]))
        elif turns:
            dialogues.append(Dialogue(f"{name}-{len(dialogues)}", turns))
            turns = []
    return dialogues


def _share(dialogues: list[Dialogue]) -> str:
    unknown, total = unknown_tokens(dialogues)
    return f"{100 * unknown / total:5.1f}% of {total} tokens"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--train", default="SGD", choices=USS_CORPORA, help="corpus the vocabulary is built on"
    )
    args = parser.parse_args()
    corpus = read_uss(args.train)
    cut = int(len(corpus) * 0.8)
    split, vocab = prepare_text_split(_Split(corpus[:cut], corpus[cut:], corpus[cut:]), None)
    print(f"vocabulary of {args.train}'s first {cut} dialogues: {len(vocab)} ids")
    print(f"{args.train + ' (training part)':<24} {_share(split.train)}")
    print(f"{args.train + ' (held-out part)':<24} {_share(split.test)}")
    for other in USS_CORPORA:
        if other != args.train:
            print(f"{other:<24} {_share(apply_text(read_uss(other), vocab, sentiment_labels=False))}")
    turns = [Utterance(Role.CUSTOMER, text=CHINESE[0]), Utterance(Role.AGENT, text=CHINESE[1])]
    chinese = [Dialogue("zh", turns)]
    print(f"{'Chinese':<24} {_share(apply_text(chinese, vocab, sentiment_labels=False))}")


if __name__ == "__main__":
    main()

"""Which rows of a fold's word vectors are trained, and which of the fold's tokens they cover:

    MHCH_DATA_DIR=../shared/data python benchmarks/vector_coverage.py makeup2 --fold 0 \
        PLAIN.npy [WITH_EXTRA.npy]

``dataset`` in place of a file reads the vectors the dataset ships (clothing's).

For each vectors file (``mhch embeddings train`` writes them): its trained (nonzero) rows, their
median and 90th-percentile norm, and the share of the fold's validation and test tokens whose id
has a trained row. Given a second file (say, trained with ``--extra-text``), also the rows that
only it trains, split by where their ids occur in the fold, and the test tokens they cover.
"""

from __future__ import annotations

import argparse

import numpy as np

from mhch.training.data import prepare_split
from mhch.training.word_vectors import training_sequences


def _tokens(dialogues: list) -> list[int]:
    return [i for sequence in training_sequences(dialogues) for i in sequence]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("data")
    parser.add_argument(
        "vectors", nargs="+", help="one or two .npy files of the fold's table, or 'dataset' (shipped ones)"
    )
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--n-folds", type=int, default=5)
    parser.add_argument("--data-dir")
    args = parser.parse_args()
    prepared = prepare_split(args.data, args.data_dir, args.fold, args.n_folds)
    split = prepared.split
    parts = {name: _tokens(getattr(split, name)) for name in ("train", "validation", "test")}
    trained = []
    for path in args.vectors[:2]:
        matrix = prepared.data_info.embeddings if path == "dataset" else np.load(path)
        if matrix is None:
            parser.error(f"{args.data} ships no vectors")
        norms = np.linalg.norm(matrix, axis=1)
        rows = norms > 0
        trained.append(rows)
        cover = {name: float(np.mean(rows[np.array(ids)])) for name, ids in parts.items() if name != "train"}
        median, p90 = np.median(norms[rows]), np.percentile(norms[rows], 90)
        print(
            f"{path}: {int(rows.sum())} of {len(rows)} rows trained, norm median {median:.3f} "
            f"p90 {p90:.3f}; tokens with a trained row: validation "
            f"{100 * cover['validation']:.1f}%, test {100 * cover['test']:.1f}%"
        )
    if len(trained) == 2:
        only = set(np.flatnonzero(trained[1] & ~trained[0]).tolist())
        seen = {name: set(ids) for name, ids in parts.items()}
        held_out = seen["validation"] | seen["test"]
        test_tokens = sum(1 for i in parts["test"] if i in only)
        in_train, outside = len(only & seen["train"]), len(only & held_out - seen["train"])
        print(
            f"rows only the second trains: {len(only)}; ids in the training part {in_train}, "
            f"only in validation or test {outside}, in test {len(only & seen['test'])}, "
            f"covering {test_tokens} of {len(parts['test'])} test tokens "
            f"({100 * test_tokens / len(parts['test']):.1f}%)"
        )


if __name__ == "__main__":
    main()

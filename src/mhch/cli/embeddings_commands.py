"""`mhch embeddings train`: word2vec vectors for one fold's training part. Parsing and printing
only; the work is in :mod:`mhch.training.word_vectors` and :mod:`mhch.text.word2vec`."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from mhch.cli.train_commands import LIBRARY_ERRORS, _library_error, check_out_file, parse_params
from mhch.text.word2vec import DEFAULT_DIM, DEFAULT_SEED, Word2VecParams

commands = typer.Typer()  # merged into `mhch embeddings` by mhch.cli.main

DEFAULT_EPOCHS = Word2VecParams().epochs
# Under this share of the model's random-row norm (EMBEDDING_STD·√dim, 1.41 at 200-d) as the
# trained rows' median norm, the command suggests more passes (makeup2 fold 0 at gensim's 5: 0.19).
SMALL_NORM_SHARE = 0.35


def default_out_file(
    data: str, fold: int, n_folds: int, dim: int, extra_text: str | None = None, epochs: int = DEFAULT_EPOCHS
) -> Path:
    """Under runs/ (git-ignored): vectors are derived data and never committed. Vectors with
    extra text or other passes get a name of their own, so they never overwrite the plain ones."""
    from mhch.training.identity import data_slug

    extra = "" if extra_text is None else f"+{data_slug(extra_text)}"
    passes = "" if epochs == DEFAULT_EPOCHS else f"-e{epochs}"
    name = f"{data_slug(data)}-fold{fold}of{n_folds}-word2vec{dim}{passes}{extra}.npy"
    return Path("runs") / "word_vectors" / name


@commands.command("train")
def train_embeddings(
    data: str = typer.Argument(..., help="Registry dataset name, or a .json/.jsonl dialogue file."),
    data_dir: str | None = typer.Option(
        None, "--data-dir", help="Where datasets live (else $MHCH_DATA_DIR)."
    ),
    fold: int = typer.Option(0, "--fold", help="Test fold of the public-subset protocol."),
    n_folds: int = typer.Option(5, "--n-folds", help="Number of folds of the public-subset protocol."),
    seed: int = typer.Option(DEFAULT_SEED, "--seed", help="word2vec seed (runs use this default too)."),
    dim: int = typer.Option(DEFAULT_DIM, "--dim", help="Vector size (the originals': 200)."),
    epochs: int = typer.Option(DEFAULT_EPOCHS, "--epochs", help="word2vec passes over the training part."),
    text: list[str] | None = typer.Option(
        None, "--text", help="Raw-text option key=value, as for `mhch train` (raw-text data only)."
    ),
    extra_text: str | None = typer.Option(
        None,
        "--extra-text",
        help="Add this dataset's utterances to the corpus (ssa-makeup-train for makeup2), as a run's "
        "--word2vec-extra-text does.",
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        help="Vectors file (.npy; its record goes beside it as .json). "
        "Default: runs/word_vectors/DATA-foldKofN-word2vecDIM[+EXTRA].npy.",
    ),
) -> None:
    """Train word2vec (CBOW) on the token ids of a fold's training part, never its validation or
    test dialogues, with the split and ids `mhch train` uses; the defaults give the file a run
    with --word-vectors word2vec trains for the same fold."""
    from mhch.text.word2vec import save_vectors
    from mhch.training.data import prepare_split
    from mhch.training.word_vectors import load_extra_text, split_vectors

    started = time.perf_counter()
    try:
        params = Word2VecParams(dim=dim, epochs=epochs, seed=seed)
        path = out if out is not None else default_out_file(data, fold, n_folds, dim, extra_text, epochs)
        check_out_file(path, "--out")
        if path.suffix != ".npy":
            raise ValueError(f"--out {path}: give a .npy file name (the record goes beside it as .json)")
        prepared = prepare_split(data, data_dir, fold, n_folds, parse_params(text, "--text"))
        extra = load_extra_text(extra_text, prepared, data_dir, option="--extra-text")
        matrix, record = split_vectors(prepared, params, extra)
        record_file = save_vectors(path, matrix, record)
    except LIBRARY_ERRORS as err:
        raise _library_error(err) from None
    typer.echo(prepared.description)
    added = record["extra_text"]
    extra_note = "" if added is None else f" + {added['dialogues']} of {added['data']} (text only)"
    typer.echo(
        f"word2vec {'CBOW' if params.sg == 0 else 'skip-gram'} {params.dim}-d, window {params.window}, "
        f"{params.epochs} epochs, seed {params.seed}, gensim {record['gensim_version']}: "
        f"{record['dialogues']} training dialogues{extra_note}, {record['sentences']} utterances, "
        f"{record['tokens']} tokens, {record['trained_rows']} of {record['vocab_size']} rows trained "
        f"(the rest zero, trained-row norm median {record['trained_norm_median']:.3f}) in "
        f"{record['seconds']:.1f} s"
    )
    from mhch.models.layers import EMBEDDING_STD  # the model's random rows, N(0, std²)

    random_norm = EMBEDDING_STD * params.dim**0.5
    if 0 < record["trained_norm_median"] < SMALL_NORM_SHARE * random_norm:
        typer.echo(
            f"note: most rows moved little from their start (median norm {record['trained_norm_median']:.3f} "
            f"against {random_norm:.2f} for the model's random rows); for a corpus of this size try more "
            f"passes, e.g. --epochs {10 * params.epochs} (docs/data.md §10)"
        )
    typer.echo(f"wrote {path} [{matrix.shape[0]}, {matrix.shape[1]}] float32 and {record_file}")
    typer.echo(f"total {time.perf_counter() - started:.1f} s")

"""Named datasets: where their files live, where they came from, and how to load them.

Paths are relative to a data directory (``resolve_data_dir``). Checksums are those of the
original repositories' blobs (docs/data.md §1 sha256, §8 git blob ids); they are checked by
``mhch data verify`` and by downloads, never on load, so loading stays fast.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mhch.data.readers import DatasetError
from mhch.data.readers.dami import read_dami_pickle, read_vocab
from mhch.data.readers.raw_json import read_json_file
from mhch.data.readers.rssn import read_rssn_pickle
from mhch.data.readers.ssa import read_ssa_zip
from mhch.data.schema import Dialogue

DATA_DIR_ENV = "MHCH_DATA_DIR"
DEFAULT_DATA_DIR = Path("~/.cache/mhch/data")

PARTS = ("train", "eval", "test")  # the order parts are read, pooled and reported in
SYNTH_PARAMS = {"n": 1000, "seed": 0}

FORMAT_DAMI = "dami-pickle"
FORMAT_RSSN = "rssn-pickle"
FORMAT_SSA = "ssa-zip"
FORMAT_SSA_ALIGNED = "ssa-aligned"  # SSA text mapped into a pickle dataset's id space
FORMAT_SYNTH = "synth"

DAMI_REPO, DAMI_COMMIT = "WeijiaLau/MHCH-DAMI", "0bc253cb606712db4d789da8efa845d3b44c9ec3"
RSSN_REPO, RSSN_COMMIT = "LauJames/RSSN", "a18b7ae39befa5c6927900d1fad9bda1229b20ee"
SSA_REPO, SSA_COMMIT = "songkaisong/ssa", "f1ec2066d91194be9bd4f8d1c272cc14e763685f"


class MissingDataError(FileNotFoundError):
    """A dataset's files are not under the data directory."""


@dataclass(frozen=True)
class DataFile:
    """One file of a dataset. ``role`` is a part name ("train", "eval", "test"), "vocab",
    "archive" (an SSA zip holding every part), or for a derived dataset the source it is
    derived from ("align-eval", "align-test": the pickles an SSA archive is aligned with)."""

    role: str
    path: str  # relative to the data directory
    repo: str  # owner/name on GitHub
    commit: str
    repo_path: str
    git_blob: str
    sha256: str | None = None
    served: bool = True  # False if no public repository serves it any more


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    format: str
    description: str
    files: tuple[DataFile, ...] = ()
    nb_words: int | None = None  # the original data config's vocabulary size
    has_handoff_labels: bool = True
    # A dataset in another dataset's word-id space, whose dialogues may be added to that
    # dataset's training part (RunConfig.extra_train); None for a dataset of its own.
    extends: str | None = None

    def file(self, role: str) -> DataFile | None:
        return next((f for f in self.files if f.role == role), None)


@dataclass
class LoadedDataset:
    name: str
    format: str
    parts: dict[str, list[Dialogue]]
    embeddings: np.ndarray | None  # [V, 200] float32 from vocab.pkl, where present
    vocab_size: int  # rows an embedding table needs (>= every token id + 1)
    fingerprint: str
    files: list[str]
    has_handoff_labels: bool
    details: dict[str, Any] = field(default_factory=dict)  # what a derivation reports (coverage)
    # sha256 of the dialogues read from a .json/.jsonl file (dialogues_digest), else None
    content_digest: str | None = None

    def all_dialogues(self) -> list[Dialogue]:
        return [d for part in self.parts.values() for d in part]


def _pickle_files(
    name: str, repo: str, commit: str, repo_folder: str, blobs: dict[str, str], sha: dict[str, str]
) -> tuple[DataFile, ...]:
    """One ``{role}.pkl`` per entry of ``blobs``, kept under ``{name}/`` and published in
    ``repo_folder`` of ``repo`` at ``commit``."""
    return tuple(
        DataFile(role, f"{name}/{role}.pkl", repo, commit, f"{repo_folder}/{role}.pkl", blob, sha.get(role))
        for role, blob in blobs.items()
    )


def _dami(name: str, folder: str, nb_words: int, blobs: dict[str, str], sha: dict[str, str]) -> DatasetSpec:
    files = _pickle_files(name, DAMI_REPO, DAMI_COMMIT, f"data/{folder}", blobs, sha)
    return DatasetSpec(name, FORMAT_DAMI, f"DAMI {folder} (AAAI 2021), DAMI pickle format", files, nb_words)


def _rssn(name: str, folder: str, nb_words: int, blobs: dict[str, str], sha: dict[str, str]) -> DatasetSpec:
    files = _pickle_files(name, RSSN_REPO, RSSN_COMMIT, f"MHCH_SSA/{folder}", blobs, sha)
    return DatasetSpec(
        name, FORMAT_RSSN, f"RSSN/CEM {folder} (EMNLP 2021/2022), RSSN pickle format", files, nb_words
    )


DATASETS: dict[str, DatasetSpec] = {
    spec.name: spec
    for spec in (
        _dami(
            "clothing",
            "clothing",
            8850,
            {
                "train": "710723fa78cf00212d0ac71fe77e7c67b6e17bc4",
                "eval": "2b5ee661fab2c94d9a57a9af0ad7912565cab48b",
                "test": "8c0c6455be315c4be77acfa87b4342a86b293011",
                "vocab": "03444c1330d2866438eb188ad4e030ff9cc6b504",
            },
            {
                "eval": "89967a38492b9728d9bee6663d4e493bfc5f1fce57ea2b2cc8ce13c0765f3e5f",
                "test": "8d84fe564b50cd43e865c58683c67ea5f0b302746ff0790416b5e3d5ac0ff804",
                "vocab": "633fb43905d4ee94e455dfca8cfb4c25952620c317b0dc7488b41de3d4771123",
            },
        ),
        _dami(
            "makeup1",
            "makeup",
            12217,
            {
                "train": "349ef9fac066d5f3a8e028234d80d4ea10e3c20b",
                "eval": "392143275af17188486227310e0516fcd45ce5de",
                "test": "ef6881d08e8a9757fb766a13f2d8ceb09896b5c1",
                "vocab": "60c058a7a7811231561f49df35322d9578a5403d",
            },
            {
                "eval": "c451da08a84e66b2d08685cfc04d3192110136326cb1e35892d4c2888df6b6f8",
                "test": "72518c2b11c2c58c338b715fa328945dcf5f7fed6631003a298461cb42e3fe4e",
            },
        ),
        _rssn(
            "makeup2",
            "makeup",
            10054,
            {
                "train": "f069a067b1265cc48f1dde38109f2740e111592e",
                "eval": "31a4d286d75bb9d7e95ce78a66b8db5ce5f2cef5",
                "test": "7ba5a9605ae360fdfeefa2f1737376f5f25451e6",
                "vocab": "0b20841c61133e70ea2229db9242b423a9c35ad1",
            },
            {
                "eval": "7bbfe14964f3586119496fb00404b9829c30f4a4ac4feee01a97b69dded66312",
                "test": "b741307d9c8416696637772fc71fd68e238022c69687189e1b0e614ff73343ff",
            },
        ),
        _rssn(
            "clothes",
            "clothes",
            17409,
            {
                "train": "961d9e1ae1769d96b7c9fb0e03ad8730852b7b09",
                "eval": "fa0b1480993fd8f66ae4883359ba4e6729f387e3",
                "test": "495c2c561b19ca885e62bdbdd80aa338b4c055d7",
                "vocab": "1f2bc606522db7d6ed61a730a410f27a6eeee51a",
            },
            {},
        ),
        DatasetSpec(
            "ssa-clothes",
            FORMAT_SSA,
            "SSA clothes text (EMNLP 2019): satisfaction + sentiment, no handoff labels",
            (
                DataFile(
                    "archive",
                    "ssa/clothes.zip",
                    SSA_REPO,
                    SSA_COMMIT,
                    "clothes.zip",
                    "030367afcbef61113f2261e5de141e39b3dddfbe",
                    "28aca9e0488eeaefd842a81955b13a0e2854d3b4ade30f9d86cbc128e00d80ab",
                ),
            ),
            has_handoff_labels=False,
        ),
        DatasetSpec(
            "ssa-makeup",
            FORMAT_SSA,
            "SSA makeup text (EMNLP 2019) = Makeup2 without handoff labels",
            (
                DataFile(
                    "archive",
                    "ssa/makeup.zip",
                    SSA_REPO,
                    SSA_COMMIT,
                    "makeup.zip",
                    "232f028acfb73b672ed560287805f22b50ce2372",
                    "86b53cd003450c9184c14f9558a272ed49884a6c68c462c035c64e8e87a9e664",
                ),
            ),
            has_handoff_labels=False,
        ),
        DatasetSpec(
            "synth",
            FORMAT_SYNTH,
            f"synthetic dialogues from mhch.data.synth (n={SYNTH_PARAMS['n']}, seed={SYNTH_PARAMS['seed']})",
        ),
    )
}


def _aligned_with(spec: DatasetSpec) -> tuple[DataFile, ...]:
    """A pickle dataset's eval and test files, in the roles a derivation aligns them in."""
    found = [spec.file(part) for part in ("eval", "test")]
    return tuple(
        DataFile(f"align-{f.role}", f.path, f.repo, f.commit, f.repo_path, f.git_blob, f.sha256, f.served)
        for f in found
        if f is not None
    )


# Derived from the datasets above (mhch.data.ssa_alignment, docs/data.md §11).
DATASETS["ssa-makeup-train"] = DatasetSpec(
    "ssa-makeup-train",
    FORMAT_SSA_ALIGNED,
    "SSA makeup train part in Makeup2's word ids: sentiment + satisfaction, no handoff labels",
    (*DATASETS["ssa-makeup"].files, *_aligned_with(DATASETS["makeup2"])),
    has_handoff_labels=False,
    extends="makeup2",
)

SSA_PART_NAMES = {"train": "train", "dev": "eval", "test": "test"}


def resolve_data_dir(data_dir: Path | str | None = None) -> Path:
    """The argument, else $MHCH_DATA_DIR, else ~/.cache/mhch/data."""
    if data_dir is not None and str(data_dir) != "":
        return Path(data_dir).expanduser()
    env = os.environ.get(DATA_DIR_ENV)
    if env:
        return Path(env).expanduser()
    return DEFAULT_DATA_DIR.expanduser()


def get_spec(name: str, *, paths_too: bool = True) -> DatasetSpec:
    """A registered dataset. ``paths_too`` says, in the error for an unknown name, that a caller
    (training, stats) also takes a dialogue file's path; download and verify do not."""
    try:
        return DATASETS[name]
    except KeyError:
        known = ", ".join(DATASETS)
        hint = "; or give a .json/.jsonl path" if paths_too else ""
        raise ValueError(f"unknown dataset {name!r} (known: {known}{hint})") from None


def present_files(spec: DatasetSpec, data_dir: Path) -> tuple[list[DataFile], list[DataFile]]:
    """(present, missing) files of a dataset under ``data_dir``."""
    present = [f for f in spec.files if (data_dir / f.path).is_file()]
    missing = [f for f in spec.files if not (data_dir / f.path).is_file()]
    return present, missing


def missing_message(spec: DatasetSpec, data_dir: Path, missing: list[DataFile]) -> str:
    listed = ", ".join(f.path for f in missing)
    served = [f for f in missing if f.served]
    hint = f"run `mhch data download {spec.name}`" if served else ""
    unserved = [f.path for f in missing if not f.served]
    if unserved:
        hint += ("; " if hint else "") + "no public repository serves " + ", ".join(unserved) + " any more"
    return f"dataset {spec.name!r}: missing under {data_dir}: {listed} ({hint})"


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _fingerprint(entries: list[tuple[str, str]]) -> str:
    digest = hashlib.sha256()
    for relative, file_hash in sorted(entries):
        digest.update(f"{relative}\0{file_hash}\n".encode())
    return digest.hexdigest()


def _max_token_id(dialogues: list[Dialogue]) -> int:
    return max((max(u.token_ids) for d in dialogues for u in d.utterances if u.token_ids), default=-1)


def _table_rows(spec_nb_words: int | None, vocab_rows: int | None, dialogues: list[Dialogue]) -> int:
    # Both originals allocate min(V, nb_words) + 1 rows (nb_words + 1 when V is unknown).
    candidates = [_max_token_id(dialogues) + 1]
    if vocab_rows is not None:
        candidates.append(vocab_rows)
    if spec_nb_words is not None:
        candidates.append((spec_nb_words if vocab_rows is None else min(vocab_rows, spec_nb_words)) + 1)
    return max(candidates)


def _load_pickles(spec: DatasetSpec, data_dir: Path) -> LoadedDataset:
    present, missing = present_files(spec, data_dir)
    split_files = [f for f in present if f.role in PARTS]
    if not split_files:
        raise MissingDataError(missing_message(spec, data_dir, missing))
    parts: dict[str, list[Dialogue]] = {}
    for f in sorted(split_files, key=lambda f: PARTS.index(f.role)):
        path = data_dir / f.path
        if spec.format == FORMAT_DAMI:
            parts[f.role] = read_dami_pickle(path, f.role)
        else:
            parts[f.role] = read_rssn_pickle(path)
    vocab_file = spec.file("vocab")
    embeddings, vocab_rows = None, None
    read = list(split_files)
    if vocab_file is not None and (data_dir / vocab_file.path).is_file():
        vocab = read_vocab(data_dir / vocab_file.path)
        embeddings, vocab_rows = vocab.embeddings, vocab.size
        read.append(vocab_file)
    all_dialogues = [d for p in parts.values() for d in p]
    return LoadedDataset(
        name=spec.name,
        format=spec.format,
        parts=parts,
        embeddings=embeddings,
        vocab_size=_table_rows(spec.nb_words, vocab_rows, all_dialogues),
        fingerprint=_fingerprint([(f.path, sha256_file(data_dir / f.path)) for f in read]),
        files=[f.path for f in read],
        has_handoff_labels=spec.has_handoff_labels,
    )


def _load_ssa(spec: DatasetSpec, data_dir: Path) -> LoadedDataset:
    (archive,) = spec.files
    path = data_dir / archive.path
    if not path.is_file():
        raise MissingDataError(missing_message(spec, data_dir, [archive]))
    raw = read_ssa_zip(path)
    parts = {SSA_PART_NAMES[split]: dialogues for split, dialogues in raw.items()}
    all_dialogues = [d for p in parts.values() for d in p]
    return LoadedDataset(
        name=spec.name,
        format=spec.format,
        parts=parts,
        embeddings=None,
        vocab_size=_table_rows(None, None, all_dialogues),
        fingerprint=_fingerprint([(archive.path, sha256_file(path))]),
        files=[archive.path],
        has_handoff_labels=False,
    )


def _load_ssa_aligned(spec: DatasetSpec, data_dir: Path) -> LoadedDataset:
    """SSA train in the id space of ``spec.extends`` (mhch.data.ssa_alignment)."""
    from mhch.data.ssa_alignment import ALIGNMENT_VERSION, derive_train  # it imports splits -> here

    assert spec.extends is not None
    _present, missing = present_files(spec, data_dir)
    if missing:
        raise MissingDataError(missing_message(spec, data_dir, missing))
    archive = spec.file("archive")
    assert archive is not None
    base = _load_pickles(DATASETS[spec.extends], data_dir)
    ssa = read_ssa_zip(data_dir / archive.path)
    ssa_parts = {SSA_PART_NAMES[split]: dialogues for split, dialogues in ssa.items()}
    derivation = derive_train(ssa_parts, base.parts, first_fresh_id=base.vocab_size)
    # The base's fingerprint covers every file of it that was read (and so the first fresh id).
    fingerprint = _fingerprint(
        [
            (archive.path, sha256_file(data_dir / archive.path)),
            (f"base:{base.name}", base.fingerprint),
            (f"derivation:{spec.name}", f"ssa-alignment-v{ALIGNMENT_VERSION}"),
        ]
    )
    return LoadedDataset(
        name=spec.name,
        format=spec.format,
        parts={"train": derivation.dialogues},
        embeddings=None,
        vocab_size=derivation.coverage.vocab_size,
        fingerprint=fingerprint,
        files=[archive.path, *base.files],
        has_handoff_labels=False,
        details={
            "fingerprint": fingerprint,
            "extends": spec.extends,
            "alignment_version": ALIGNMENT_VERSION,
            **derivation.coverage.to_dict(),
        },
    )


def _load_synth(spec: DatasetSpec) -> LoadedDataset:
    try:
        from mhch.data.synth import generate_dialogues  # optional module, built separately
    except ModuleNotFoundError as err:
        if err.name != "mhch.data.synth":
            raise
        raise ValueError("dataset 'synth' needs mhch.data.synth, which is not installed") from None

    dialogues = generate_dialogues(n=SYNTH_PARAMS["n"], seed=SYNTH_PARAMS["seed"])
    params = ",".join(f"{k}={v}" for k, v in sorted(SYNTH_PARAMS.items()))
    return LoadedDataset(
        name=spec.name,
        format=spec.format,
        parts={"all": dialogues},
        embeddings=None,
        vocab_size=_table_rows(None, None, dialogues),
        fingerprint=hashlib.sha256(f"synth:{params}".encode()).hexdigest(),
        files=[],
        has_handoff_labels=any(u.label is not None for d in dialogues for u in d.utterances),
    )


def load_json_file(path: Path) -> LoadedDataset:
    """A raw RSSN-schema JSON/JSONL file or an mhch JSONL export, as one part "all"."""
    path = Path(path)
    dialogues, schema = read_json_file(path)
    if not dialogues:
        raise DatasetError(f"{path}: no dialogues in file")
    return LoadedDataset(
        name=path.stem,
        format=schema,
        parts={"all": dialogues},
        embeddings=None,
        vocab_size=_table_rows(None, None, dialogues),
        fingerprint=_fingerprint([(path.name, sha256_file(path))]),
        files=[str(path)],
        has_handoff_labels=any(u.label is not None for d in dialogues for u in d.utterances),
        content_digest=dialogues_digest(dialogues),
    )


def dialogues_digest(dialogues: list[Dialogue]) -> str:
    """sha256 of what was read (every dialogue as an mhch record, in order), not of the file's
    bytes: the same dialogues with other line endings, a BOM or another file name agree."""
    import json

    from mhch.data.readers.jsonl import dialogue_to_record

    digest = hashlib.sha256()
    for d in dialogues:
        digest.update(json.dumps(dialogue_to_record(d), sort_keys=True, ensure_ascii=False).encode())
        digest.update(b"\n")
    return digest.hexdigest()


_LOADERS: dict[str, Callable[[DatasetSpec, Path], LoadedDataset]] = {
    FORMAT_DAMI: _load_pickles,
    FORMAT_RSSN: _load_pickles,
    FORMAT_SSA: _load_ssa,
    FORMAT_SSA_ALIGNED: _load_ssa_aligned,
    FORMAT_SYNTH: lambda spec, _dir: _load_synth(spec),
}


def load_dataset(name_or_path: str | Path, data_dir: Path | str | None = None) -> LoadedDataset:
    """Load a registered dataset by name, or a .json/.jsonl file by path."""
    key = str(name_or_path)
    if key in DATASETS:
        spec = DATASETS[key]
        return _LOADERS[spec.format](spec, resolve_data_dir(data_dir))
    path = Path(key).expanduser()
    if path.is_file():
        return load_json_file(path)
    if path.suffix.lower() in {".json", ".jsonl"}:
        raise MissingDataError(f"dataset file not found: {path}")
    return _LOADERS[get_spec(key).format](get_spec(key), resolve_data_dir(data_dir))


__all__ = [
    "DATASETS",
    "DataFile",
    "DatasetSpec",
    "LoadedDataset",
    "MissingDataError",
    "get_spec",
    "load_dataset",
    "present_files",
    "resolve_data_dir",
    "sha256_file",
]

"""SSA text corpora (Song et al. 2019) read straight from ``clothes.zip`` / ``makeup.zip``.

Each zip holds ``<domain>/text_{train,dev,test}.txt``: dialogues separated by an empty line,
a satisfaction line (1/2/3), then ``turn<TAB>c:|b:<TAB>word ids<TAB>sentiment (1/2/3)`` lines.
There are no handoff labels.
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable
from pathlib import Path, PurePosixPath

from mhch.data.readers import DatasetError, map_code
from mhch.data.schema import Dialogue, Role, Satisfaction, Sentiment, Utterance

SSA_SPLITS = ("train", "dev", "test")
# SSA word id 0 is an ordinary word, but mhch reserves 0 for padding: every id moves up by one.
SSA_TOKEN_OFFSET = 1

SSA_ROLES = {"c:": Role.CUSTOMER, "b:": Role.AGENT}
SSA_SENTIMENT = {"1": Sentiment.NEGATIVE, "2": Sentiment.NEUTRAL, "3": Sentiment.POSITIVE}
SSA_SATISFACTION = {"1": Satisfaction.UNSATISFIED, "2": Satisfaction.MET, "3": Satisfaction.WELL_SATISFIED}


def _split_members(archive: zipfile.ZipFile, path: Path) -> dict[str, str]:
    members = {}
    for name in archive.namelist():
        p = PurePosixPath(name)
        if (p.parts and p.parts[0] == "__MACOSX") or p.name == ".DS_Store":
            continue
        for split in SSA_SPLITS:
            if p.name == f"text_{split}.txt":
                if split in members:
                    raise DatasetError(f"{path}: two members named text_{split}.txt")
                members[split] = name
    return members


def _parse_dialogue(lines: list[tuple[int, str]], where: str, dialogue_id: str) -> Dialogue:
    first_line, score = lines[0]
    satisfaction = map_code(SSA_SATISFACTION, score.strip(), "satisfaction", f"{where}:{first_line}")
    if len(lines) < 2:
        raise DatasetError(f"{where}:{first_line}: dialogue {dialogue_id} is empty (no utterances)")
    utterances = []
    for turn, (number, line) in enumerate(lines[1:]):
        at = f"{where}:{number} (dialogue {dialogue_id})"
        fields = line.split("\t")
        if len(fields) != 4:
            raise DatasetError(f"{at}: expected 4 tab-separated fields, got {len(fields)}")
        index, role, words, sentiment = fields
        if index.strip() != str(turn):
            raise DatasetError(f"{at}: turn index {index!r}, expected {turn}")
        try:
            token_ids = [int(w) + SSA_TOKEN_OFFSET for w in words.split()]
        except ValueError:
            raise DatasetError(f"{at}: word ids must be space-separated integers") from None
        if any(t < SSA_TOKEN_OFFSET for t in token_ids):
            raise DatasetError(f"{at}: negative word id")
        utterances.append(
            Utterance(
                role=map_code(SSA_ROLES, role.strip(), "role", at),
                token_ids=token_ids,
                sentiment=map_code(SSA_SENTIMENT, sentiment.strip(), "sentiment", at),
            )
        )
    return Dialogue(id=dialogue_id, utterances=utterances, satisfaction=satisfaction)


def parse_ssa_text(text: str, where: str, split: str) -> list[Dialogue]:
    """Parse one ``text_<split>.txt``; dialogue ids are ``f"{split}_{i}"`` (as RSSN names them)."""
    dialogues: list[Dialogue] = []
    block: list[tuple[int, str]] = []
    for number, line in enumerate([*text.split("\n"), ""], start=1):
        if line.strip():
            block.append((number, line.rstrip("\r")))
        elif block:
            dialogues.append(_parse_dialogue(block, where, f"{split}_{len(dialogues)}"))
            block = []
    return dialogues


def read_ssa_zip(path: Path, splits: Iterable[str] = SSA_SPLITS) -> dict[str, list[Dialogue]]:
    """Read the requested SSA splits ("train", "dev", "test") of one zip."""
    path = Path(path)
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as err:
        raise DatasetError(f"{path}: not a readable zip file ({err})") from None
    with archive:
        members = _split_members(archive, path)
        parts = {}
        for split in splits:
            if split not in members:
                raise DatasetError(f"{path}: no text_{split}.txt in the archive")
            try:
                text = archive.read(members[split]).decode("utf-8")
            except (UnicodeDecodeError, zipfile.BadZipFile, OSError) as err:
                raise DatasetError(f"{path}:{members[split]}: cannot read ({err})") from None
            parts[split] = parse_ssa_text(text, f"{path}:{members[split]}", split)
    return parts

"""Small crafted pickles in the original formats, for the bad-input tests."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from mhch.data.schema import Handoff, Role


def write_pickles(path: Path, objects: list[object]) -> Path:
    with path.open("wb") as f:
        for obj in objects:
            pickle.dump(obj, f, protocol=3)
    return path


def dami_objects() -> list[object]:
    """A valid two-dialogue DAMI file: dialogue 0 has 2 utterances, dialogue 1 has 3."""
    ids0 = np.zeros((2, 50), dtype=np.int32)
    ids0[0, :3] = [5, 6, 7]
    ids0[1, :50] = np.arange(10, 60)  # stored cut at 50, raw length 60
    ids1 = np.zeros((3, 50), dtype=np.int32)
    ids1[0, :1] = [9]
    ids1[2, :2] = [3, 4]  # utterance 1 is empty
    tf = np.zeros((2, 30, 50), dtype=np.float32)
    tf[0, 0, :3] = [0.5, 0.25, 1.0]
    tf[0, 1, :50] = 0.125
    tf[1, 0, 0] = 0.75
    tf[1, 2, :2] = [0.1, 0.2]
    pos0 = np.zeros((2, 50), dtype=np.int32)
    pos0[0, :4] = [3, 7, 1, 9]  # a fourth tag: POS is not always aligned
    pos1 = np.zeros((3, 50), dtype=np.int32)
    pos1[2, :2] = [2, 2]
    senti = np.zeros((2, 30), dtype=np.float64)
    senti[1, 2] = -0.5
    return [
        [ids0, ids1],
        [[0, 1], [1, 0, 0]],
        tf,
        [pos0, pos1],
        senti,
        [[3, 60], [1, 0, 2]],
        [2, 3],
        [[0, 1], [1, 0, 0]],
    ]


def rssn_objects() -> list[object]:
    """A valid two-dialogue RSSN file; dialogue 1 has 51 utterances (length field capped at 50)."""
    ids0 = np.zeros((2, 64), dtype=np.int32)
    ids0[0, :2] = [11, 12]
    ids0[1, :64] = 13
    ids1 = np.zeros((51, 64), dtype=np.int32)
    ids1[:, 0] = np.arange(1, 52)
    return [
        [ids0, ids1],
        [[2, 64], [1] * 51],
        [2, 50],
        ["dev_0", "dev_1"],
        [[1, 0], [0, 1] * 25 + [1]],
        [[1, 0], [0] * 50 + [1]],
        [[0, 2], [1] * 51],
        [0, 2],
    ]


def dialogue_counts(dialogues: list) -> dict[str, int]:
    """The statistics the reader tests compare against docs/data.md."""
    utts = [u for d in dialogues for u in d.utterances]
    return {
        "dialogues": len(dialogues),
        "utterances": len(utts),
        "transferable": sum(u.label is Handoff.TRANSFERABLE for u in utts),
        "customer": sum(u.role is Role.CUSTOMER for u in utts),
        "transferable_customer": sum(
            u.label is Handoff.TRANSFERABLE and u.role is Role.CUSTOMER for u in utts
        ),
        "with_transfer": sum(any(u.label is Handoff.TRANSFERABLE for u in d.utterances) for d in dialogues),
        "empty": sum(not u.token_ids for u in utts),
    }

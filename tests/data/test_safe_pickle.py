from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

from mhch.data.registry import load_dataset
from mhch.data.safe_pickle import UnsafePickleError, VocabRecord, load_pickles


class _RunsCommand:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_would_run_a_command_is_refused(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "eval.pkl"
    evil.write_bytes(pickle.dumps([np.arange(3)]) + pickle.dumps(_RunsCommand(marker)))
    with pytest.raises(UnsafePickleError) as err:
        load_pickles(evil, 2)
    message = str(err.value)
    assert str(evil) in message
    assert "system" in message  # names the refused global (posix.system / nt.system)
    assert not marker.exists()


def test_any_other_class_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.pkl"
    path.write_bytes(pickle.dumps({"a": 1}) + pickle.dumps(collections.OrderedDict(a=1)))
    with pytest.raises(UnsafePickleError, match=r"x\.pkl: refusing to load global collections\.OrderedDict"):
        load_pickles(path, 2)


def test_numpy_arrays_and_plain_values_round_trip(tmp_path: Path) -> None:
    arrays = [np.arange(6, dtype=np.int32).reshape(2, 3), np.linspace(0, 1, 4)]
    path = tmp_path / "ok.pkl"
    with path.open("wb") as f:
        for obj in (arrays, [[0, 1], [1]], "dev_0", np.float32(1.5)):
            pickle.dump(obj, f, protocol=3)
    loaded = load_pickles(path, 4)
    assert loaded[0][0].dtype == np.int32
    assert loaded[0][0].tolist() == [[0, 1, 2], [3, 4, 5]]
    assert loaded[1:3] == [[[0, 1], [1]], "dev_0"]
    assert float(loaded[3]) == 1.5


def test_too_few_objects_is_truncated(tmp_path: Path) -> None:
    path = tmp_path / "short.pkl"
    path.write_bytes(pickle.dumps([1]) + pickle.dumps([2]))
    with pytest.raises(ValueError, match=r"truncated: found 2 of 8"):
        load_pickles(path, 8)


def test_cut_file_is_an_error_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(list(range(1000)))[:-50])
    with pytest.raises(ValueError, match="cut.pkl"):
        load_pickles(path, 1)


def test_too_many_objects_is_wrong_object_count(tmp_path: Path) -> None:
    path = tmp_path / "long.pkl"
    path.write_bytes(pickle.dumps([1]) * 3)
    with pytest.raises(ValueError, match="wrong object count"):
        load_pickles(path, 2)


def test_real_vocab_maps_to_the_attribute_holder(data_dir: Path) -> None:
    (vocab,) = load_pickles(data_dir / "clothing" / "vocab.pkl", 1)
    assert isinstance(vocab, VocabRecord)
    assert vocab.size() == 2297
    assert vocab.embeddings.shape == (2297, 200)
    assert vocab.pos2id["pad"] == 0 and vocab.pos2id["rz"] == 51
    assert vocab.pad_token == "<blank>" and vocab.unk_token == "<unk>"


def test_dataset_loading_refuses_it_too(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    (tmp_path / "clothing").mkdir()
    evil = tmp_path / "clothing" / "test.pkl"
    evil.write_bytes(pickle.dumps([np.zeros((1, 50), np.int32)]) + pickle.dumps(_RunsCommand(marker)))
    with pytest.raises(UnsafePickleError, match=r"clothing/test\.pkl: refusing to load global"):
        load_dataset("clothing", tmp_path)
    assert not marker.exists()

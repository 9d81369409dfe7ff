"""Fixtures of the data-layer tests: the real datasets, loaded once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from mhch.data.registry import LoadedDataset, load_dataset


@pytest.fixture(scope="session")
def clothing(data_dir: Path) -> LoadedDataset:
    return load_dataset("clothing", data_dir)


@pytest.fixture(scope="session")
def makeup2(data_dir: Path) -> LoadedDataset:
    return load_dataset("makeup2", data_dir)


@pytest.fixture(scope="session")
def ssa_makeup(data_dir: Path) -> LoadedDataset:
    return load_dataset("ssa-makeup", data_dir)

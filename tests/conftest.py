"""Shared fixtures. Real-data tests read MHCH_DATA_DIR (CI points it at the shared datasets).

Fixtures used by more than one test folder live here (the CLI tests in tests/cli/ use the
datasets, the tiny training file and the download mirror too).
"""

from __future__ import annotations

import functools
import http.server
import os
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from training_helpers import make_dialogues

from mhch.data.readers.jsonl import write_jsonl
from mhch.data.registry import LoadedDataset, load_dataset

REPO = Path(__file__).resolve().parents[1]


def _data_dir() -> Path | None:
    env = os.environ.get("MHCH_DATA_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(REPO.parent / "shared" / "data")
    for c in candidates:
        if (c / "clothing").is_dir() or (c / "makeup2").is_dir():
            return c.resolve()
    return None


@pytest.fixture(scope="session")
def data_dir() -> Path:
    d = _data_dir()
    if d is None:
        pytest.skip("real datasets not found: set MHCH_DATA_DIR")
    return d


# The real datasets, loaded once per session.


@pytest.fixture(scope="session")
def clothing(data_dir: Path) -> LoadedDataset:
    return load_dataset("clothing", data_dir)


@pytest.fixture(scope="session")
def makeup2(data_dir: Path) -> LoadedDataset:
    return load_dataset("makeup2", data_dir)


@pytest.fixture(scope="session")
def ssa_makeup(data_dir: Path) -> LoadedDataset:
    return load_dataset("ssa-makeup", data_dir)


@pytest.fixture
def tiny_jsonl(tmp_path: Path) -> Path:
    """A tiny hand-built dataset for trainer tests, written to tmp as mhch JSONL."""
    path = tmp_path / "tiny.jsonl"
    write_jsonl(make_dialogues(60, seed=0), path)
    return path


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture()
def serve(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[[Path], str]]:
    """Serve a folder on 127.0.0.1; returns a function folder -> base URL."""
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    servers = []

    def start(root: Path) -> str:
        handler = functools.partial(_QuietHandler, directory=str(root))
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}"

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()

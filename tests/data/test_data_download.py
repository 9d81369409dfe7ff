"""Downloads from a loopback HTTP server laid out like raw.githubusercontent.com."""

from __future__ import annotations

import functools
import http.server
import shutil
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from mhch.cli.main import app
from mhch.data.download import DOWNLOADED, FAILED, PRESENT, git_blob_id, verify_dataset
from mhch.data.download import download_dataset as download
from mhch.data.registry import DATASETS

SERVED = ("eval", "test", "vocab")  # train.pkl is not staged, so the server answers 404


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture()
def serve(monkeypatch: pytest.MonkeyPatch) -> Iterator:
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


def _mirror(root: Path, data_dir: Path, corrupt: str | None = None) -> Path:
    for file in DATASETS["clothing"].files:
        if file.role not in SERVED:
            continue
        target = root / file.repo / file.commit / file.repo_path
        target.parent.mkdir(parents=True, exist_ok=True)
        if file.role == corrupt:
            data = bytearray((data_dir / file.path).read_bytes())
            data[1000] ^= 0xFF
            target.write_bytes(bytes(data))
        else:
            target.symlink_to(data_dir / file.path)
    return root


def test_download_clothing_from_a_mirror(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(_mirror(tmp_path / "mirror", data_dir))
    out = tmp_path / "data"
    results = {r.path: r for r in download("clothing", out, base_url=base)}
    for role in SERVED:
        rel = f"clothing/{role}.pkl"
        assert results[rel].status == DOWNLOADED
        assert (out / rel).read_bytes() == (data_dir / rel).read_bytes()
    train = results["clothing/train.pkl"]
    assert train.status == FAILED and "HTTP 404" in train.detail
    assert sorted(p.name for p in (out / "clothing").iterdir()) == ["eval.pkl", "test.pkl", "vocab.pkl"]
    # a second run keeps verified files
    again = download("clothing", out, base_url=base, roles=SERVED)
    assert [r.status for r in again] == [PRESENT] * 3


def test_corrupted_download_is_rejected_and_removed(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(_mirror(tmp_path / "mirror", data_dir, corrupt="eval"))
    out = tmp_path / "data"
    (result,) = download("clothing", out, base_url=base, roles=["eval"])
    assert result.status == FAILED and "corrupted download (sha256" in result.detail
    assert list((out / "clothing").iterdir()) == []


def test_a_bad_local_copy_is_replaced(tmp_path: Path, data_dir: Path, serve, monkeypatch) -> None:
    base = serve(_mirror(tmp_path / "mirror", data_dir))
    monkeypatch.setenv("MHCH_DOWNLOAD_BASE_URL", base)
    out = tmp_path / "data"
    (out / "clothing").mkdir(parents=True)
    (out / "clothing" / "test.pkl").write_bytes(b"not the file")
    (result,) = download("clothing", out, roles=["test"])
    assert result.status == DOWNLOADED
    assert (out / "clothing" / "test.pkl").read_bytes() == (data_dir / "clothing" / "test.pkl").read_bytes()


def test_git_blob_id_matches_the_published_tree(data_dir: Path) -> None:
    assert git_blob_id(data_dir / "clothing" / "eval.pkl") == DATASETS["clothing"].file("eval").git_blob


def test_verify_reports_ok_absent_and_mismatch(tmp_path: Path, data_dir: Path) -> None:
    statuses = {r.path: r.status for r in verify_dataset("makeup2", data_dir)}
    assert statuses == {
        "makeup2/train.pkl": "absent",
        "makeup2/eval.pkl": "ok",
        "makeup2/test.pkl": "ok",
        "makeup2/vocab.pkl": "absent",
    }
    (tmp_path / "makeup2").mkdir()
    shutil.copyfile(data_dir / "makeup2" / "eval.pkl", tmp_path / "makeup2" / "eval.pkl")
    with (tmp_path / "makeup2" / "eval.pkl").open("ab") as f:
        f.write(b"\0")
    result = CliRunner().invoke(app, ["data", "verify", "makeup2", "--data-dir", str(tmp_path)])
    assert result.exit_code == 2
    assert "makeup2/eval.pkl: mismatch" in result.output


def test_cli_download_reports_failures_with_exit_2(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(_mirror(tmp_path / "mirror", data_dir))
    args = ["data", "download", "clothing", "--data-dir", str(tmp_path / "d"), "--base-url", base]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert "clothing/eval.pkl: downloaded" in result.output
    assert "clothing/train.pkl: FAILED" in result.output and "Traceback" not in result.output

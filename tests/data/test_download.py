"""Downloads from a loopback HTTP server laid out like raw.githubusercontent.com."""

from __future__ import annotations

import http.server
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from download_mirror import SERVED, mirror_clothing

from mhch.atomic import TEMP_SUFFIX
from mhch.data.download import DOWNLOAD_LOCK, DOWNLOADED, FAILED, PRESENT, git_blob_id, verify_dataset
from mhch.data.download import download_dataset as download
from mhch.data.registry import DATASETS


def test_download_clothing_from_a_mirror(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir))
    out = tmp_path / "data"
    results = {r.path: r for r in download("clothing", out, base_url=base)}
    for role in SERVED:
        rel = f"clothing/{role}.pkl"
        assert results[rel].status == DOWNLOADED
        assert (out / rel).read_bytes() == (data_dir / rel).read_bytes()
    train = results["clothing/train.pkl"]
    assert train.status == FAILED and "HTTP 404" in train.detail
    # Only the verified files (and the folder's download lock): no temp file is left behind.
    names = sorted(p.name for p in (out / "clothing").iterdir())
    assert names == [DOWNLOAD_LOCK, "eval.pkl", "test.pkl", "vocab.pkl"]
    # a second run keeps verified files
    again = download("clothing", out, base_url=base, roles=SERVED)
    assert [r.status for r in again] == [PRESENT] * 3


def test_corrupted_download_is_rejected_and_removed(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir, corrupt="eval"))
    out = tmp_path / "data"
    (result,) = download("clothing", out, base_url=base, roles=["eval"])
    assert result.status == FAILED and "corrupted download (sha256" in result.detail
    assert [p.name for p in (out / "clothing").iterdir()] == [DOWNLOAD_LOCK]


def test_a_bad_local_copy_is_replaced(tmp_path: Path, data_dir: Path, serve, monkeypatch) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir))
    monkeypatch.setenv("MHCH_DOWNLOAD_BASE_URL", base)
    out = tmp_path / "data"
    (out / "clothing").mkdir(parents=True)
    (out / "clothing" / "test.pkl").write_bytes(b"not the file")
    (result,) = download("clothing", out, roles=["test"])
    assert result.status == DOWNLOADED
    assert (out / "clothing" / "test.pkl").read_bytes() == (data_dir / "clothing" / "test.pkl").read_bytes()


def test_git_blob_id_matches_the_published_tree(data_dir: Path) -> None:
    assert git_blob_id(data_dir / "clothing" / "eval.pkl") == DATASETS["clothing"].file("eval").git_blob


def test_verify_reports_ok_and_absent(tmp_path: Path, data_dir: Path) -> None:
    statuses = {r.path: r.status for r in verify_dataset("makeup2", data_dir)}
    assert statuses == {
        "makeup2/train.pkl": "absent",
        "makeup2/eval.pkl": "ok",
        "makeup2/test.pkl": "ok",
        "makeup2/vocab.pkl": "absent",
    }


class _StallingHandler(http.server.BaseHTTPRequestHandler):
    """Announces a large file, sends its first bytes, then stalls: a download in progress."""

    def do_GET(self) -> None:
        self.send_response(200)
        self.send_header("Content-Length", str(10 << 20))
        self.end_headers()
        self.wfile.write(b"x" * (64 << 10))
        self.wfile.flush()
        time.sleep(30)

    def log_message(self, format: str, *args: object) -> None:
        pass


def _temp_files(folder: Path) -> list[Path]:
    return sorted(folder.glob(f".*{TEMP_SUFFIX}")) if folder.is_dir() else []


def test_sigterm_during_a_download_leaves_no_partial_file(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("no_proxy", "127.0.0.1,localhost")
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _StallingHandler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    out = tmp_path / "data"
    code = (
        "import sys; from mhch.data.download import download_dataset; "
        "download_dataset('clothing', sys.argv[1], base_url=sys.argv[2], roles=['eval'])"
    )
    base = f"http://127.0.0.1:{server.server_address[1]}"
    proc = subprocess.Popen([sys.executable, "-c", code, str(out), base], env=dict(os.environ))
    try:
        deadline = time.monotonic() + 60
        while not _temp_files(out / "clothing"):  # created before the first byte is fetched
            assert proc.poll() is None, "the download ended before it could be interrupted"
            assert time.monotonic() < deadline, "the download never started writing"
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) != 0
    finally:
        proc.kill()
        server.shutdown()
        server.server_close()
    assert _temp_files(out / "clothing") == []
    assert not (out / "clothing" / "eval.pkl").exists()


def test_a_killed_downloads_temp_file_is_removed_by_the_next(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir))
    folder = tmp_path / "data" / "clothing"
    folder.mkdir(parents=True)
    stale = folder / f".eval.pkl.k1ll3d{TEMP_SUFFIX}"  # as atomic_path names it; SIGKILL leaves it
    stale.write_bytes(b"half a file")
    (result,) = download("clothing", tmp_path / "data", base_url=base, roles=["eval"])
    assert result.status == DOWNLOADED
    assert _temp_files(folder) == []

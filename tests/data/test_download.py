"""Downloads from a loopback HTTP server laid out like raw.githubusercontent.com."""

from __future__ import annotations

from pathlib import Path

from download_mirror import SERVED, mirror_clothing

from mhch.data.download import DOWNLOADED, FAILED, PRESENT, git_blob_id, verify_dataset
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
    assert sorted(p.name for p in (out / "clothing").iterdir()) == ["eval.pkl", "test.pkl", "vocab.pkl"]
    # a second run keeps verified files
    again = download("clothing", out, base_url=base, roles=SERVED)
    assert [r.status for r in again] == [PRESENT] * 3


def test_corrupted_download_is_rejected_and_removed(tmp_path: Path, data_dir: Path, serve) -> None:
    base = serve(mirror_clothing(tmp_path / "mirror", data_dir, corrupt="eval"))
    out = tmp_path / "data"
    (result,) = download("clothing", out, base_url=base, roles=["eval"])
    assert result.status == FAILED and "corrupted download (sha256" in result.detail
    assert list((out / "clothing").iterdir()) == []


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

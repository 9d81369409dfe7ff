"""A local mirror of the clothing files laid out like raw.githubusercontent.com, for the
download tests (tests/data) and the `mhch data download` tests (tests/cli); serve it with
the ``serve`` fixture of tests/conftest.py."""

from __future__ import annotations

from pathlib import Path

from mhch.data.registry import DATASETS

SERVED = ("eval", "test", "vocab")  # train.pkl is not staged, so the server answers 404


def mirror_clothing(root: Path, data_dir: Path, corrupt: str | None = None) -> Path:
    """Stage the SERVED clothing files under ``root`` (``corrupt``: flip a byte of that one)."""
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

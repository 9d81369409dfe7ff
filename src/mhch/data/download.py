"""Fetch a dataset's original files from their GitHub repositories, and verify files.

Each file is streamed to a temp file beside its target (:func:`mhch.atomic.atomic_path`),
checked against its sha256 (or, where none is known, its git blob id) and only then renamed
into place, so a failed or corrupted download never leaves a file that looks real. SIGTERM
during a download removes the temp file too (:func:`_sigterm_unwinds`), and what a SIGKILL
left is removed by the next download of that file, under the folder's download lock.
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import urllib.error
import urllib.request
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType

from filelock import FileLock, Timeout

from mhch.atomic import TEMP_SUFFIX, atomic_path
from mhch.data.registry import DataFile, get_spec, resolve_data_dir

DEFAULT_BASE_URL = "https://raw.githubusercontent.com"
BASE_URL_ENV = "MHCH_DOWNLOAD_BASE_URL"
CHUNK = 1 << 20
TIMEOUT_S = 60
DOWNLOAD_LOCK = ".mhch-download.lock"  # in each folder a download writes into

# Outcomes of one file.
PRESENT = "present"  # already there with the right checksum
DOWNLOADED = "downloaded"
FAILED = "failed"
VERIFIED = "ok"
MISMATCH = "mismatch"
ABSENT = "absent"


@dataclass
class FileResult:
    path: str  # relative to the data directory
    status: str
    detail: str = ""


def git_blob_id(path: Path) -> str:
    """SHA-1 of ``b"blob <size>\\0" + content``, as git names the file's content."""
    digest = hashlib.sha1(f"blob {path.stat().st_size}\0".encode())
    with path.open("rb") as f:
        while block := f.read(CHUNK):
            digest.update(block)
    return digest.hexdigest()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(CHUNK):
            digest.update(block)
    return digest.hexdigest()


def checksum_problem(file: DataFile, path: Path) -> str | None:
    """None if ``path`` holds the expected content, else what is wrong."""
    if file.sha256 is not None:
        actual = _sha256(path)
        return None if actual == file.sha256 else f"sha256 {actual} != expected {file.sha256}"
    actual = git_blob_id(path)
    return None if actual == file.git_blob else f"git blob id {actual} != expected {file.git_blob}"


def file_url(file: DataFile, base_url: str) -> str:
    return f"{base_url.rstrip('/')}/{file.repo}/{file.commit}/{file.repo_path}"


def resolve_base_url(base_url: str | None) -> str:
    return base_url or os.environ.get(BASE_URL_ENV) or DEFAULT_BASE_URL


def _fetch(url: str, part: Path) -> None:
    with urllib.request.urlopen(url, timeout=TIMEOUT_S) as response, part.open("wb") as out:
        while block := response.read(CHUNK):
            out.write(block)


@contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """While downloading, SIGTERM raises SystemExit instead of ending the process on the spot,
    so the temp file's cleanup runs. Only from the main thread, and only where nobody installed
    a SIGTERM handler of their own."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def terminate(signum: int, frame: FrameType | None) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextmanager
def _folder_lock(folder: Path) -> Iterator[None]:
    """One download at a time per folder: the stale temp files of a killed download can then be
    told from those of a running one."""
    folder.mkdir(parents=True, exist_ok=True)
    lock = FileLock(folder / DOWNLOAD_LOCK, timeout=0, thread_local=False, is_singleton=False)
    try:
        lock.acquire()
    except Timeout:
        raise ValueError(f"another mhch download is writing into {folder}; wait for it to finish") from None
    try:
        yield
    finally:
        lock.release()


def _remove_stale_parts(target: Path) -> None:
    """Temp files of ``target`` that a killed download left (call with the folder locked)."""
    for stale in target.parent.glob(f".{target.name}.*{TEMP_SUFFIX}"):
        stale.unlink(missing_ok=True)


def download_file(file: DataFile, data_dir: Path, base_url: str) -> FileResult:
    target = data_dir / file.path
    try:
        with _folder_lock(target.parent), _sigterm_unwinds():
            _remove_stale_parts(target)
            return _download_locked(file, target, base_url)
    except ValueError as err:
        return FileResult(file.path, FAILED, str(err))


def _download_locked(file: DataFile, target: Path, base_url: str) -> FileResult:
    if target.is_file() and checksum_problem(file, target) is None:
        return FileResult(file.path, PRESENT)
    if not file.served:
        return FileResult(file.path, FAILED, "no public repository serves this file any more")
    url = file_url(file, base_url)
    try:
        # A failed fetch or checksum removes the temp file; only a verified one is renamed.
        with atomic_path(target) as part:
            _fetch(url, part)
            problem = checksum_problem(file, part)
            if problem is not None:
                raise ValueError(f"corrupted download ({problem})")
    except (OSError, ValueError) as err:  # urllib.error.URLError is an OSError
        reason = f"HTTP {err.code}" if isinstance(err, urllib.error.HTTPError) else str(err)
        return FileResult(file.path, FAILED, f"{url}: {reason}")
    return FileResult(file.path, DOWNLOADED, url)


def download_dataset(
    name: str,
    data_dir: Path | str | None = None,
    base_url: str | None = None,
    roles: Iterable[str] | None = None,
    on_result: Callable[[FileResult], None] | None = None,
) -> list[FileResult]:
    """Download every file of dataset ``name`` (or only those whose role is in ``roles``).

    Failures do not stop the other files; check each result's ``status``.
    """
    spec = get_spec(name, paths_too=False)
    if not spec.files:
        raise ValueError(f"dataset {name!r} has no files to download")
    wanted = None if roles is None else set(roles)
    directory = resolve_data_dir(data_dir)
    base = resolve_base_url(base_url)
    results = []
    for file in spec.files:
        if wanted is not None and file.role not in wanted:
            continue
        result = download_file(file, directory, base)
        if on_result is not None:
            on_result(result)
        results.append(result)
    return results


def verify_dataset(name: str, data_dir: Path | str | None = None) -> list[FileResult]:
    """Check the checksum of every present file of dataset ``name``; absent files are listed too."""
    spec = get_spec(name, paths_too=False)
    directory = resolve_data_dir(data_dir)
    results = []
    for file in spec.files:
        path = directory / file.path
        if not path.is_file():
            results.append(FileResult(file.path, ABSENT))
            continue
        problem = checksum_problem(file, path)
        kind = "sha256" if file.sha256 else "git blob id"
        results.append(
            FileResult(file.path, MISMATCH, problem) if problem else FileResult(file.path, VERIFIED, kind)
        )
    return results

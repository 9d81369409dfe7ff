"""Atomic file writes: the one place that writes a file so that a crash leaves the old file or
the new one, never half of one.

Every writer goes through a temp file in the destination folder (``.NAME.*.tmp``), fsyncs it,
then ``os.replace``s it over the target. :func:`remove_stale_temp_files` cleans up what a killed
writer left behind.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

TEMP_SUFFIX = ".tmp"


def _umask() -> int:
    """The process's umask now: from /proc on Linux (no change to the process), else by setting
    and restoring it (a brief window another thread could see)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _final_mode(path: Path) -> int:
    """mkstemp makes 0600 files; a written file gets what open() would give it (0644 under umask
    022), or the mode of the file it replaces, so a run folder on a shared server stays readable."""
    return path.stat().st_mode & 0o7777 if path.exists() else 0o666 & ~_umask()


def _fsync_path(path: Path) -> None:
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temp path beside ``path`` for writers that need a file name (safetensors,
    matplotlib); on success it is fsynced and renamed over ``path``, on failure removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        _fsync_path(Path(tmp))
        os.chmod(tmp, _final_mode(path))  # after writing: a read-only mode must not stop the writer
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_atomic(path: Path | str, write: Callable[[IO[bytes]], object]) -> None:
    """Call ``write(handle)`` on a binary temp file, then fsync and rename it over ``path``."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        write(handle)
        handle.flush()


def write_bytes_atomic(path: Path | str, data: bytes) -> None:
    write_atomic(path, lambda handle: handle.write(data))


def write_text_atomic(path: Path | str, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


def undefined_as_null(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float (an AUC on a part with one class) as None, in
    nested dicts, lists and tuples too. Python's json would write ``NaN``, which jq, JavaScript
    and strict parsers refuse; every JSON file and ``--json`` output of mhch goes through this."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: undefined_as_null(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [undefined_as_null(v) for v in obj]
    return obj


def dumps_json(obj: Any, **options: Any) -> str:
    """Strict JSON text (no ``NaN``: see :func:`undefined_as_null`), non-ASCII kept as is."""
    return json.dumps(undefined_as_null(obj), ensure_ascii=False, allow_nan=False, **options)


def write_json_atomic(path: Path | str, obj: Any) -> None:
    write_text_atomic(path, dumps_json(obj, indent=2) + "\n")


def write_lines_atomic(path: Path | str, records: Iterable[dict[str, Any]]) -> None:
    """Write a JSON Lines file in one piece."""
    write_text_atomic(path, "".join(dumps_json(r) + "\n" for r in records))


def append_json_line(path: Path | str, record: dict[str, Any]) -> None:
    """Append one JSON line and fsync it (a killed run keeps every line it reported)."""
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(dumps_json(record) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def remove_stale_temp_files(folder: Path | str) -> list[Path]:
    """Delete ``.*.tmp`` files that killed atomic writes left in ``folder``; returns them.
    Call it only while holding the folder's writer lock."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    stale = [p for p in folder.glob(f".*{TEMP_SUFFIX}") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale

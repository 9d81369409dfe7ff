"""Load the published pickles without letting them run code.

The original datasets are pickles made of lists, ints, strings and numpy arrays (and one
``vocab.Vocab`` object). A plain ``pickle.load`` would import and call any global a file
names, so this Unpickler admits only the numpy reconstruction helpers those files need
and maps ``vocab.Vocab`` to an inert attribute holder.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

try:  # numpy >= 2 keeps the implementation in numpy._core
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray as _multiarray  # type: ignore[no-redef]


class UnsafePickleError(ValueError):
    """A pickle asked for a global outside the allow-list."""


class VocabRecord:
    """Stand-in for the original ``vocab.Vocab``: holds its attributes, has no behaviour."""

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    def size(self) -> int:
        return len(getattr(self, "id2token", {}))


# (module, name) -> object; both numpy module spellings occur in the wild.
_ALLOWED: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    ("vocab", "Vocab"): VocabRecord,
}


class RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, source: str) -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"{self._source}: refusing to load global {module}.{name} (not a numpy array or vocab)"
            ) from None


def load_pickles(path: Path | str, count: int) -> list[object]:
    """Read exactly ``count`` consecutive pickles from ``path``.

    Raises UnsafePickleError for a forbidden global and ValueError if the file holds fewer
    ("truncated") or more ("wrong object count") objects, or is otherwise corrupt.
    """
    path = Path(path)
    objects: list[object] = []
    with path.open("rb") as f:
        unpickler = RestrictedUnpickler(f, str(path))
        for index in range(count):
            try:
                objects.append(unpickler.load())
            except UnsafePickleError:
                raise
            except EOFError:
                raise ValueError(
                    f"{path}: truncated: found {index} of {count} pickled objects "
                    "(file ends early or is incomplete)"
                ) from None
            except (pickle.UnpicklingError, ValueError, TypeError, AttributeError, IndexError) as err:
                raise ValueError(f"{path}: corrupt pickle in object {index} of {count}: {err}") from None
        if f.read(1):
            raise ValueError(f"{path}: wrong object count: more than the expected {count} pickled objects")
    return objects

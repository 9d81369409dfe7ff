"""Binary files of a run directory: safetensors weights, the resume checkpoint and the RNG
states it holds; reading a run's JSON files with errors that name them.

The writers go through :mod:`mhch.atomic`, so a run killed mid-write leaves either the old
file or the new one, never half of one.

The resume checkpoint holds only tensors, numbers, strings and containers, so it loads
with ``torch.load(weights_only=True)`` and never unpickles arbitrary objects.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from mhch.atomic import atomic_path, write_atomic


def read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: {what} is not valid JSON ({err})") from None


def save_weights(path: Path, state: dict[str, torch.Tensor]) -> None:
    """Write ``state`` as safetensors, atomically (safetensors needs a file name)."""
    with atomic_path(path) as tmp:
        # safetensors refuses shared or non-contiguous storage: give it plain copies.
        save_file({k: v.detach().cpu().contiguous().clone() for k, v in state.items()}, str(tmp))


def load_weights(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path))
    except FileNotFoundError:
        raise ValueError(f"{path}: weights file is missing") from None
    except Exception as err:  # safetensors raises its own error types for corrupt headers
        raise ValueError(f"{path}: cannot read weights ({err})") from None


def rng_state() -> dict[str, Any]:
    """Python, NumPy and torch generator states in checkpoint-safe types."""
    np_state = np.random.get_state(legacy=False)
    version, internal, gauss = random.getstate()
    return {
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np.asarray(np_state["state"]["key"], dtype=np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: dict[str, Any]) -> None:
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))
    npy = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": npy["bit_generator"],
            "state": {"key": npy["key"].numpy().astype(np.uint32), "pos": npy["pos"]},
            "has_gauss": npy["has_gauss"],
            "gauss": npy["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    write_atomic(path, lambda handle: torch.save(payload, handle))


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: cannot read the resume checkpoint ({err}); delete it to restart") from None
    if not isinstance(payload, dict) or "epoch" not in payload:
        raise ValueError(f"{path}: not a mhch resume checkpoint; delete it to restart")
    return payload

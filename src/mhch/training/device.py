"""The device a run trains on, checked before any work: torch would otherwise raise deep inside
the first ``.to(device)`` (an AssertionError for CUDA on a CPU build)."""

from __future__ import annotations


def check_device(name: str) -> None:
    """Refuse a device torch cannot parse or this machine does not have, before any work
    (torch would raise deep inside the first .to(device))."""
    import torch

    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"device {name!r} is not a torch device (e.g. cpu, cuda, cuda:1, mps)") from None
    if device.type == "meta":
        raise ValueError("device 'meta' holds no data; train on cpu or an accelerator")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device {name!r}: no CUDA device is available here")
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {name!r}: only {count} CUDA device(s) here (cuda:0..{count - 1})")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {name!r}: MPS is not available here")

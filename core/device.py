"""The one place a compute device is chosen: the preferences' Auto / CPU / CUDA / MPS, a
config's device string, a benchmark's flag all go through ``pick_device``."""
from __future__ import annotations

import torch

__all__ = ["pick_device"]


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def pick_device(choice: str = "auto") -> torch.device:
    """The torch device of ``choice`` ('auto', 'cpu', 'cuda', 'cuda:N' or 'mps', any case):
    'auto' takes CUDA, else MPS, else the CPU; asking for an absent CUDA or MPS raises
    ValueError (said before a run starts rather than deep inside it)."""
    name = str(choice).lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "mps" if _mps_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {name!r} was asked for but CUDA is not available")
    if name == "mps" and not _mps_available():
        raise ValueError("device 'mps' was asked for but MPS is not available")
    return torch.device(name)

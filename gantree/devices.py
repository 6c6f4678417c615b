"""``--device`` names -> torch devices: ``auto`` takes a CUDA GPU when one is present, else the CPU."""

from __future__ import annotations

from typing import Literal

import torch

from .errors import UsageError

DeviceName = Literal["auto", "cpu", "cuda"]
"""The values of every ``--device`` option."""


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto`` (a CUDA GPU if there is one, else the CPU), ``cpu``, ``cuda``, ``cuda:N`` or a torch.device
    -> the torch.device; a one-line UsageError for another name or a GPU that is not there."""
    if isinstance(device, torch.device):
        name = str(device)
    elif isinstance(device, str):
        name = device
    else:
        raise UsageError(f"device must be auto, cpu or cuda, got {device!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise UsageError(f"device {name} asked for, but no CUDA device is available (use auto or cpu)")
        try:
            resolved = torch.device(name)
        except RuntimeError:
            raise UsageError(f"device must be auto, cpu or cuda[:N], got {name!r}") from None
        if resolved.index is not None and resolved.index >= torch.cuda.device_count():
            raise UsageError(f"device {name}: only {torch.cuda.device_count()} CUDA device(s) here")
        return resolved
    raise UsageError(f"device must be auto, cpu or cuda, got {name!r}")


def check_device(device: str) -> None:
    """``--device`` must be auto, cpu or cuda, and cuda must be there when asked for."""
    if device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device must be auto, cpu or cuda, got {device}")
    resolve_device(device)

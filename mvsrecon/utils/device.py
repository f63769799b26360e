"""The one place that turns a ``--device`` value into a torch device."""
from __future__ import annotations

import torch

from ..errors import InputError


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """``auto`` (or None) -> cuda when torch sees a GPU, else cpu; ``cpu``, ``cuda``, ``cuda:N`` as given.

    Asking for CUDA without a usable GPU (or for a GPU index that does not exist) is an InputError.
    """
    if name is None or str(name) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError) as e:
        raise InputError(f"unknown device {str(name)!r}", fix="use auto, cpu, cuda or cuda:N") from e
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise InputError(f"--device {name} was asked for, but torch sees no CUDA GPU",
                             fix="use --device cpu (or auto), or install a CUDA build of torch")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise InputError(f"--device {name} was asked for, but torch sees {torch.cuda.device_count()} GPU(s)",
                             fix=f"use cuda:0 .. cuda:{torch.cuda.device_count() - 1}, or cuda")
    return device

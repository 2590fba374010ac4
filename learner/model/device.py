"""The torch device of a run, checked before any work: ``resolve_device("cuda")``."""
from __future__ import annotations

import torch


def resolve_device(name: "str | torch.device") -> torch.device:
    """The torch.device named ``name`` ("cpu", "cuda", "cuda:1", "mps").

    Raises ValueError with one line for an unknown name or an unavailable device
    ("CUDA is not available", a CUDA index beyond the devices present, "MPS is not available").
    """
    if isinstance(name, torch.device):
        dev = name
    else:
        try:
            dev = torch.device(str(name))
        except (RuntimeError, TypeError, ValueError):
            raise ValueError(f"unknown device {name!r} (choose cpu, cuda, cuda:N or mps)") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("CUDA is not available")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) present")
        return dev
    if dev.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError("MPS is not available")
        return dev
    raise ValueError(f"unsupported device {name!r} (choose cpu, cuda, cuda:N or mps)")

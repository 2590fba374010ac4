"""A tiny array shim so that a problem is written once and evaluated on three backends.

A problem's dynamics and costs are written on *lists of components*: ``x[i]`` is a scalar
CasADi expression, a float64 numpy array of shape ``(batch,)`` or a torch tensor of shape
``(batch,)``.  Ordinary arithmetic (+, -, *, /, **) works on all three; the few functions
below are the only other operations a problem may use.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np


class Ops:
    """Backend interface.  ``unpack`` splits a state into components, ``pack`` stacks them."""

    name = "abstract"

    def unpack(self, x: Any) -> list: ...
    def pack(self, parts: Sequence[Any]) -> Any: ...
    def sin(self, a): ...
    def cos(self, a): ...
    def tan(self, a): ...
    def exp(self, a): ...
    def sqrt(self, a): ...
    def tanh(self, a): ...


class CasadiOps(Ops):
    """Symbols: ``x`` is an SX/MX column of shape (n, 1)."""

    name = "casadi"

    def __init__(self):
        import casadi as ca

        self.ca = ca

    def unpack(self, x):
        return [x[i] for i in range(x.shape[0])]

    def pack(self, parts):
        return self.ca.vertcat(*parts)

    def sin(self, a):
        return self.ca.sin(a)

    def cos(self, a):
        return self.ca.cos(a)

    def tan(self, a):
        return self.ca.tan(a)

    def exp(self, a):
        return self.ca.exp(a)

    def sqrt(self, a):
        return self.ca.sqrt(a)

    def tanh(self, a):
        return self.ca.tanh(a)


class NumpyOps(Ops):
    """Batched numpy: ``x`` has shape (batch, n) (or (n,))."""

    name = "numpy"

    def unpack(self, x):
        x = np.asarray(x, dtype=float)
        return [x[..., i] for i in range(x.shape[-1])]

    def pack(self, parts):
        if all(np.ndim(p) == 0 for p in parts):
            return np.array(parts, dtype=float)
        shape = np.broadcast_shapes(*[np.shape(p) for p in parts])
        return np.stack([np.broadcast_to(np.asarray(p, dtype=float), shape) for p in parts], axis=-1)

    sin, cos, tan, exp, sqrt, tanh = (staticmethod(np.sin), staticmethod(np.cos), staticmethod(np.tan),
                                      staticmethod(np.exp), staticmethod(np.sqrt), staticmethod(np.tanh))


class TorchOps(Ops):
    """Batched torch: ``x`` has shape (batch, n); differentiable, any dtype/device."""

    name = "torch"

    def __init__(self):
        import torch

        self.torch = torch

    def unpack(self, x):
        return list(x.unbind(-1))

    def pack(self, parts):
        torch = self.torch
        ref = next((p for p in parts if isinstance(p, torch.Tensor)), None)
        if ref is None:
            return torch.tensor([float(p) for p in parts])
        shape = torch.broadcast_shapes(*[p.shape for p in parts if isinstance(p, torch.Tensor)])
        out = [p.expand(shape) if isinstance(p, torch.Tensor) else ref.new_full(shape, float(p)) for p in parts]
        return torch.stack(out, dim=-1)

    def sin(self, a):
        return self.torch.sin(a) if isinstance(a, self.torch.Tensor) else math.sin(a)

    def cos(self, a):
        return self.torch.cos(a) if isinstance(a, self.torch.Tensor) else math.cos(a)

    def tan(self, a):
        return self.torch.tan(a) if isinstance(a, self.torch.Tensor) else math.tan(a)

    def exp(self, a):
        return self.torch.exp(a) if isinstance(a, self.torch.Tensor) else math.exp(a)

    def sqrt(self, a):
        return self.torch.sqrt(a) if isinstance(a, self.torch.Tensor) else math.sqrt(a)

    def tanh(self, a):
        return self.torch.tanh(a) if isinstance(a, self.torch.Tensor) else math.tanh(a)


_CACHE: dict[str, Ops] = {}


def get_ops(name: str) -> Ops:
    """Return the (cached) backend called ``name``: 'casadi', 'numpy' or 'torch'."""
    if name not in _CACHE:
        cls = {"casadi": CasadiOps, "numpy": NumpyOps, "torch": TorchOps}.get(name)
        if cls is None:
            raise ValueError(f"unknown backend {name!r} (choose casadi, numpy or torch)")
        _CACHE[name] = cls()
    return _CACHE[name]


def ops_for(x: Any) -> Ops:
    """Pick the backend from the type of ``x``."""
    mod = type(x).__module__
    if mod.startswith("torch"):
        return get_ops("torch")
    if mod.startswith("casadi"):
        return get_ops("casadi")
    return get_ops("numpy")

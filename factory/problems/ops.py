"""A tiny array shim so that a problem is written once and evaluated on three backends.

A problem's dynamics and costs are written on *lists of components*: ``x[i]`` is a scalar
CasADi expression, a float64 numpy array of shape ``(batch,)`` or a torch tensor of shape
``(batch,)``.  Ordinary arithmetic (+, -, *, /, **) works on all three; the functions of
:class:`Ops` are the only other operations a problem may use:

* elementwise: ``sin, cos, tan, exp, log, sqrt, tanh, abs``;
* two arguments: ``atan2(y, x)``, ``minimum(a, b)``, ``maximum(a, b)``, ``power(a, b)`` (a
  Python float is accepted for either argument);
* smooth (infinitely differentiable) variants for the solver, whose Newton steps (IPOPT) need
  second derivatives that ``abs``, ``minimum`` and ``maximum`` lack at their kinks:
  ``smooth_abs(x, eps) = sqrt(x^2 + eps^2) - eps`` (0 at 0, between |x| - eps and |x|),
  ``smooth_max(a, b, eps) = (a + b + sqrt((a - b)^2 + eps^2)) / 2`` (between max(a, b) and
  max(a, b) + eps / 2) and ``smooth_min(a, b, eps) = (a + b - sqrt((a - b)^2 + eps^2)) / 2``
  (between min(a, b) - eps / 2 and min(a, b)); ``eps > 0`` in the units of the arguments.

The smooth variants are written once, in :class:`Ops`, on the backend's own ``sqrt``.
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
    def log(self, a): ...
    def sqrt(self, a): ...
    def tanh(self, a): ...
    def abs(self, a): ...
    def atan2(self, y, x): ...
    def minimum(self, a, b): ...
    def maximum(self, a, b): ...
    def power(self, a, b): ...

    # ---- smooth variants, the same formula on every backend ---------------------------
    def smooth_abs(self, x, eps: float):
        """sqrt(x^2 + eps^2) - eps: smooth, 0 at 0, |x| - eps <= value <= |x|."""
        return self.sqrt(x * x + eps * eps) - eps

    def smooth_max(self, a, b, eps: float):
        """(a + b + sqrt((a - b)^2 + eps^2)) / 2: smooth, max(a, b) <= value <= max(a, b) + eps / 2."""
        d = a - b
        return 0.5 * (a + b + self.sqrt(d * d + eps * eps))

    def smooth_min(self, a, b, eps: float):
        """(a + b - sqrt((a - b)^2 + eps^2)) / 2: smooth, min(a, b) - eps / 2 <= value <= min(a, b)."""
        d = a - b
        return 0.5 * (a + b - self.sqrt(d * d + eps * eps))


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

    def log(self, a):
        return self.ca.log(a)

    def sqrt(self, a):
        return self.ca.sqrt(a)

    def tanh(self, a):
        return self.ca.tanh(a)

    def abs(self, a):
        return self.ca.fabs(a)

    def atan2(self, y, x):
        return self.ca.atan2(y, x)

    def minimum(self, a, b):
        return self.ca.fmin(a, b)

    def maximum(self, a, b):
        return self.ca.fmax(a, b)

    def power(self, a, b):
        return self.ca.power(a, b)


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

    sin, cos, tan, exp, log, sqrt, tanh, abs = (
        staticmethod(np.sin), staticmethod(np.cos), staticmethod(np.tan), staticmethod(np.exp),
        staticmethod(np.log), staticmethod(np.sqrt), staticmethod(np.tanh), staticmethod(np.abs))
    atan2, minimum, maximum, power = (staticmethod(np.arctan2), staticmethod(np.minimum),
                                      staticmethod(np.maximum), staticmethod(np.power))


class TorchOps(Ops):
    """Batched torch: ``x`` has shape (batch, n); differentiable, any dtype/device.  A Python
    float argument stays a float (``math``) when no argument is a tensor."""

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

    def _unary(self, a, tensor_fn, float_fn):
        return tensor_fn(a) if isinstance(a, self.torch.Tensor) else float_fn(a)

    def _binary(self, a, b, tensor_fn, float_fn):
        """``tensor_fn`` on two tensors (a float converted to the other's dtype and device)."""
        torch = self.torch
        if not isinstance(a, torch.Tensor) and not isinstance(b, torch.Tensor):
            return float_fn(a, b)
        ref = a if isinstance(a, torch.Tensor) else b
        a, b = (v if isinstance(v, torch.Tensor) else torch.as_tensor(float(v), dtype=ref.dtype, device=ref.device)
                for v in (a, b))
        return tensor_fn(a, b)

    def sin(self, a):
        return self._unary(a, self.torch.sin, math.sin)

    def cos(self, a):
        return self._unary(a, self.torch.cos, math.cos)

    def tan(self, a):
        return self._unary(a, self.torch.tan, math.tan)

    def exp(self, a):
        return self._unary(a, self.torch.exp, math.exp)

    def log(self, a):
        return self._unary(a, self.torch.log, math.log)

    def sqrt(self, a):
        return self._unary(a, self.torch.sqrt, math.sqrt)

    def tanh(self, a):
        return self._unary(a, self.torch.tanh, math.tanh)

    def abs(self, a):
        return self._unary(a, self.torch.abs, abs)

    def atan2(self, y, x):
        return self._binary(y, x, self.torch.atan2, math.atan2)

    def minimum(self, a, b):
        return self._binary(a, b, self.torch.minimum, min)

    def maximum(self, a, b):
        return self._binary(a, b, self.torch.maximum, max)

    def power(self, a, b):
        return self._binary(a, b, self.torch.pow, math.pow)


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

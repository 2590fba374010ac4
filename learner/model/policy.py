"""Neural feedback policy u(t, x) = u_d + s_u * net(scaled t, scaled x).

Conventions (docs/conventions.md): the network maps the scaled input (t, x) through ``depth``
hidden layers of ``width`` units (default 3 x 64, tanh) to a linear output ``o`` of size m;
the control is ``u = u_d + s_u * o`` so that a zero output is the nominal control (hover for
the quadrotor).  Inputs are scaled to [-1, 1] with t -> 2 t / T - 1 and
x -> 2 (x - x_lb) / (x_ub - x_lb) - 1, where (x_lb, x_ub) is the training data's range
(zero-width ranges are widened to 1 so that the scaling never divides by zero).  ``s_u`` is
half the data's range of u, so the supervised loss ``mean(((u_pred - u) / s_u) ** 2)`` is the
MSE on u scaled to [-1, 1].  If the problem declares control bounds (finite on one side or
both, per component), ``u`` is squashed into them with a tanh on each side of u_d
(:func:`squash`): a zero output still gives u_d, and the squashing is the identity to first
order there.

Heads (``head``).  ``"plain"`` (the default, the paper's) is the form above.  ``"lqr-residual"``
(beyond the paper) adds the finite-horizon LQR law of the linearisation at the target and keeps
the network as a residual that vanishes to first order there:

    u = sat(u_d - K(t) (x - x*) + r(t, x)),  r(t, x) = s_u (o(t, x) - o(t, x*) - J_o(t, x*) (x - x*)),

with x* the problem's ``x_target``, o the network output, J_o = do/dx its Jacobian (exact, by
hand through the layers: :meth:`Policy.jacobian`) and K(t) the LQR gain of
:func:`learner.model.lqr.gain_table` (the quadratic approximation of L and M at (x*, u_d)), tabulated
on G knots of [0, T], denser in the boundary layer before T (buffers ``lqr_t`` (G,),
``lqr_K`` (G, m, n) and its slopes ``lqr_dK`` (G, m, n), saved in the state dict; within 1e-4 x
max |K| of the Riccati gain) and interpolated by cubic Hermite polynomials in t (C1; checkpoints
written before the slopes were stored interpolate linearly).  So pi(t, x*) = u_d and dpi/dx(t, x*) = -K(t) for
every t and any weights.  A fresh policy's last layer is zero, so it starts as the LQR
everywhere (the residual is learnt from there).  With
control bounds the pre-squash u goes through the same squashing (mode ``"ud"``): slope 1 and
value u_d at u_d, so both identities stay exact at x* but the law is the LQR only where the
bounds are inactive.  Cost: the anchor o(t, x*), J_o(t, x*) is one network row with min(m, n)
tangents per distinct t: in rollouts, where the whole batch shares t, once per call (the fused
closure: x* rides along as an extra row, plus a fixed number of small ops for its tangents;
a cost per call, not per state: benchmarks/results/sobolev_cost.md); in
supervised training once per distinct sample time (``torch.unique``: the factory's samples lie
on a common time grid), plus an (m, n) matrix-vector product and a gather per sample.  The
rollouts' ``compile=True`` path (folded parameters and the head's constants in one compiled RK
step) covers both heads.

Everything needed to rebuild the policy (sizes, scalings, the problem's description, the
training history, versions) is stored in the checkpoint; :meth:`Policy.load` refuses a
checkpoint made for another problem.
"""
from __future__ import annotations

import math
import platform
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch import nn
from factory.problems import canonical_name, problem_key, from_description
from factory.common.files import atomic_write

CHECKPOINT_FORMAT = "oclearn-policy"
CHECKPOINT_VERSION = 1
SQUASH_MODES = ("ud", "mid")  # output squashing of bounded policies (see squash())
HEADS = ("plain", "lqr-residual")  # output heads (module docstring)
_WIDTH_CAP = 1e15  # an infinite side of the bounds: w tanh(v / w) = v to float precision

ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU, "gelu": nn.GELU,
    "softplus": nn.Softplus,
}


def _vec(v, size: int, name: str) -> torch.Tensor:
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    if arr.size == 1 and size > 1:
        arr = np.full(size, float(arr[0]))
    if arr.shape != (size,):
        raise ValueError(f"{name} must have {size} entries, got {arr.size}")
    return torch.as_tensor(arr, dtype=torch.float64)


def safe_range(lb, ub, min_width: float = 1e-8) -> tuple[np.ndarray, np.ndarray]:
    """(lb, ub) with every zero-width (or inverted / non-finite) component widened to lb +- 0.5."""
    lb = np.asarray(lb, dtype=np.float64).copy()
    ub = np.asarray(ub, dtype=np.float64).copy()
    bad = ~np.isfinite(lb) | ~np.isfinite(ub) | (ub - lb < min_width * np.maximum(1.0, np.abs(lb) + np.abs(ub)))
    mid = np.where(np.isfinite(lb + ub), 0.5 * (lb + ub), 0.0)
    lb[bad], ub[bad] = mid[bad] - 0.5, mid[bad] + 0.5
    return lb, ub


def versions() -> dict[str, str]:
    """Versions recorded in every checkpoint."""
    try:
        from importlib.metadata import version

        own = version("ocfactory")
    except Exception:  # pragma: no cover - not installed
        own = "unknown"
    return {"oclearn": own, "torch": str(torch.__version__), "numpy": str(np.__version__),
            "python": platform.python_version()}


def check_net(width: int, depth: int, activation: str) -> None:
    """ValueError unless ``depth`` hidden layers of ``width`` units of ``activation`` make a network."""
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r} (choose {', '.join(ACTIVATIONS)})")
    if not (int(width) >= 1 and int(depth) >= 1):
        raise ValueError("width and depth must be >= 1")


def _mlp(d_in: int, width: int, depth: int, activation: str, d_out: int) -> nn.Sequential:
    """``depth`` hidden layers of ``width`` units of ``activation`` and a linear output layer."""
    layers: list[nn.Module] = []
    for _ in range(depth):
        layers += [nn.Linear(d_in, width), ACTIVATIONS[activation]()]
        d_in = width
    layers.append(nn.Linear(d_in, d_out))
    return nn.Sequential(*layers)


class Policy(nn.Module):
    """Feedback controller ``u = pi(t, x)``.

    Args:
        n, m: state and control dimensions.
        T: final time [s] of the problem (time scaling t -> 2 t / T - 1).
        x_lb, x_ub: (n,) range of the training states (input scaling).
        u_d: (m,) nominal control, the output for a zero network output.
        u_scale: (m,) half-range of the data's u (output scaling), default 1.
        width, depth, activation: hidden layers.
        u_lb, u_ub: optional (m,) control bounds: the output is tanh-squashed into them.
        problem: the problem's description ``{"problem": name, "params": {...}}``.
        head: ``"plain"`` or ``"lqr-residual"`` (module docstring).
        x_target: (n,) the LQR head's anchor state x* (default: the problem's ``x_target``).
        lqr_times, lqr_gain: (G,) knots [s] and (G, m, n) gains of the LQR head's table (default:
            computed from ``problem`` by :func:`learner.model.lqr.gain_table`, which imports the factory).

    Call with numpy or torch: ``t`` (B,) or a scalar, ``x`` (B, n) -> ``u`` (B, m); an
    unbatched ``x`` (n,) gives ``u`` (m,).  numpy in -> numpy out (no gradient).
    """

    def __init__(self, n: int, m: int, T: float, x_lb: Sequence[float], x_ub: Sequence[float],
                 u_d: Sequence[float] | None = None, u_scale: Sequence[float] | float = 1.0,
                 width: int = 64, depth: int = 3, activation: str = "tanh",
                 u_lb: Sequence[float] | None = None, u_ub: Sequence[float] | None = None,
                 problem: dict | None = None, squash: str = "ud", head: str = "plain",
                 x_target: Sequence[float] | None = None, lqr_times=None, lqr_gain=None, lqr_dgain=None):
        super().__init__()
        check_net(width, depth, activation)
        if not T > 0:
            raise ValueError(f"T must be > 0, got {T}")
        self.n, self.m, self.T = int(n), int(m), float(T)
        self.width, self.depth, self.activation = int(width), int(depth), activation
        self.problem_desc = problem
        self._init_scaling(x_lb, x_ub, u_d, u_scale)
        self._init_bounds(u_lb, u_ub, squash)
        self.net = _mlp(self.n + 1, self.width, self.depth, activation, self.m)
        self.history: dict[str, Any] = {}
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r} (choose {', '.join(HEADS)})")
        self.head = head
        if head == "lqr-residual":
            self._init_lqr_head(problem, x_target, lqr_times, lqr_gain, lqr_dgain)

    def _init_scaling(self, x_lb, x_ub, u_d, u_scale) -> None:
        """Buffers of the input and output scalings: x_lb, x_ub (n,) (zero widths widened,
        :func:`safe_range`), u_d (m,) and u_scale (m,) (non-finite or tiny scales set to 1)."""
        n, m = self.n, self.m
        lb, ub = safe_range(_vec(x_lb, n, "x_lb").numpy(), _vec(x_ub, n, "x_ub").numpy())
        u_scale = np.asarray(_vec(u_scale, m, "u_scale"))
        u_scale = np.where(np.isfinite(u_scale) & (u_scale > 1e-12), u_scale, 1.0)
        self.register_buffer("x_lb", torch.as_tensor(lb, dtype=torch.float32))
        self.register_buffer("x_ub", torch.as_tensor(ub, dtype=torch.float32))
        self.register_buffer("u_d", _vec(np.zeros(m) if u_d is None else u_d, m, "u_d").float())
        self.register_buffer("u_scale", torch.as_tensor(u_scale, dtype=torch.float32))

    def _init_bounds(self, u_lb, u_ub, squash: str) -> None:
        """The squash mode and, if a bound is finite, the buffers u_lb, u_ub (m,) (else None);
        ValueError for bounds the mode cannot squash into."""
        m = self.m
        if squash not in SQUASH_MODES:
            raise ValueError(f"unknown squash {squash!r} (choose {', '.join(SQUASH_MODES)})")
        self.squash = squash
        ulb = torch.full((m,), -math.inf) if u_lb is None else _vec(u_lb, m, "u_lb").float()
        uub = torch.full((m,), math.inf) if u_ub is None else _vec(u_ub, m, "u_ub").float()
        self.bounded = bool(torch.isfinite(ulb).any() or torch.isfinite(uub).any())
        if not self.bounded:
            self.u_lb = self.u_ub = None
            return
        if not bool(torch.all(uub > ulb)):
            raise ValueError("control bounds need u_ub > u_lb")
        if squash == "mid" and not bool(torch.isfinite(ulb).all() and torch.isfinite(uub).all()):
            raise ValueError("squash 'mid' needs two finite bounds per control")
        if squash == "ud" and not bool(torch.all((self.u_d >= ulb) & (self.u_d <= uub))):
            raise ValueError("u_d lies outside the control bounds")
        self.register_buffer("u_lb", ulb)
        self.register_buffer("u_ub", uub)

    def _init_lqr_head(self, problem: dict | None, x_target, lqr_times, lqr_gain, lqr_dgain) -> None:
        """The LQR-residual head's buffers x_target (n,), lqr_t (G,), lqr_K (G, m, n) and lqr_dK
        (G, m, n) or None (missing ones from ``problem``), and a zero last layer."""
        if self.bounded and self.squash != "ud":
            raise ValueError("head 'lqr-residual' needs squash 'ud'")
        if x_target is None or lqr_gain is None or lqr_times is None:
            if not problem:
                raise ValueError("head 'lqr-residual' needs the problem (or x_target, lqr_times and lqr_gain)")
            prob = from_description(problem)
            if x_target is None:
                x_target = prob.x_target
            if lqr_gain is None or lqr_times is None:
                lqr_times, lqr_gain, lqr_dgain = _lqr_table(prob)
        K = torch.as_tensor(np.asarray(lqr_gain, dtype=np.float64))
        tk = torch.as_tensor(np.asarray(lqr_times, dtype=np.float64)).reshape(-1)
        if K.dim() != 3 or K.shape[0] < 2 or tuple(K.shape[1:]) != (self.m, self.n):
            raise ValueError(f"lqr_gain must have shape (G >= 2, {self.m}, {self.n}), got {tuple(K.shape)}")
        if tk.shape[0] != K.shape[0] or not bool(torch.all(tk[1:] > tk[:-1])):
            raise ValueError(f"lqr_times must be {K.shape[0]} increasing knots")
        self.register_buffer("x_target", _vec(x_target, self.n, "x_target").float())
        # float64 until the policy is cast, and kept so in checkpoints
        self.register_buffer("lqr_t", tk)
        self.register_buffer("lqr_K", K)
        if lqr_dgain is not None:  # slopes: cubic Hermite in t; without (older checkpoints): linear
            dK = torch.as_tensor(np.asarray(lqr_dgain, dtype=np.float64))
            if tuple(dK.shape) != tuple(K.shape):
                raise ValueError(f"lqr_dgain must have the shape of lqr_gain {tuple(K.shape)}, got {tuple(dK.shape)}")
            self.register_buffer("lqr_dK", dK)
        else:
            self.lqr_dK = None
        with torch.no_grad():  # a fresh residual is zero: the policy starts as the (saturated) LQR
            self.net[-1].weight.zero_()

    # ------------------------------------------------------------------ construction
    @classmethod
    def for_problem(cls, problem, x_lb=None, x_ub=None, u_scale=1.0, width: int = 64, depth: int = 3,
                    activation: str = "tanh", seed: int | None = None, head: str = "plain") -> "Policy":
        """A fresh policy for a :class:`factory.problems.Problem` (scaling from its x0 box unless
        given; control bounds from the problem; ``head`` as the constructor's)."""
        if seed is not None:
            torch.manual_seed(seed)
        return cls(problem.n, problem.m, problem.T,
                   problem.x0_lb if x_lb is None else x_lb, problem.x0_ub if x_ub is None else x_ub,
                   u_d=problem.u_d, u_scale=u_scale, width=width, depth=depth, activation=activation,
                   u_lb=getattr(problem, "u_lb", None), u_ub=getattr(problem, "u_ub", None),
                   problem=problem.describe(), **head_kwargs(problem, head))

    # ------------------------------------------------------------------ evaluation
    def scale_inputs(self, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """(B,), (B, n) -> (B, n + 1) network input in [-1, 1]."""
        ts = (2.0 / self.T) * t.unsqueeze(-1) - 1.0
        xs = 2.0 * (x - self.x_lb) / (self.x_ub - self.x_lb) - 1.0
        return torch.cat([ts, xs], dim=-1)

    def squash_params(self) -> list[torch.Tensor]:
        """The parameters of the output squashing (see :func:`squash`): [u_d, w_lo, w_hi] for
        ``"ud"``, [mid, half] for the legacy ``"mid"``."""
        if self.squash == "mid":
            return [0.5 * (self.u_ub + self.u_lb), 0.5 * (self.u_ub - self.u_lb)]
        w_lo = (self.u_d - self.u_lb).clamp(min=1e-12, max=_WIDTH_CAP)
        w_hi = (self.u_ub - self.u_d).clamp(min=1e-12, max=_WIDTH_CAP)
        return [self.u_d, w_lo, w_hi]

    def output(self, o: torch.Tensor) -> torch.Tensor:
        """Network output o (B, m) -> control u (B, m)."""
        u = self.u_d + self.u_scale * o
        if self.bounded:
            u = squash(u, [q.to(u.dtype) for q in self.squash_params()], self.squash)
        return u

    def forward(self, t, x):
        """u = pi(t, x).  t: (B,) or scalar [s]; x: (B, n) or (n,) -> u: (B, m) or (m,)."""
        if isinstance(x, torch.Tensor):
            return self._forward_torch(t, x)
        p = next(self.parameters())
        with torch.no_grad():
            xt = torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=p.dtype, device=p.device)
            tt = torch.as_tensor(np.asarray(t, dtype=np.float64), dtype=p.dtype, device=p.device)
            return self._forward_torch(tt, xt).cpu().numpy()

    def _forward_torch(self, t, x: torch.Tensor) -> torch.Tensor:
        single = x.dim() == 1
        if single:
            x = x.unsqueeze(0)
        if x.shape[-1] != self.n:
            raise ValueError(f"x has {x.shape[-1]} components but the policy expects n={self.n}")
        if not isinstance(t, torch.Tensor):
            t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
        t = t.to(dtype=x.dtype).reshape(-1)
        if t.numel() == 1:
            t = t.expand(x.shape[0])
        elif t.shape[0] != x.shape[0]:
            raise ValueError(f"t has {t.shape[0]} entries but x has {x.shape[0]} rows")
        u = self.control(t, x, shared=t.numel() == 1 and x.shape[0] > 1, dedupe=True)
        return u[0] if single else u

    def control(self, t: torch.Tensor, x: torch.Tensor, shared: bool = False, dedupe: bool = False) -> torch.Tensor:
        """u (B, m) from t (B,) [s] (or (1,) with ``shared``) and x (B, n), plain tensor ops (also
        what the export traces).  shared: every row has the same t (the LQR head's anchor is then
        computed once).  dedupe: compute the LQR head's anchor once per distinct t
        (``torch.unique``; eager use only, e.g. supervised batches on a common time grid)."""
        if shared:
            t1 = t.reshape(-1)[:1]
            t = t1.expand(x.shape[0])
        if self.head == "plain":
            return self.output(self.net(self.scale_inputs(t, x)))
        pre = self.u_d + self.u_scale * self.net(self.scale_inputs(t, x))
        N_s, G = self._lqr_terms(t1 if shared else t, x.dtype, dedupe=dedupe and not shared)
        d = x - self.x_target.to(x.dtype)
        pre = pre - N_s - (d @ G[0].t() if G.shape[0] == 1 else torch.einsum("bmn,bn->bm", G, d))
        return squash(pre, [q.to(pre.dtype) for q in self.squash_params()], self.squash) if self.bounded else pre

    def _lqr_terms(self, t: torch.Tensor, dtype: torch.dtype, dedupe: bool = False,
                   mode: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
        """The LQR head's anchor at t (A,): s_u o(t, x*) (A, m) and G = K(t) + s_u J_o(t, x*)
        (A, m, n), so that pre-squash u = u_d + s_u o(t, x) - s_u o(t, x*) - G (x - x*).
        dedupe: evaluate once per distinct t and gather (eager only)."""
        if (dedupe and t.shape[0] > 1 and not t.requires_grad  # unique has no derivative (t from an ODE solver may carry one)
                and not (torch.jit.is_tracing() or torch.compiler.is_compiling())):
            tu, inv = torch.unique(t, return_inverse=True)
            if 2 * tu.shape[0] <= t.shape[0]:
                N_s, G = self._lqr_terms(tu, dtype, mode=mode)
                return N_s[inv], G[inv]
        xs = self.x_target.to(dtype)
        o_s, J_s = self._net_jet(t, xs.expand(t.shape[0], self.n), mode)
        su = self.u_scale.to(dtype)
        return su * o_s, self.lqr_gain(t) + su.unsqueeze(-1) * J_s

    def breakpoints(self) -> np.ndarray | None:
        """Times [s] (K,) where u(t, x) is not smooth in t (the LQR head's gain knots: its gain is
        a piecewise cubic, C1 at the knots, or piecewise linear in checkpoints written before),
        for integrators that restart there; None for the plain head."""
        return None if self.head == "plain" else self.lqr_t.detach().cpu().double().numpy()

    def lqr_gain(self, t) -> torch.Tensor:
        """The LQR head's K(t): t (A,) [s] -> (A, m, n), cubic Hermite interpolation in the table
        (``lqr_t``, ``lqr_K``, slopes ``lqr_dK``; linear without slopes), held constant outside
        [0, T]."""
        if self.head != "lqr-residual":
            raise ValueError("lqr_gain needs head 'lqr-residual'")
        return interp_gain(self.lqr_t, self.lqr_K, t, dK=self.lqr_dK)

    def _net_jet(self, t: torch.Tensor, x: torch.Tensor, mode: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
        """Network output o (A, m) and its exact Jacobian do/dx (A, m, n) at t (A,), x (A, n).

        mode ``"forward"``: n tangents pushed through the layers with the activations (about
        n + 1 network evaluations); ``"reverse"``: m cotangents pulled back after the forward
        pass (about m + 1); ``"auto"``: reverse when m <= n.  Both are plain tensor ops,
        differentiable in the parameters."""
        if mode == "auto":
            mode = "reverse" if self.m <= self.n else "forward"
        if mode == "reverse":
            return self._net_jac_reverse(t, x)
        mods = list(self.net)
        a = 2.0 / (self.x_ub - self.x_lb).to(x.dtype)
        h, dh = self.scale_inputs(t, x), None
        for i in range(0, len(mods) - 1, 2):
            z = mods[i](h)
            W = mods[i].weight
            dz = (W[:, 1:] * a).t() if dh is None else dh @ W.t()  # (n, w) then (A, n, w)
            h = mods[i + 1](z)
            dh = _act_grad(self.activation, z, h).unsqueeze(-2) * dz
        o = mods[-1](h)
        return o, (dh @ mods[-1].weight.t()).transpose(-1, -2)

    def _net_jac_reverse(self, t: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`_net_jet` in reverse mode: the forward pass, then the m output rows pulled back."""
        mods = list(self.net)
        h, zs, hs = self.scale_inputs(t, x), [], []
        for i in range(0, len(mods) - 1, 2):
            z = mods[i](h)
            h = mods[i + 1](z)
            zs.append(z)
            hs.append(h)
        o = mods[-1](h)
        g = mods[-1].weight  # (m, w), then (A, m, w)
        for j in range(len(zs) - 1, -1, -1):
            g = g * _act_grad(self.activation, zs[j], hs[j]).unsqueeze(-2)
            W = mods[2 * j].weight
            g = g @ (W[:, 1:] * (2.0 / (self.x_ub - self.x_lb)).to(x.dtype) if j == 0 else W)
        return o, g

    def jacobian(self, t: torch.Tensor, x: torch.Tensor, mode: str = "auto") -> tuple[torch.Tensor, torch.Tensor]:
        """u = pi(t, x) (B, m) and its exact state Jacobian du/dx (B, m, n) for t (B,) [s], x (B, n)
        (differentiable in the parameters; ``mode`` as :meth:`_net_jet`: about min(m, n) + 1
        network evaluations, twice that for the LQR head whose anchor depends on each row's t).
        u is bit-identical to ``control(t, x)`` for the plain head."""
        o, Jo = self._net_jet(t, x, mode)
        su = self.u_scale.to(x.dtype)
        pre = self.u_d + su * o
        Jp = su.unsqueeze(-1) * Jo
        if self.head == "lqr-residual":
            N_s, G = self._lqr_terms(t, x.dtype, dedupe=True, mode=mode)
            pre = pre - N_s - torch.einsum("bmn,bn->bm", G, x - self.x_target.to(x.dtype))
            Jp = Jp - G
        if not self.bounded:
            return pre, Jp
        S = [q.to(pre.dtype) for q in self.squash_params()]
        return squash(pre, S, self.squash), squash_slope(pre, S, self.squash).unsqueeze(-1) * Jp

    def fused_params(self) -> list[torch.Tensor]:
        """The folded parameters [Wx (n, w), wt (w,), b1 (w,), W2^T, b2, ..., WL^T (w, m), bL (m,)]
        (+ [mid, half] of the bounds): the input scaling, the time input and the output scaling
        folded into the first and last layers, differentiably (gradients reach the parameters)."""
        lin = [mod for mod in self.net if isinstance(mod, nn.Linear)]
        W1, b1 = lin[0].weight, lin[0].bias
        dtype = W1.dtype
        a = (2.0 / (self.x_ub - self.x_lb)).to(dtype)  # x_scaled = a * x + c
        c = (-2.0 * self.x_lb / (self.x_ub - self.x_lb) - 1.0).to(dtype)
        out = [(W1[:, 1:] * a).t(), W1[:, 0] * (2.0 / self.T), b1 + W1[:, 1:] @ c - W1[:, 0]]
        for mod in lin[1:-1]:
            out += [mod.weight.t(), mod.bias]
        su = self.u_scale.to(dtype)
        out += [(lin[-1].weight * su.unsqueeze(1)).t(), lin[-1].bias * su + self.u_d.to(dtype)]
        if self.bounded:
            out += [q.to(dtype) for q in self.squash_params()]
        return out

    def fused(self) -> Callable[[float, torch.Tensor], torch.Tensor]:
        """A fast closure ``u(t: float, x (B, n))`` for rollouts with one time for the batch:
        ``depth + 1`` matrix products and ``depth`` activations per call (see fused_params); the
        LQR head adds its anchor, once per call (:func:`fused_lqr_apply`)."""
        P = self.fused_params()
        act = self.activation
        depth, mode = self.depth, self.squash if self.bounded else None
        if self.head == "plain":
            return lambda t, x: fused_apply(P, t, x, act, depth, mode)
        H = self.head_constants(P[0].dtype)
        knots = self.lqr_t.tolist()
        return lambda t, x: fused_lqr_apply(P, H, t, x, act, depth, mode, knots)

    def head_constants(self, dtype: torch.dtype | None = None) -> tuple:
        """The LQR-residual head's constants (x_target (n,), lqr_t (G,), lqr_K (G, m, n), u_d (m,)
        and, for a cubic table, lqr_dK (G, m, n)) in ``dtype`` (default: the parameters'): the
        ``H`` of :func:`fused_lqr_apply`; () for the plain head."""
        if self.head == "plain":
            return ()
        dtype = dtype or next(self.parameters()).dtype
        H = [self.x_target, self.lqr_t, self.lqr_K, self.u_d] + ([self.lqr_dK] if self.lqr_dK is not None else [])
        return tuple(h.to(dtype) for h in H)

    # ------------------------------------------------------------------ persistence
    def config(self) -> dict[str, Any]:
        """Constructor arguments (JSON-serialisable)."""
        return {"n": self.n, "m": self.m, "T": self.T, "x_lb": self.x_lb.tolist(), "x_ub": self.x_ub.tolist(),
                "u_d": self.u_d.tolist(), "u_scale": self.u_scale.tolist(), "width": self.width,
                "depth": self.depth, "activation": self.activation,
                "u_lb": self.u_lb.tolist() if self.bounded else None,
                "u_ub": self.u_ub.tolist() if self.bounded else None, "problem": self.problem_desc,
                "squash": self.squash, "head": self.head,
                "x_target": self.x_target.tolist() if self.head != "plain" else None}

    def checkpoint(self, extra: dict | None = None) -> dict[str, Any]:
        keep = ("lqr_t", "lqr_K", "lqr_dK")  # the LQR head's table keeps its precision
        state = {k: v.detach().cpu().float() if v.is_floating_point() and k not in keep else v.detach().cpu()
                 for k, v in self.state_dict().items()}
        ck = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "config": self.config(),
              "state_dict": state, "problem": self.problem_desc, "history": self.history,
              "versions": versions()}
        if extra:
            ck.update(extra)
        return ck

    def save(self, path, extra: dict | None = None) -> None:
        """Write a checkpoint atomically (``factory.common.files.atomic_write``): a crash or a full disk
        never leaves a half-written policy or a temporary file; the latter raises
        ``factory.common.files.DiskFull``, and a device or directory path is refused (ValueError)."""

        with atomic_write(path, "policy checkpoint") as tmp:
            torch.save(self.checkpoint(extra), tmp)

    @staticmethod
    def read_checkpoint(path) -> dict[str, Any]:
        """The raw checkpoint dict (raises ValueError if it is not an oclearn policy)."""
        try:
            ck = torch.load(path, map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise
        except Exception as e:
            raise ValueError(f"{path}: not a readable policy checkpoint ({type(e).__name__})") from None
        if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{path}: not an oclearn policy checkpoint")
        if int(ck.get("version", 0)) > CHECKPOINT_VERSION:
            raise ValueError(f"{path}: checkpoint version {ck['version']} is newer than this oclearn "
                             f"({CHECKPOINT_VERSION})")
        return ck

    @classmethod
    def from_checkpoint(cls, ck: dict, problem=None) -> "Policy":
        cfg = dict(ck["config"])
        cfg.setdefault("squash", "mid")  # checkpoints from before "ud" squashed around the bounds' middle
        if problem is not None:
            check_problem(cfg.get("problem"), problem)
        if cfg.get("head", "plain") != "plain":  # the gain table comes with the state dict
            cfg["lqr_times"], cfg["lqr_gain"] = ck["state_dict"]["lqr_t"], ck["state_dict"]["lqr_K"]
            cfg["lqr_dgain"] = ck["state_dict"].get("lqr_dK")  # None: a linear table (older checkpoints)
        pi = cls(**cfg)
        pi.load_state_dict(ck["state_dict"])
        pi.history = ck.get("history") or {}
        pi.versions = ck.get("versions") or {}
        return pi

    @classmethod
    def load(cls, path, problem=None, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> "Policy":
        """Load a checkpoint.  ``problem`` (a Problem or a description dict), if given, must be the
        one the policy was trained for, else ValueError.  Returns the policy in eval mode."""
        pi = cls.from_checkpoint(cls.read_checkpoint(path), problem=problem)
        return pi.to(device=device, dtype=dtype).eval()

    def make_problem(self):
        """Rebuild the problem this policy was trained for (imports the factory)."""
        if not self.problem_desc:
            raise ValueError("this policy records no problem")

        return from_description(self.problem_desc)

    def extra_repr(self) -> str:
        name = (self.problem_desc or {}).get("problem", "?")
        return f"problem={name}, n={self.n}, m={self.m}, T={self.T}, bounded={self.bounded}, head={self.head}"


def _lqr_table(problem):
    """:func:`learner.model.lqr.gain_table` of ``problem``: (times (G,), gains (G, m, n), slopes)."""
    from learner.model.lqr import gain_table  # lazy: CasADi and scipy, which deploying a policy does not need

    return gain_table(problem)


def head_kwargs(problem, head: str) -> dict[str, Any]:
    """Constructor arguments of ``head`` for a Problem: {} for "plain", its x_target and LQR gain
    table (:func:`learner.model.lqr.gain_table`) for "lqr-residual"."""
    if head not in HEADS:
        raise ValueError(f"unknown head {head!r} (choose {', '.join(HEADS)})")
    if head == "plain":
        return {}
    times, gains, slopes = _lqr_table(problem)
    return {"head": head, "x_target": np.asarray(problem.x_target, float), "lqr_times": times, "lqr_gain": gains,
            "lqr_dgain": slopes}


def interp_gain(tk: torch.Tensor, K: torch.Tensor, t, knots: "list[float] | None" = None,
                dK: "torch.Tensor | None" = None) -> torch.Tensor:
    """Interpolation of a gain table, knots tk (G,) [s], K (G, m, n) and slopes dK (G, m, n)
    [1/s] (cubic Hermite: C1 in t; None: linear), at t [s]: a float (-> (m, n); ``knots``: tk
    as a list, for a bisection in Python) or a tensor (A,) (-> (A, m, n); the interval found by
    counting the inner knots <= t, O(A G) comparisons, which ONNX exports, unlike
    searchsorted); constant outside [tk[0], tk[-1]]."""
    G = K.shape[0]
    if isinstance(t, (int, float)):
        import bisect

        ks = knots if knots is not None else tk.tolist()
        i = min(max(bisect.bisect_right(ks, float(t)) - 1, 0), G - 2)
        h = ks[i + 1] - ks[i]
        s = min(max((float(t) - ks[i]) / h, 0.0), 1.0)
        if dK is None:
            return K[i] * (1.0 - s) + K[i + 1] * s
        return _hermite_mix(s, h, K[i], K[i + 1], dK[i], dK[i + 1])
    t = t.reshape(-1).to(tk.dtype)
    i = (t.unsqueeze(-1) >= tk[1:-1]).sum(-1)
    t0, t1 = tk[i], tk[i + 1]
    s = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0).reshape(-1, 1, 1).to(K.dtype)
    if dK is None:
        return K[i] * (1.0 - s) + K[i + 1] * s
    return _hermite_mix(s, (t1 - t0).reshape(-1, 1, 1).to(K.dtype), K[i], K[i + 1], dK[i], dK[i + 1])


def _hermite_mix(s, h, K0, K1, dK0, dK1):
    """The cubic Hermite interpolant at the fraction s of an interval of length h [s] between
    values K0, K1 and slopes dK0, dK1 (floats or tensors that broadcast)."""
    s2 = s * s
    s3 = s2 * s
    return (2 * s3 - 3 * s2 + 1) * K0 + (s3 - 2 * s2 + s) * h * dK0 + (3 * s2 - 2 * s3) * K1 + (s3 - s2) * h * dK1


def _act_grad(name: str, z: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """The derivative of activation ``name`` at z (h = act(z)), element-wise, exact for torch's
    default parameters (ELU alpha 1, exact-erf GELU, Softplus beta 1 / threshold 20)."""
    if name == "tanh":
        return 1.0 - h * h
    if name == "relu":
        return (z > 0).to(z.dtype)
    if name == "elu":
        return torch.where(z > 0, torch.ones_like(z), h + 1.0)
    if name == "silu":
        s = torch.sigmoid(z)
        return s * (1.0 + z * (1.0 - s))
    if name == "gelu":
        return (0.5 * (1.0 + torch.erf(z * (1.0 / math.sqrt(2.0))))
                + z * torch.exp(-0.5 * z * z) * (1.0 / math.sqrt(2.0 * math.pi)))
    if name == "softplus":
        return torch.where(z > 20.0, torch.ones_like(z), torch.sigmoid(z))
    raise ValueError(f"unknown activation {name!r}")


_TANH_A = (4.89352455891786e-03, 6.37261928875436e-04, 1.48572235717979e-05, 5.12229709037114e-08,
           -8.60467152213735e-11, 2.00018790482477e-13, -2.76076847742355e-16)
_TANH_B = (4.89352518554385e-03, 2.26843463243900e-03, 1.18534705686654e-04, 1.19825839466702e-06)


def rational_tanh(x: torch.Tensor) -> torch.Tensor:
    """float32-accurate tanh (Eigen's 13/6 rational approximation, a few ulp in float32).

    Only element-wise + and *, so inside a torch.compile-d graph it fuses with its neighbours
    into one vectorised loop (the library tanh is the most expensive op of a rollout on CPU).
    Not accurate enough for float64 computations.  Its gradient is tanh's, 1 - y^2 of the
    value y (one multiply-add in the backward pass instead of the rational's derivative)."""
    x_in, x = x, x.detach().clamp(-7.90531110763549805, 7.90531110763549805)
    x2 = x * x
    p = x2 * _TANH_A[6] + _TANH_A[5]
    for a in _TANH_A[4::-1]:
        p = p * x2 + a
    q = x2 * _TANH_B[3] + _TANH_B[2]
    for b in _TANH_B[1::-1]:
        q = q * x2 + b
    y = x * p / q
    return y + (x_in - x_in.detach()) * (1.0 - y * y)  # the value y, the gradient (1 - y^2)


def squash(u: torch.Tensor, S: Sequence[torch.Tensor], mode: str) -> torch.Tensor:
    """Squash u (B, m) into the control bounds, smoothly and differentiably (a hard clip would
    zero the gradients).

    ``"ud"`` (S = [u_d, w_lo, w_hi]): each side of u_d its own scaled tanh,
    u = u_d + w tanh((u - u_d) / w) with w = w_hi above u_d and w_lo below (w = the distance from
    u_d to that bound; an infinite bound is capped at 1e15, i.e. the identity), so a zero
    network output gives u_d, the slope at u_d is 1, and one-sided and infinite bounds work (the
    two sides meet with equal value, slope and curvature). ``"mid"`` (S = [mid, half]): the
    former form, mid + half tanh((u - mid) / half), kept for checkpoints written before."""
    if mode == "mid":
        mid, half = S
        return mid + half * torch.tanh((u - mid) / half)
    u_d, w_lo, w_hi = S
    v = u - u_d
    w = torch.where(v >= 0, w_hi, w_lo)
    return u_d + w * torch.tanh(v / w)


def squash_slope(u: torch.Tensor, S: Sequence[torch.Tensor], mode: str) -> torch.Tensor:
    """d squash(u) / du (B, m), element-wise (the Jacobian of :func:`squash` is diagonal)."""
    if mode == "mid":
        mid, half = S
        return 1.0 - torch.tanh((u - mid) / half) ** 2
    u_d, w_lo, w_hi = S
    v = u - u_d
    w = torch.where(v >= 0, w_hi, w_lo)
    return 1.0 - torch.tanh(v / w) ** 2


def fused_lqr_apply(P: Sequence[torch.Tensor], H: Sequence[torch.Tensor], t, x: torch.Tensor,
                    activation: str, depth: int, bounded: "str | None",
                    knots: "list[float] | None" = None) -> torch.Tensor:
    """u (B, m) of the LQR-residual head from the folded parameters P and H = [x_target (n,),
    lqr_t (G,), lqr_K (G, m, n), u_d (m,), lqr_dK (G, m, n) or None], t shared by the batch (a float or a 0-d tensor),
    x (B, n) (``knots``: lqr_t as a list, see :func:`interp_gain`):
    u = sat(N(x) - N(x*) + u_d - (K(t) + J_N(x*)) (x - x*)) with N = u_d + s_u o the plain
    pre-squash output.  The anchor x* rides along as an extra first row of the batch's forward
    pass, and its n tangents are pushed through the layers beside it, once per call."""
    xs, tk, K, u_d = H[:4]
    dK = H[4] if len(H) > 4 else None
    act = torch.tanh if activation == "tanh" else ACTIVATIONS[activation]()
    X = torch.cat([xs.unsqueeze(0), x])  # (B + 1, n)
    b1 = torch.add(P[2], P[1], alpha=t) if isinstance(t, (int, float)) else P[2] + t * P[1]
    z = torch.addmm(b1, X, P[0])
    h = act(z)
    dh = _act_grad(activation, z[:1], h[:1]) * P[0]  # (n, w): the tangents of row x*
    for i in range(depth - 1):
        z = torch.addmm(P[4 + 2 * i], h, P[3 + 2 * i])
        h = act(z)
        dh = _act_grad(activation, z[:1], h[:1]) * (dh @ P[3 + 2 * i])
    k = 3 + 2 * (depth - 1)
    N = torch.addmm(P[k + 1], h, P[k])  # (B + 1, m), row 0 at x*
    G = interp_gain(tk, K, t if isinstance(t, (int, float)) else t.reshape(1), knots, dK).reshape(K.shape[1:])
    G = G + (dh @ P[k]).t()  # K(t) + J_N(t, x*)
    pre = N[1:] - (N[:1] - u_d) - (x - xs) @ G.t()
    return squash(pre, P[k + 2:], bounded) if bounded else pre


def fused_apply(P: Sequence[torch.Tensor], t, x: torch.Tensor, activation: str, depth: int,
                bounded: "str | None", fast_tanh: bool = False) -> torch.Tensor:
    """u (B, m) from the folded parameters P of :meth:`Policy.fused_params`; t a float or a 0-d
    tensor shared by the batch, x (B, n).  Pure (no module state), so torch.compile can trace it.
    bounded: the squash mode (``"ud"`` / ``"mid"``) of a bounded policy, None (or False) otherwise.
    fast_tanh: use :func:`rational_tanh` (float32 compiled rollouts)."""
    if activation == "tanh":
        act = rational_tanh if fast_tanh else torch.tanh
    else:
        act = ACTIVATIONS[activation]()
    b1 = torch.add(P[2], P[1], alpha=t) if isinstance(t, (int, float)) else P[2] + t * P[1]
    h = act(torch.addmm(b1, x, P[0]))
    for i in range(depth - 1):
        h = act(torch.addmm(P[4 + 2 * i], h, P[3 + 2 * i]))
    k = 3 + 2 * (depth - 1)
    u = torch.addmm(P[k + 1], h, P[k])
    if bounded:
        u = squash(u, P[k + 2:], bounded)
    return u


def check_problem(recorded: dict | None, problem) -> None:
    """Raise ValueError unless ``problem`` (a Problem or a description dict) is the one
    ``recorded`` describes (``factory.problems.problem_key``: aliases resolved, floats to 12 digits)."""
    import json


    # Descriptions on both sides, without the control bounds that Problem.key() adds: checkpoints
    # and data files record only describe() ({"problem", "params"}), so a key with bounds could
    # never match a recorded one.  The built-in problems' bounds are constructor parameters (the
    # satellite's u_max, the quadrotor's u_lb / u_ub) and so part of params and of this check;
    # only bounds set by hand on an instance, which no description records, go unchecked.
    want = problem.describe() if hasattr(problem, "describe") else problem
    if recorded is None or problem_key(recorded) == problem_key(want):
        return

    def show(desc: dict) -> str:
        return f"{canonical_name(str(desc.get('problem')))} {json.dumps(desc.get('params', {}), sort_keys=True)}"

    raise ValueError(f"policy was trained for problem {show(recorded)}, not {show(want)}")

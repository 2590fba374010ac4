"""A policy's closed loops as initial guesses for the factory's solves.

``factory.run.generate.generate(..., guesses=PolicyGuesses(policy))`` solves each state from the
policy's closed loop from it (states at the collocation grid's nodes, the policy's controls
there, the loop's cost for the guard of :func:`factory.solver.collocation.solve_guessed`): a
near-optimal policy's loop is a few IPOPT iterations from the optimum.  Used by ``ocfactory
generate --guess-policy`` and, opt-in (``--policy-guesses``), by the adaptive rounds
(:mod:`learner.workflows.adaptive`), whose new states lie on the current policy's loops.  The factory
itself stays free of torch: it only calls the source.
"""
from __future__ import annotations

import numpy as np
from factory.solver.collocation import node_times
from learner.evaluation.closed_loop import EvalConfig, policy_controller, saturates, simulate, widened_box

__all__ = ["PolicyGuesses"]


class PolicyGuesses:
    """A guess source (see ``factory.run.generate.generate``): the closed loops of ``policy``.

    policy: a :class:`learner.model.policy.Policy` for the problem being solved.
    label: recorded in the file's request (default "policy").
    rtol: tolerance of the closed-loop integration (DOP853; atol the same): the loop is a guess,
        and its cost need only be good enough for the guard (a few 1e-3 relative).
    batch: loops integrated together (memory: batch x nodes x (n + m) floats).
    reach_box: a loop is frozen (and gives no guess) once a component leaves a few times the
        initial-state box widened by this many half-widths per side, as in the adaptive rounds'
        simulation (:func:`learner.workflows.adaptive.reached_states`), so one runaway loop does not
        shrink the step that the whole batch shares.
    """

    def __init__(self, policy, label: str = "policy", rtol: float = 1e-6, batch: int = 1024,
                 reach_box: float = 10.0):
        self.policy, self.label, self.rtol, self.batch = policy, str(label), float(rtol), int(batch)
        self.reach_box = float(reach_box)

    def __call__(self, problem, options, x0s: np.ndarray, t0s: np.ndarray) -> list:
        """B entries (x0s (B, n), t0s (B,)): (t (K,), x (K, n), u (K, m), J) per state, None for a
        loop that ran away (or a batch whose integration failed)."""


        ctrl = policy_controller(self.policy)
        sat = (lambda u: u) if saturates(ctrl, problem) else problem.saturate
        x0s, t0s = np.atleast_2d(np.asarray(x0s, float)), np.asarray(t0s, float).reshape(-1)
        out: list = [None] * len(x0s)
        cfg = EvalConfig(rtol=self.rtol, atol=self.rtol, blowup=widened_box(problem, self.reach_box)[2])
        for t0 in np.unique(t0s):
            ts = node_times(problem, options, float(t0))  # (K,)
            group = np.flatnonzero(t0s == t0)
            for s in range(0, len(group), self.batch):
                ids = group[s:s + self.batch]
                cl = simulate(problem, ctrl, x0s[ids], float(t0), config=cfg, t_eval=ts)
                X = cl.X  # (b, K, n)
                if X is None or X.shape[1] != len(ts):
                    continue  # the integration failed: these states are solved without guesses
                U = np.stack([sat(np.asarray(ctrl(float(t), X[:, k]), float)) for k, t in enumerate(ts)],
                             axis=1)  # (b, K, m)
                for j, i in enumerate(ids):
                    if np.isfinite(cl.J[j]) and np.all(np.isfinite(X[j])) and np.all(np.isfinite(U[j])):
                        out[int(i)] = (ts, X[j], U[j], float(cl.J[j]))
        return out

"""The recipes of ``oclearn pretrain`` and ``oclearn finetune``: the measured best one by default,
the paper's on request.

``"best"`` chooses from what the problem and the data allow (docs/results.md, "Gain loss and
LQR-residual head", measured by ``python -m benchmarks.beyond_paper`` and
``python -m benchmarks.default_recipe``):

* **pre-training**, on a problem without a finite control bound whose linearisation at the
  target gives an LQR gain: the LQR-residual head; with the gain (Sobolev) loss, weight 1, and
  :data:`GAIN_EPOCHS` epochs where the training file holds feedback gains (``ocfactory generate
  --gains``).  With a control bound: the paper's plain head and loss (both methods are exact only
  where no bound is active; the gain loss measured harmful on a bang-bang problem).
* **fine-tuning**: the batch mean of log J (:class:`~learner.training.config.FinetuneConfig`).

``"paper"`` is the paper's recipe: plain head, MSE on u, the problem's epochs; fine-tuning on
the batch mean of J.  Options given explicitly (``--head``, ``--gain-weight``, ``--epochs``,
``--loss``) win over either recipe.
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from factory.problems import from_description
from learner.training.config import FinetuneConfig, SLConfig
from learner.training.data import Samples, load_samples
from learner.training.train import check_gain_data

RECIPES = ("best", "paper")
#: SL epochs of the best recipe when it uses the gain loss (3x the paper's satellite epochs; the
#: counts compared: benchmarks/results/beyond_paper.md and default_recipe.md)
GAIN_EPOCHS = 300
#: gain-loss weight of the best recipe
GAIN_WEIGHT = 1.0


def unbounded(problem) -> bool:
    """Whether ``problem`` has no finite control bound: the best recipes (here and ``oclearn
    fit``'s) then use the LQR-residual head and, on data with feedback gains, the gain (Sobolev)
    SL loss; with bounds, the plain head and loss.

    Why: both methods are exact only where no bound is active.  The head is the LQR of the
    linearisation plus a residual; the gains are the neighbouring-extremal ones
    (:mod:`factory.solver.gains`), exact du*/dx while the set of saturated controls does not
    change and blind to how the switching times move with x.  Without bounds they pay off; with
    bounds active on much of the paths the gain loss misleads the fit, and the head can let a
    closed loop leave the region its linearisation describes (the cart-pole's pole falls from
    some states).  The comparisons are in benchmarks/results (fit_spring_chain.md,
    beyond_paper.md, fit_vanderpol.md, fit_cartpole.md)."""
    bounds = (getattr(problem, "u_lb", None), getattr(problem, "u_ub", None))
    return not any(b is not None and np.isfinite(np.asarray(b, float)).any() for b in bounds)


def lqr_gain_problem(problem) -> str | None:
    """Why the finite-horizon LQR of ``problem``'s linearisation at the target cannot be built
    (R = L_uu / 2 not positive definite, or a Riccati solution that fails or is not finite);
    None when it can."""
    from learner.model.lqr import LQRController, linearise  # lazy: CasADi and scipy

    try:
        R = linearise(problem)[3]
        np.linalg.cholesky(0.5 * (R + R.T))
        K = LQRController(problem).K(0.0)
    except (np.linalg.LinAlgError, ValueError, ArithmeticError) as e:
        return f"no LQR gain at the target ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else 'singular'})"
    if not np.all(np.isfinite(K)):
        return "no LQR gain at the target (the Riccati solution is not finite)"
    return None


def has_gains(samples: Samples) -> bool:
    """Whether every sample of ``samples`` has a finite feedback gain."""
    return samples.gain is not None and bool(np.isfinite(samples.gain).all())


def missing_gains(samples: Samples) -> str:
    """Why ``samples`` offer no gain loss: no gains in the file, or how many are not finite."""
    if samples.gain is None:
        return "the file holds no feedback gains"
    bad = int((~np.isfinite(samples.gain).reshape(len(samples.gain), -1).all(axis=1)).sum())
    return f"the file's gains are not finite at {bad} of {len(samples.gain)} samples (their Riccati solve failed)"


def sl_choice(problem, gains: bool, recipe: str, given: dict[str, Any],
              why_no_gains: str = "the file holds no feedback gains") -> tuple[dict[str, Any], str]:
    """The :class:`SLConfig` fields ``recipe`` sets for ``problem`` and a training file with
    (``gains``) or without finite feedback gains (``why_no_gains`` says which), those in
    ``given`` left out, and the one line that says which recipe and why."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r} (choose {', '.join(RECIPES)})")
    if recipe == "paper":
        return {}, "recipe paper: the paper's plain SL (plain head, MSE on u)"
    if not unbounded(problem):
        return {}, ("recipe best: plain head and MSE on u, as the paper's (the problem has a control bound; "
                    "the LQR-residual head and the gain loss are exact only where none is active)")
    why_not = lqr_gain_problem(problem)
    if why_not is not None:
        return {}, f"recipe best: plain head and MSE on u, as the paper's ({why_not})"
    choice = {"head": ("lqr-residual", "LQR-residual head (no control bound)")}
    if gains:
        choice["gain_weight"] = (GAIN_WEIGHT, f"gain loss weight {GAIN_WEIGHT:g} (the file holds feedback gains)")
        choice["epochs"] = (GAIN_EPOCHS, f"{GAIN_EPOCHS} epochs")
    parts = [why for k, (_, why) in choice.items() if k not in given]
    if not gains:
        parts.append(f"MSE on u ({why_no_gains}; ocfactory generate --gains adds the gain loss)")
    overridden = [k for k in choice if k in given]
    note = f"; as given: {', '.join(overridden)}" if overridden else ""
    kept = {k: v for k, (v, _) in choice.items() if k not in given}
    return kept, f"recipe best: {', '.join(parts) or 'nothing left to choose'}{note}; --recipe paper for the paper's plain SL"


def pretrain_config(data: "str | os.PathLike | Samples", recipe: str = "best", **given) -> tuple[SLConfig, str]:
    """The :class:`SLConfig` of ``oclearn pretrain`` for the training file ``data`` (a path, or
    its :func:`~learner.training.data.load_samples`): its problem's own settings, then the
    recipe's choices (:func:`sl_choice`), then the fields of ``given`` that are not None; and
    the line that says which recipe and why.  ValueError (one line) for a bad setting or a gain
    loss asked of a file without gains, before anything is said."""
    samples = data if isinstance(data, Samples) else load_samples(data)
    problem = from_description(samples.problem)
    given = {k: v for k, v in given.items() if v is not None}
    choice, line = sl_choice(problem, has_gains(samples), recipe, given, missing_gains(samples))
    cfg = SLConfig.for_problem(problem, **choice, **given).validate()
    check_gain_data(cfg, samples)
    return cfg, line


def finetune_config(problem, recipe: str = "best", **given) -> tuple[FinetuneConfig, str]:
    """The :class:`FinetuneConfig` of ``oclearn finetune``: the problem's own settings, the
    recipe's loss (best: mean log J; paper: mean J), then the fields of ``given`` that are not
    None; and the line that says which recipe."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r} (choose {', '.join(RECIPES)})")
    given = {k: v for k, v in given.items() if v is not None}
    loss = "log" if recipe == "best" else "mean"
    cfg = FinetuneConfig.for_problem(problem, **{"loss": loss, **given}).validate()
    line = (f"recipe {recipe}: " + ("loss mean log J (diverging states do not dominate a batch); --recipe paper "
                                    "for the paper's mean J" if recipe == "best" else "the paper's loss, mean J"))
    if "loss" in given and given["loss"] != loss:
        line += f" (given: loss {given['loss']})"
    return cfg, line

# %% [markdown]
# # Tutorial: a new problem, from its definition to a fine-tuned feedback policy
#
# An executable script in the "percent" format (jupytext, VS Code and Spyder open each `# %%`
# block as a notebook cell); CI runs it top to bottom (`tests/test_tutorial.py`). Run it from
# any folder: `python docs/tutorial.py` writes its files into `tutorial_run/` there. It takes a
# few minutes of CPU on 2 cores. The same steps on the command line: `docs/tutorial.md`.
#
# The problem: swing-free stabilisation of an inverted pendulum near its upright position,
# with a torque bound. x = (theta [rad], omega [rad/s]), u = (torque [N m]):
#
#     theta' = omega,   omega' = (g / l) sin(theta) - c omega + u / (m l^2)
#
# minimise  J = int_0^T (theta^2 + 0.1 omega^2 + 0.05 u^2) dt + 10 (theta(T)^2 + omega(T)^2).

# %%
from pathlib import Path

import numpy as np

from factory import GenerateOptions, Problem, generate, read_dataset, solve
from learner import FinetuneConfig, NetConfig, Policy, SLConfig, evaluate, finetune, pretrain

out = Path("tutorial_run")
out.mkdir(exist_ok=True)


# %% [markdown]
# ## 1. Define the problem
# `_f`, `_L` and `_M` are written once, on lists of components, with the operations of `ops`
# only (here `ops.sin`): the same code runs on CasADi symbols (the solver), numpy arrays
# (verification) and batched torch tensors (the learner). The constructor's keyword arguments
# are what `params()` returns, so that the factory's workers and a saved policy can rebuild it.

# %%
class Pendulum(Problem):
    name = "pendulum"
    n, m = 2, 1
    state_names, control_names = ("theta", "omega"), ("torque",)
    state_units, control_units = ("rad", "rad/s"), ("N m",)

    def __init__(self, T: float = 3.0, u_max: float = 10.0):
        self.T, self.u_max = float(T), float(u_max)
        self.x0_lb, self.x0_ub = np.array([-0.8, -1.0]), np.array([0.8, 1.0])
        self.u_d = np.zeros(1)  # the nominal control at the target x = 0
        self.u_lb, self.u_ub = np.array([-self.u_max]), np.array([self.u_max])

    def params(self) -> dict:
        return {"T": self.T, "u_max": self.u_max}

    def defaults(self, section: str) -> dict:
        # the one place a problem overrides the settings' defaults: here the collocation step
        # [s] (without it, one is derived from the linearisation and checked at N and 2N)
        return {"h": 0.02} if section == "solver" else {}

    def _f(self, x, u, ops):
        theta, omega = x
        return [omega, 9.81 * ops.sin(theta) - 0.1 * omega + u[0]]  # g / l = 9.81, m l^2 = 1

    def _L(self, x, u, ops):
        return x[0] * x[0] + 0.1 * x[1] * x[1] + 0.05 * u[0] * u[0]

    def _M(self, x, ops):
        return 10.0 * (x[0] * x[0] + x[1] * x[1])


problem = Pendulum().check()  # the definition is checked once: shapes, finiteness, the box

# %% [markdown]
# ## 2. One open-loop optimum
# `solve` returns a verified solution: `ok` means IPOPT converged and the trajectory,
# re-simulated from its control, satisfies the dynamics to the stated tolerance.

# %%
sol = solve(problem, np.array([0.6, -0.5]))
print(f"J* = {sol.J:.6f}, status {sol.status}, {sol.iterations} IPOPT iterations")

# %% [markdown]
# ## 3. Data: many optima into an HDF5 file
# A training set and a held-out validation set from another seed. The file is self-describing
# (`datasets/README.md`) and resumable: rerunning the same call continues where it stopped.

# %%
run = GenerateOptions(jobs=1, quiet=True)
train = generate(problem, n=60, seed=0, out=str(out / "train.h5"), settings=run)
val = generate(problem, n=20, seed=1, out=str(out / "val.h5"), settings=run)
data = read_dataset(str(out / "train.h5"))
print(f"{int((data['status'] == 0).sum())} of {len(data['J'])} training rows ok; mean J* {data['J'].mean():.4f}")

# %% [markdown]
# ## 4. Supervised pre-training
# A network u(t, x) fitted to the optimal controls (inputs scaled to [-1, 1], output
# u - u_d, squashed into the torque bound). The LQR-residual head adds the finite-horizon LQR
# feedback of the linearisation at the target, so the network learns only the nonlinear rest.

# %%
sl = pretrain(str(out / "train.h5"), str(out / "sl.pt"), SLConfig(epochs=200, batch=256, net=NetConfig(head="lqr-residual")),
              val_data=str(out / "val.h5"), progress=False, log=None)

# %% [markdown]
# ## 5. Fine-tuning by direct policy optimisation
# Gradient steps through batched closed-loop rollouts of the policy from fresh initial states,
# on the problem's own cost.

# %%
ft = finetune(str(out / "sl.pt"), str(out / "ft.pt"), FinetuneConfig(iters=20, batch=128),
              problem=problem, progress=False, log=None)

# %% [markdown]
# ## 6. Evaluation against the held-out optima
# The cost ratio J(closed loop) / J* per validation state, with the zero control and the
# finite-horizon LQR as baselines; the report folder holds the table, a JSON and the plots.

# %%
report = evaluate([str(out / "sl.pt"), str(out / "ft.pt")], str(out / "val.h5"), str(out / "report"),
                  labels=["SL", "SL + FT"], echo=None)
for r in report["results"]:
    print(f"{r['controller']:>10} (sigma {r['sigma']}): mean {r['stats']['mean']:.5f}, max {r['stats']['max']:.5f}")

# %% [markdown]
# ## 7. Deployment
# A saved policy is a plain torch module: numpy or torch in, controls out.

# %%
pi = Policy.load(str(out / "ft.pt"))
print(pi(np.array([0.0, 0.5]), np.array([[0.6, -0.5], [0.1, 0.2]])))

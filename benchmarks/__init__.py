"""The project's benchmarks and reproduction scripts, each a module run from the repository root::

    python -m benchmarks.NAME [args]        # python -m benchmarks.NAME --help for its options

Every module's docstring gives its command; the reports it writes go to ``benchmarks/results/``
(``--out``), its scratch files to ``benchmarks/runs/``.

Reproducing the paper and shipping its policies:

- ``reproduce``: every table of the paper (satellite, quadrotor small / large, measurement
  noise), one command each: data, training, evaluation and a report beside the paper's numbers
  (``paper_<table>.md``); ``--ship`` copies the finished rows' policies into ``models/``.
- ``adaptive_vs_uniform``: uniform against IVP-enhanced adaptive data, each pre-trained and
  fine-tuned, on the quadrotor at T = 16 (the paper's Table 4; ``adaptive_vs_uniform*.md``).
- ``beyond_paper``: ablation of the training options beyond the paper (gain loss, LQR-residual
  head) at equal data and at equal CPU (``beyond_paper.md``).
- ``ship_model``: copy a trained policy into ``models/`` with its ``manifest.json`` entry.
- ``check_models``: re-evaluate the shipped paper-table policies with today's code against their
  manifest figures (``models_check.md``).
- ``fit_sweep_check``: re-check the reference-free sweep of an ``oclearn fit`` run or a policy.
- ``policy_gains``: the feedback gain |dpi/dx| of trained policies at the target and over the box.

The factory (data generation):

- ``factory_throughput``: CPU per trajectory of ``ocfactory generate``'s warm-start modes at
  equal quality, the split of a row's CPU, scaling over workers (``factory_throughput.md``).
- ``solver_speed``: collocation against the indirect BVP baseline: time, success, cost agreement,
  warm starts, convergence in N (``solver_speed.md``).
- ``local_minima``: how often the default solve lands in a local minimum, and what finds the
  better one (``local_minima.md``).
- ``verification``: the local defect against open-loop re-simulation (``verification.md``).
- ``derived_step``: the derived collocation step of problems that declare none: J at N against
  J at 4N (``derived_step.md``).
- ``gain_cost``: CPU of the feedback gains against the solve (``gains.md``).
- ``commit_scaling``: the data file's commit cost against its size, the shard scheme against the
  old whole-file copy (``commit_scaling.md``).

The learner (training and evaluation):

- ``rollout_speed``: seconds per fine-tuning iteration (closed-loop rollout, forward + backward)
  against torchdiffeq and torchode (``rollout_speed*.md``; needs the bench extra).
- ``sobolev_cost``: cost of the gain (Sobolev) SL loss and of the LQR-residual head
  (``sobolev_cost.md``).
- ``eval_speed``: closed-loop evaluation cost of a policy: module call, folded network, the LQR
  head's gain knots and tables (``eval_speed.md``).
- ``env_speed``: environment steps per second of the gymnasium ControlEnv against the batched
  torch env, and of PPO training (``env_speed*.md``; needs the rl extra).

``report`` holds what they share (the repository root, the machine's load, writing a report).
"""

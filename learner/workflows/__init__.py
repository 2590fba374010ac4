"""Multi-stage workflows: IVP-enhanced adaptive sampling, ``oclearn fit``, regret mining, the demo,
and a policy's closed loops as the factory's initial guesses.

May import every other part of the learner except :mod:`learner.rl`.
"""

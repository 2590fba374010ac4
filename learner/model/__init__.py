"""The policy network, its heads (plain, LQR-residual) and checkpoints, devices, export.

May import the factory (problems, common, solver); no other part of the learner.
"""

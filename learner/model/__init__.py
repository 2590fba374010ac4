"""The policy network, its heads (plain, LQR-residual) and checkpoints, devices, export.

May import the factory (problems, common, storage); no other part of the learner.
"""

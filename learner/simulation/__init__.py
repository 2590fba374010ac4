"""Batched, differentiable closed-loop rollouts: Runge-Kutta tableaus and the drivers.

May import :mod:`learner.model` and the factory's problems.
"""

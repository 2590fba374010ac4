"""Closed-loop evaluation against reference optima, baselines, statistics, report files and plots.

May import :mod:`learner.model`, :mod:`learner.simulation` and the factory.
"""

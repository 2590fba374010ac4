"""Trajectory files: the HDF5 layout, writing with checked commits, reading, merging, and the
initial-state / cost files.

May import :mod:`factory.problems`, :mod:`factory.common` and :mod:`factory.solver`.
"""

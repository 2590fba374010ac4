"""Dataset runs: planning, parallel solving (loky or dask), resuming, and the demo.

May import every other part of the factory; never the learner.
"""

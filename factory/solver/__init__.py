"""The open-loop solver: options, the collocation NLP and its solve strategies, verification,
the indirect (PMP) baseline and neighbouring-optimal gains.

May import :mod:`factory.problems` and :mod:`factory.common`; never the storage, the run
machinery or the learner.
"""

"""Training: hyper-parameters, data from trajectory files, the training loop and its callbacks,
resume, and supervised / direct / fine-tuning trainings.

May import :mod:`learner.model`, :mod:`learner.simulation` and the factory.
"""

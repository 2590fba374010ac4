"""Reinforcement-learning baseline: gymnasium environments (single and batched) and PPO.

May import the rest of the learner; nothing imports it but the CLI and the tests.
"""

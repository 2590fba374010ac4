"""Example problems of our own, none of them tuned for: every feature is tried on them too.

- :class:`~examples.cartpole.CartPole` (``examples.cartpole:CartPole``): inverted pendulum on a
  cart, open-loop unstable (growth like exp(4.6 t)), bounded force.
- :class:`~examples.vanderpol.VanDerPol` (``examples.vanderpol:VanDerPol``): Van der Pol
  oscillator with an unstable origin and a tight control bound that is active on a large part of
  the optimal trajectories.
- :class:`~examples.spring_chain.SpringChain` (``examples.spring_chain:SpringChain``): four masses
  on nonlinear springs, n = 8, m = 2, fast oscillations (periods about 1-4 s) over T = 3 s.

Use them by name on the command line, e.g. ``ocfactory solve --problem examples.cartpole:CartPole
--x0 0.5,0,0.3,0``.
"""
from examples.cartpole import CartPole
from examples.spring_chain import SpringChain
from examples.vanderpol import VanDerPol

__all__ = ["CartPole", "VanDerPol", "SpringChain"]

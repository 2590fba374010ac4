"""Example problems of our own, none of them tuned for: every feature is tried on them too.

- :class:`~examples.cartpole.CartPole` (``examples.cartpole:CartPole``): inverted pendulum on a
  cart, open-loop unstable (growth like exp(4.6 t)), bounded force.
- :class:`~examples.vanderpol.VanDerPol` (``examples.vanderpol:VanDerPol``): Van der Pol
  oscillator with an unstable origin and a tight control bound that is active on a large part of
  the optimal trajectories.
- :class:`~examples.spring_chain.SpringChain` (``examples.spring_chain:SpringChain``): four masses
  on nonlinear springs, n = 8, m = 2, fast oscillations (periods about 1-4 s) over T = 3 s.
- :class:`~examples.arm.TwoLinkArm` (``examples.arm:TwoLinkArm``): a two-link arm held against
  gravity, m = 2, a nonzero holding torque u_d, torque bounds;
  :class:`~examples.arm.ArmInOtherUnits`: the same arm in mrad and krad/s (states 1e6 apart in scale).
- :class:`~examples.reactor.Reactor` (``examples.reactor:Reactor``): an exothermic CSTR at its
  unstable steady state, stiff, states 100x apart in scale, time in minutes, a runaway corner.
- :class:`~examples.bangbang.BangBang` (``examples.bangbang:BangBang``): a double integrator with a
  nearly free, bounded control: bang-bang arcs with steep switches.

Use them by name on the command line, e.g. ``ocfactory solve --problem examples.cartpole:CartPole
--x0 0.5,0,0.3,0``.
"""
from examples.arm import ArmInOtherUnits, TwoLinkArm
from examples.bangbang import BangBang
from examples.cartpole import CartPole
from examples.reactor import Reactor
from examples.spring_chain import SpringChain
from examples.vanderpol import VanDerPol

__all__ = ["CartPole", "VanDerPol", "SpringChain", "TwoLinkArm", "ArmInOtherUnits", "Reactor", "BangBang"]

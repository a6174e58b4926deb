"""The four systems of the paper and the registry ``make(name, preset)``.

Presets:

- ``paper``: what the authors' code ran (lagged trapezoid integrator, the code's
  parameters, episode lengths 2001 / 141 / 199 / <= 500, the angle wrap
  ``sign(theta)(|theta| mod 2 pi)``, initial states from ``RandomState(0)``).
- ``clean``: the same physics and task with a textbook integrator (RK4, zero-order
  hold), angles wrapped to ``[-pi, pi)`` and initial states from ``jax.random``.
"""

import numpy as np

from jaxtransfer.systems import cartpole, pendulum, spring_mass, temperature
from jaxtransfer.systems.base import Fault, System, linearize, no_fault, vector_field

SYSTEMS: dict[str, System] = {
    module.SYSTEM.name: module.SYSTEM
    for module in (temperature, spring_mass, pendulum, cartpole)
}
NAMES = tuple(SYSTEMS)
PRESETS = ("paper", "clean")

# Per system: (steps per episode, x0 low, x0 high, reward, termination bounds).
_TASKS = {
    # period int((2/|a|)/dt) = 2000 in the ACC notebook, and done = n > period.
    "temperature": (2001, (-5.0,), (5.0,), "quadratic", ()),
    # period int(2 pi sqrt(m/k)/dt) = 140.
    "spring_mass": (141, (-1.0, -0.1), (1.0, 0.1), "quadratic", ()),
    # period int(2 pi sqrt(l/g)/dt) = 198.
    "pendulum": (199, (-np.pi / 6, -0.05), (np.pi / 6, 0.05), "quadratic", ()),
    # done = |theta| > 0.2095 or n >= 500 or |p| > 2.4.
    "cartpole": (500, (-0.05,) * 4, (0.05,) * 4, "alive", ((0, 0.2095), (2, 2.4))),
}

_CACHE: dict = {}


def make(name: str, preset: str = "paper"):
    """The :class:`~jaxtransfer.env.Env` of system ``name`` under ``preset``.

    The same ``(name, preset)`` returns the same object, so jitted functions that take
    the env as a static argument compile once.

    Raises:
        ValueError: for an unknown system or preset name.
    """
    if name not in SYSTEMS:
        raise ValueError(f"unknown system {name!r}; choose one of {NAMES}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")
    from jaxtransfer.env import Env  # env.py imports systems.base: import at call time

    if (name, preset) not in _CACHE:
        length, low, high, reward, bounds = _TASKS[name]
        paper = preset == "paper"
        _CACHE[name, preset] = Env(
            system=SYSTEMS[name],
            preset=preset,
            dt=0.01,
            integrator="lagged_trapezoid" if paper else "rk4",
            episode_length=length,
            reward=reward,
            x0_low=low,
            x0_high=high,
            initial_state_source="randomstate" if paper else "jax",
            angle_wrap="signed_mod_2pi" if paper else "pi",
            termination_bounds=bounds,
        )
    return _CACHE[name, preset]


__all__ = [
    "NAMES",
    "PRESETS",
    "SYSTEMS",
    "Fault",
    "System",
    "linearize",
    "make",
    "no_fault",
    "vector_field",
]

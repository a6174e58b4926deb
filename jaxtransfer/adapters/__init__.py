"""Our systems behind other libraries' environment interfaces.

- :mod:`jaxtransfer.adapters.gymnax`: gymnax-style ``reset``/``step`` with the fault
  in ``EnvParams`` (no extra dependency; re-exported here).
- :mod:`jaxtransfer.adapters.brax`: a ``brax.envs.Env`` and brax's PPO trainer on it.
  It needs the ``brax`` extra (``pip install "jaxtransfer[brax]"``) and is imported
  only on ``import jaxtransfer.adapters.brax``.
"""

from jaxtransfer.adapters.gymnax import Box, EnvParams, EnvState, GymnaxEnv

__all__ = ["Box", "EnvParams", "EnvState", "GymnaxEnv"]

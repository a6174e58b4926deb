"""A ``gymnasium.Env`` over any registered system and fault, NumPy in and out.

For Stable-Baselines3 and CleanRL users who want to train on a faulted system
directly. It needs ``gymnasium`` (the ``gym`` extra: ``pip install
"jaxtransfer[gym]"``); ``import jaxtransfer`` never imports this module.

>>> from jaxtransfer.adapters.gymnasium import GymnasiumEnv
>>> env = GymnasiumEnv("spring_mass", "clean")
>>> obs, info = env.reset(seed=0)
>>> obs.shape, env.action_space.shape
((2,), (1,))

Semantics, the library's own (``jaxtransfer.env.step`` jitted, float32):

- ``reset(seed=...)`` draws ``x0 ~ U(x0_low, x0_high)`` from gymnasium's seeded
  ``np_random``; ``options={"x0": ...}`` starts from a given state instead;
- ``step`` clips the action to ``[-action_limit, action_limit]`` and returns the
  preset's reward and the system's termination (cart-pole's bounds);
- the episode's time limit follows the preset's ``ppo_bootstrap_time_limit``: in the
  ``clean`` preset the end at ``episode_length`` steps is a truncation
  (``truncated=True``, a ``TimeLimit``), in the ``paper`` preset it is terminal
  (``terminated=True``), as the authors' environments without ``TimeLimit`` ended.
"""

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import _checks
from jaxtransfer import env as sim
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.systems.base import Params
from jaxtransfer.tasks import make


class GymnasiumEnv(gymnasium.Env):
    """System ``system`` under ``preset`` and ``fault``, as a gymnasium environment.

    Args:
        system: a registered system (``jaxtransfer.tasks.names()``).
        preset: a preset name (``jaxtransfer.tasks.PRESETS``).
        fault: ``Fault(F_A: (n, n), F_B: (n, n))``; the identity (the source system) by
            default.
        params: the physical parameters; the nominal ones by default.

    Raises:
        ValueError: for an unknown system or preset, or a fault of the wrong shape or
            with NaN/inf.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        system: str,
        preset: str = "clean",
        fault: Fault | None = None,
        params: Params | None = None,
    ):
        self.sim = sim.noise_free(make(system, preset), "the gymnasium adapter")
        n, m = self.sim.system.state_dim, self.sim.system.action_dim
        fault = no_fault(n) if fault is None else fault
        for part in ("F_A", "F_B"):
            value = _checks.array(f"fault.{part}", getattr(fault, part), ndim=2)
            _checks.trailing_shape(f"fault.{part}", value, (n, n))
        self.fault = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), fault)
        self.params = self.sim.system.nominal_params if params is None else params
        bound, limit = self.sim.state_bound, self.sim.action_limit
        self.observation_space = gymnasium.spaces.Box(-bound, bound, (n,), np.float32)
        self.action_space = gymnasium.spaces.Box(-limit, limit, (m,), np.float32)
        self._step = _packed_step(self.sim, self.params, self.fault)
        self._state: np.ndarray | None = None  # (2 n,): x, then f_prev
        self._time = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict]:
        """A fresh episode: ``(obs: (n,) float32, {})``."""
        super().reset(seed=seed)
        if options and "x0" in options:
            x0 = np.asarray(options["x0"], np.float32)
            if x0.shape != self.observation_space.shape:
                raise ValueError(
                    f"options['x0'] must have shape {self.observation_space.shape}, "
                    f"got {x0.shape}"
                )
        else:
            low = np.asarray(self.sim.x0_low, np.float64)
            high = np.asarray(self.sim.x0_high, np.float64)
            x0 = self.np_random.uniform(low, high).astype(np.float32)
        start = sim.reset(self.sim, x0)
        self._state = np.concatenate([np.asarray(start.x), np.asarray(start.f_prev)])
        self._time = 0
        return self._state[: x0.shape[0]].copy(), {}

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One ``dt``: ``(obs, reward, terminated, truncated, info)``.

        Raises:
            RuntimeError: before the first ``reset``.
        """
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        limit = self.sim.action_limit
        u = np.clip(
            np.asarray(action, np.float32).reshape(self.action_space.shape),
            -limit,
            limit,
        )
        n = self.observation_space.shape[0]
        out = np.asarray(self._step(self._state, u))
        self._state, reward, failed = out[: 2 * n], float(out[-2]), bool(out[-1])
        self._time += 1
        time_up = self._time >= self.sim.episode_length
        if self.sim.preset.ppo_bootstrap_time_limit:
            terminated, truncated = failed, time_up and not failed
        else:
            terminated, truncated = failed or time_up, False
        return self._state[:n].copy(), reward, terminated, truncated, {}


def _packed_step(env: sim.Env, params: Params, fault: Fault):
    """``step(z: (2 n,), u: (m,)) -> (2 n + 2,)``: :func:`jaxtransfer.env.step` on
    ``z = (x, f_prev)`` under ``fault``, jitted, its outputs packed as ``(x', f_prev',
    reward, terminated)``. One array in and one out per call: a step costs one
    dispatch and one transfer (several arrays and pytrees cost ~6x more per step)."""

    @jax.jit
    def step(z, u):
        n = z.shape[0] // 2
        state = sim.EnvState(x=z[:n], f_prev=z[n:])
        next_state, reward, terminated = sim.step(env, params, fault, state, u)
        tail = jnp.stack([reward, terminated.astype(reward.dtype)])
        return jnp.concatenate([next_state.x, next_state.f_prev, tail])

    return step

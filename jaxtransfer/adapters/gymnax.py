"""A gymnax-style environment over our systems, with faults as swept parameters.

No gymnax dependency: :class:`GymnaxEnv` has gymnax's method signatures, so
PureJaxRL-style code runs on our systems unchanged, and :class:`EnvParams` holds the
:class:`~jaxtransfer.systems.Fault` and the physical parameters, so a batch of faults
is one ``jax.vmap`` over ``params``:

>>> import jax, jax.numpy as jnp
>>> from jaxtransfer.adapters.gymnax import EnvParams, GymnaxEnv
>>> from jaxtransfer import Fault
>>> env = GymnaxEnv("spring_mass", "clean")
>>> eye = jnp.tile(jnp.eye(2), (8, 1, 1))
>>> faults = Fault(F_A=0.5 * eye, F_B=-eye)  # (8, 2, 2) each
>>> params = env.default_params.replace(fault=faults)
>>> keys = jax.random.split(jax.random.key(0), 8)
>>> obs, state = jax.vmap(env.reset, in_axes=(0, EnvParams(fault=0, params=None)))(
...     keys, params)
>>> obs.shape
(8, 2)

Differences from gymnax 1.0: ``step`` returns gymnax 0.x's five values ``(obs, state,
reward, done, info)``; the terminated/truncated split of gymnax 1.0 is in ``info``.
"""

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxtransfer import env as sim
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.systems.base import Params
from jaxtransfer.tasks import make


@struct.dataclass
class EnvParams:
    """The swept parameters of one environment (gymnax's ``EnvParams``).

    Attributes:
        fault: ``Fault(F_A: (n, n), F_B: (n, n))``; the identity is the source system.
        params: the system's physical parameters (a ``flax.struct`` dataclass).
    """

    fault: Fault
    params: Params


@struct.dataclass
class EnvState:
    """Attributes: ``x: (n,)`` the state; ``f_prev: (n,)`` the integrator's last
    derivative; ``time``: int32 steps taken in this episode."""

    x: jax.Array
    f_prev: jax.Array
    time: jax.Array


@dataclasses.dataclass(frozen=True)
class Box:
    """A box space (gymnax's ``spaces.Box``): ``low <= x <= high``, elementwise.

    Attributes:
        low, high: bounds (floats, broadcast to ``shape``).
        shape: the shape of one element.
        dtype: its dtype.
    """

    low: float
    high: float
    shape: tuple[int, ...]
    dtype: Any = jnp.float32

    def sample(self, key: jax.Array) -> jax.Array:
        """A uniform draw from the box: ``shape``."""
        return jax.random.uniform(
            key, self.shape, self.dtype, minval=self.low, maxval=self.high
        )

    def contains(self, x: jax.Array) -> jax.Array:
        """Whether ``x`` has ``shape`` and lies within the bounds (a bool scalar)."""
        if jnp.shape(x) != self.shape:
            return jnp.zeros((), bool)
        return jnp.all((x >= self.low) & (x <= self.high))


class GymnaxEnv:
    """System ``system`` under preset ``preset``, as a gymnax environment.

    Observations are the state ``x: (n,)``; actions ``(m,)`` are clipped to
    ``[-action_limit, action_limit]`` (as SB3's Box clipping and our PPO do);
    episodes start from ``U(x0_low, x0_high)`` drawn from the key and end on
    termination or after ``env.episode_length`` steps (truncation).

    Args:
        system: a registered system (``jaxtransfer.tasks.names()``).
        preset: a preset name (``jaxtransfer.tasks.PRESETS``).

    Raises:
        ValueError: for an unknown ``system`` or ``preset``.
    """

    def __init__(self, system: str, preset: str = "paper"):
        self.env = sim.noise_free(make(system, preset), "the gymnax adapter")

    @property
    def name(self) -> str:
        """The system's registry name."""
        return self.env.name

    @property
    def default_params(self) -> EnvParams:
        """The nominal system: the identity fault and the code's physical parameters."""
        return EnvParams(
            fault=no_fault(self.env.system.state_dim),
            params=self.env.system.nominal_params,
        )

    @property
    def num_actions(self) -> int:
        """``m``, the action dimension."""
        return self.env.system.action_dim

    def observation_space(self, params: EnvParams | None = None) -> Box:
        """The state box ``[-state_bound, state_bound]^n`` (states are clipped to it)."""
        del params
        bound = self.env.state_bound
        return Box(-bound, bound, (self.env.system.state_dim,))

    def action_space(self, params: EnvParams | None = None) -> Box:
        """The action box ``[-action_limit, action_limit]^m``."""
        del params
        limit = self.env.action_limit
        return Box(-limit, limit, (self.env.system.action_dim,))

    def reset_env(
        self, key: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState]:
        """A fresh episode from ``x0 ~ U(x0_low, x0_high)``: ``(obs: (n,), state)``."""
        del params  # the initial-state distribution is part of the preset
        x0 = sim.sample_initial_states(self.env, key)
        start = sim.reset(self.env, x0)
        state = EnvState(x=start.x, f_prev=start.f_prev, time=jnp.zeros((), jnp.int32))
        return state.x, state

    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict]:
        """One step without auto-reset: ``jaxtransfer.env.step`` on the clipped action.

        Returns:
            ``(obs: (n,), state, reward: (), done: () bool, info)`` with ``info`` holding
            bool scalars ``terminated`` (the episode failed: no bootstrap) and
            ``truncated`` (the time limit cut it: bootstrap), and ``discount = 1 -
            terminated`` (float32).
        """
        del key  # the dynamics are deterministic
        env = self.env
        u = jnp.clip(action, -env.action_limit, env.action_limit)
        next_state, reward, terminated = sim.step(
            env, params.params, params.fault, sim.EnvState(state.x, state.f_prev), u
        )
        time = state.time + 1
        truncated = (time >= env.episode_length) & ~terminated
        state = EnvState(x=next_state.x, f_prev=next_state.f_prev, time=time)
        info = {
            "terminated": terminated,
            "truncated": truncated,
            "discount": 1.0 - terminated.astype(jnp.float32),
        }
        return state.x, state, reward, terminated | truncated, info

    @functools.partial(jax.jit, static_argnums=0)
    def reset(
        self, key: jax.Array, params: EnvParams | None = None
    ) -> tuple[jax.Array, EnvState]:
        """:meth:`reset_env` with ``params`` defaulting to :attr:`default_params`."""
        params = self.default_params if params is None else params
        return self.reset_env(key, params)

    @functools.partial(jax.jit, static_argnums=0)
    def step(
        self,
        key: jax.Array,
        state: EnvState,
        action: jax.Array,
        params: EnvParams | None = None,
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, dict]:
        """:meth:`step_env`, then a fresh episode from ``key`` wherever ``done``.

        As in gymnax, the returned ``obs`` and ``state`` are the reset ones after an
        episode end; ``info["final_obs"]: (n,)`` keeps the true last state, from which
        a truncated episode bootstraps.
        """
        params = self.default_params if params is None else params
        key_step, key_reset = jax.random.split(key)
        obs, state, reward, done, info = self.step_env(key_step, state, action, params)
        obs_reset, state_reset = self.reset_env(key_reset, params)
        info = {**info, "final_obs": obs}
        state = jax.tree.map(
            lambda fresh, old: jnp.where(done, fresh, old), state_reset, state
        )
        return jnp.where(done, obs_reset, obs), state, reward, done, info

    def __repr__(self) -> str:
        return f"GymnaxEnv({self.env.name!r}, {self.env.preset.name!r})"

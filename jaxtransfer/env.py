"""A system bound to a preset: integrator, reward, episode, termination, initial states.

:class:`Env` is static configuration (closed over or passed as a static argument; it
hashes by identity). :func:`step` is pure: ``step(env, params, fault, state, u)``.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer._linalg import matvec
from jaxtransfer.systems.base import Fault, Params, System, vector_field

INTEGRATORS = ("lagged_trapezoid", "rk4")
REWARDS = ("quadratic", "alive")
ANGLE_WRAPS = ("signed_mod_2pi", "pi")
INITIAL_STATE_SOURCES = ("randomstate", "jax")


@dataclasses.dataclass(frozen=True, eq=False)
class Env:
    """A system plus everything a preset fixes. Static; hashes by identity.

    Attributes:
        system: the physics.
        preset: ``"paper"`` or ``"clean"`` (informational).
        dt: sampling interval (s).
        integrator: ``"lagged_trapezoid"``, the authors' rule ``x' = x + dt/2 (f_prev +
            f)`` with ``f_prev = 0`` after reset; or ``"rk4"``, classical Runge-Kutta
            with the action held over the step.
        episode_length: steps per episode (the most, where termination applies).
        reward: ``"quadratic"``, ``r = -x'^T Q x'`` on the new state; or ``"alive"``,
            ``+1`` per step including the failing one (cartpole).
        x0_low, x0_high: ``(n,)`` bounds of the uniform initial-state distribution.
        initial_state_source: ``"randomstate"``, draws of ``numpy.random.RandomState
            (seed)`` in the authors' order; or ``"jax"``, ``jax.random.uniform``.
        angle_wrap: ``"signed_mod_2pi"``, ``theta <- sign(theta)(|theta| mod 2 pi)``
            after the reward (the authors' order); or ``"pi"``, wrap to ``[-pi, pi)``
            before the reward. Ignored for systems without an angle.
        termination_bounds: ``((index, bound), ...)``: the episode ends once
            ``|x[index]| > bound`` on the new state.
        R: ``(m, m)`` control weight used only to design LQR (not in the reward).
        action_limit: actions are clipped to ``[-action_limit, action_limit]``.
        state_bound: every state component is clipped to ``[-state_bound,
            state_bound]`` before the reward, so an unstable fault gives finite
            (very negative) returns instead of inf/NaN; :func:`~jaxtransfer.rollout.
            diverged` flags such episodes. Never reached in the paper's experiments.
        eval_episodes: episodes per evaluation.
    """

    system: System
    preset: str
    dt: float
    integrator: str
    episode_length: int
    reward: str
    x0_low: tuple[float, ...]
    x0_high: tuple[float, ...]
    initial_state_source: str
    angle_wrap: str
    termination_bounds: tuple[tuple[int, float], ...] = ()
    R: np.ndarray = dataclasses.field(
        default_factory=lambda: np.full((1, 1), 1e-5, np.float32)
    )
    action_limit: float = 1.0
    state_bound: float = 1e3
    eval_episodes: int = 10

    def __post_init__(self):
        for field, allowed in (
            ("integrator", INTEGRATORS),
            ("reward", REWARDS),
            ("angle_wrap", ANGLE_WRAPS),
            ("initial_state_source", INITIAL_STATE_SOURCES),
        ):
            if getattr(self, field) not in allowed:
                raise ValueError(
                    f"{field} must be one of {allowed}, got {getattr(self, field)!r}"
                )
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")

    @property
    def Q(self) -> np.ndarray:
        """``(n, n)`` state weight (the system's)."""
        return self.system.Q

    @property
    def name(self) -> str:
        return self.system.name


class EnvState(NamedTuple):
    """Simulator state. ``x: (n,)``; ``f_prev: (n,)``, the last derivative (zeros for rk4)."""

    x: jax.Array
    f_prev: jax.Array


def reset(env: Env, x0: jax.Array) -> EnvState:
    """The state at the start of an episode from ``x0: (n,)``."""
    x0 = jnp.asarray(x0, jnp.float32)
    return EnvState(x=x0, f_prev=jnp.zeros_like(x0))


def _wrap_angle(env: Env, x: jax.Array) -> jax.Array:
    i = env.system.angle_index
    if i is None:
        return x
    theta = x[i]
    if env.angle_wrap == "signed_mod_2pi":
        wrapped = jnp.sign(theta) * jnp.mod(jnp.abs(theta), 2 * jnp.pi)
    else:
        wrapped = jnp.mod(theta + jnp.pi, 2 * jnp.pi) - jnp.pi
    return x.at[i].set(wrapped.astype(x.dtype))


def _reward(env: Env, x_next: jax.Array) -> jax.Array:
    if env.reward == "alive":
        return jnp.ones((), x_next.dtype)
    Q = jnp.asarray(env.Q, x_next.dtype)
    return -jnp.sum(x_next * matvec(Q, x_next))


def step(
    env: Env, params: Params, fault: Fault, state: EnvState, u: jax.Array
) -> tuple[EnvState, jax.Array, jax.Array]:
    """Advance one ``dt`` under action ``u: (m,)``.

    Returns:
        ``(next_state, reward, terminated)``; ``reward`` and ``terminated`` are scalars.
    """
    field = lambda x: vector_field(env.system, params, fault, x, u)  # noqa: E731
    x, dt = state.x, env.dt
    if env.integrator == "lagged_trapezoid":
        f = field(x)
        x_next = x + (0.5 * dt) * (state.f_prev + f)
        f_prev = f
    else:
        k1 = field(x)
        k2 = field(x + (0.5 * dt) * k1)
        k3 = field(x + (0.5 * dt) * k2)
        k4 = field(x + dt * k3)
        x_next = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        f_prev = state.f_prev
    x_next = jnp.clip(x_next, -env.state_bound, env.state_bound).astype(x.dtype)
    if env.angle_wrap == "signed_mod_2pi":
        reward = _reward(env, x_next)
        x_next = _wrap_angle(env, x_next)
    else:
        x_next = _wrap_angle(env, x_next)
        reward = _reward(env, x_next)
    terminated = jnp.zeros((), bool)
    for index, bound in env.termination_bounds:
        terminated = terminated | (jnp.abs(x_next[index]) > bound)
    return EnvState(x=x_next, f_prev=f_prev.astype(x.dtype)), reward, terminated


def initial_states(env: Env, num: int, seed: int = 0) -> jax.Array:
    """``(num, n)`` float32 initial states of ``num`` consecutive episodes.

    With ``initial_state_source="randomstate"`` these are the first ``num`` draws of
    ``numpy.random.RandomState(seed).uniform(x0_low, x0_high)``, one call per reset, as
    the authors' env drew them (a fresh env per evaluation, so every evaluation sees
    the same states). With ``"jax"``: ``jax.random.uniform(jax.random.key(seed), ...)``.
    """
    low = np.asarray(env.x0_low, np.float64)
    high = np.asarray(env.x0_high, np.float64)
    if env.initial_state_source == "randomstate":
        draws = np.random.RandomState(seed).uniform(low, high, size=(num, low.size))
        return jnp.asarray(draws.astype(np.float32))
    return jax.random.uniform(
        jax.random.key(seed),
        (num, low.size),
        jnp.float32,
        minval=jnp.asarray(low, jnp.float32),
        maxval=jnp.asarray(high, jnp.float32),
    )

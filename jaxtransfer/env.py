"""A system bound to its settings and a preset, and the pure step.

:class:`Env` is static configuration (closed over or passed as a static argument; it
hashes by identity, and :func:`jaxtransfer.tasks.make` returns one object per
``(system, preset)``). :func:`step` is pure: ``step(env, params, fault, state, u)``.
"""

import dataclasses
import functools
from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer._fusion import computed_once
from jaxtransfer.faults import Fault
from jaxtransfer.systems.base import (
    Params,
    System,
    fault_entries,
    join,
    split,
    vector_field_components,
)

if TYPE_CHECKING:  # the settings' types; tasks.py builds Env, so it imports this module
    from jaxtransfer.tasks import Preset, Settings


@dataclasses.dataclass(frozen=True, eq=False)
class Env:
    """A system, its task settings and a preset. Static; hashes by identity.

    The properties below are the fields of :attr:`settings` and :attr:`preset` that
    the step, the rollouts and the controllers read; see
    :class:`~jaxtransfer.tasks.Settings` and :class:`~jaxtransfer.tasks.Preset` for
    what each means.

    Attributes:
        system: the physics.
        settings: the system's task (cost, episode, initial states, limits, ...).
        preset: how the task is run (integrator, angle wrap, initial-state stream,
            controller execution rules).
    """

    system: System
    settings: "Settings"
    preset: "Preset"

    name = property(lambda self: self.system.name, doc="The system's name.")
    dt = property(lambda self: self.settings.dt, doc="Sampling interval (s).")
    Q = property(lambda self: self.settings.Q, doc="``(n, n)`` state weight.")
    R = property(lambda self: self.settings.R, doc="``(m, m)`` LQR control weight.")
    episode_length = property(lambda self: self.settings.episode_length)
    x0_low = property(lambda self: self.settings.x0_low)
    x0_high = property(lambda self: self.settings.x0_high)
    reward = property(lambda self: self.settings.reward)
    termination_bounds = property(lambda self: self.settings.termination_bounds)
    action_limit = property(lambda self: self.settings.action_limit)
    state_bound = property(lambda self: self.settings.state_bound)
    eval_episodes = property(lambda self: self.settings.eval_episodes)
    paper_fault = property(lambda self: self.settings.paper_fault)
    integrator = property(lambda self: self.preset.integrator)
    angle_wrap = property(lambda self: self.preset.angle_wrap)
    initial_state_source = property(lambda self: self.preset.initial_state_source)

    @functools.cached_property
    def process_noise_std(self) -> np.ndarray:
        """``(n,)`` float32 std of the process noise added to every step's state."""
        return np.float32(self.preset.process_noise) * self.settings.noise_scale

    @functools.cached_property
    def sensor_noise_std(self) -> np.ndarray:
        """``(n,)`` float32 std of the noise on every measured state."""
        return np.float32(self.preset.sensor_noise) * self.settings.noise_scale

    @property
    def noisy(self) -> bool:
        """The preset adds process or sensor noise (rollouts then need a key)."""
        return bool(self.process_noise_std.any() or self.sensor_noise_std.any())

    def __repr__(self) -> str:
        return f"Env({self.name!r}, preset={self.preset.name!r})"


class EnvState(NamedTuple):
    """Simulator state. ``x: (n,)``; ``f_prev: (n,)``, the last derivative (zeros for rk4)."""

    x: jax.Array
    f_prev: jax.Array


def noise_free(env: Env, user: str) -> Env:
    """``env``, for code that steps it without noise keys (:func:`step`, PPO's
    training, the adapters).

    Raises:
        ValueError: naming ``user``, where the preset has noise.
    """
    if env.noisy:
        raise ValueError(
            f"{user} does not model the {env.preset.name!r} preset's noise; use a "
            "noise-free preset (paper, clean)"
        )
    return env


def reset(env: Env, x0: jax.Array) -> EnvState:
    """The state at the start of an episode from ``x0: (n,)``."""
    del env
    x0 = jnp.asarray(x0, jnp.float32)
    return EnvState(x=x0, f_prev=jnp.zeros_like(x0))


TWO_PI = np.float32(2 * np.pi)
"""``2 pi`` in float32: the period of the angle wrap (``jnp.mod(theta, 2 * jnp.pi)``'s)."""
_TWO_PI_HI = np.float32(np.ldexp(np.round(np.ldexp(np.float64(TWO_PI), 9)), -9))
_TWO_PI_LO = np.float32(np.float64(TWO_PI) - np.float64(_TWO_PI_HI))
_EXACT_MOD_LIMIT = 4096 * float(TWO_PI)
"""Below this, :func:`mod_2pi` is exact; the 12-bit halves of ``TWO_PI`` times a
quotient below 4096 are exact products."""


def mod_2pi(y: jax.Array, exact_below: float = _EXACT_MOD_LIMIT) -> jax.Array:
    """``jnp.mod(y, TWO_PI)``, bit for bit, without ``fmod`` (a scalar libm call).

    With ``q = floor(|y| / TWO_PI)`` (corrected once if the division rounded across
    an integer) and ``TWO_PI = hi + lo`` split into 12-bit halves, ``(|y| - q hi) -
    q lo`` is exact: both products are exact, the first difference is a multiple of
    ``ulp(|y|)`` no larger than ``|y|``, and the second rounds a representable value,
    the remainder. The sign then follows ``jnp.mod``: ``fmod``'s sign is ``y``'s, and
    a negative remainder gets ``TWO_PI`` added. ``exact_below``: the largest ``|y|``
    the caller can produce; above 4096 periods this falls back to ``jnp.mod``.
    """
    if exact_below > _EXACT_MOD_LIMIT:
        return jnp.mod(y, TWO_PI).astype(y.dtype)
    a = jnp.abs(y)
    hi, lo, two_pi = (jnp.asarray(c, y.dtype) for c in (_TWO_PI_HI, _TWO_PI_LO, TWO_PI))
    q = jnp.floor(a / two_pi)
    r = (a - q * hi) - q * lo
    q = jnp.where(r < 0, q - 1, jnp.where(r >= two_pi, q + 1, q))
    r = (a - q * hi) - q * lo
    r = jnp.where(jnp.signbit(y), -r, r)  # fmod(y, 2 pi): the sign of y
    return jnp.where(r < 0, r + two_pi, r)


def _wrap(env: Env, theta: jax.Array) -> jax.Array:
    """The preset's angle wrap of one component ``theta``."""
    # States are clipped to +-state_bound before the wrap.
    largest = env.state_bound + float(np.pi)
    if env.angle_wrap == "signed_mod_2pi":
        wrapped = jnp.sign(theta) * mod_2pi(jnp.abs(theta), largest)
    else:
        wrapped = mod_2pi(theta + jnp.pi, largest) - jnp.pi
    return wrapped.astype(theta.dtype)


def _quadratic(Q: np.ndarray, xs: tuple) -> jax.Array:
    """``x^T Q x`` as ``sum_i x_i (Q x)_i`` in order, zero entries of ``Q`` skipped."""
    Q = np.asarray(Q, np.float32)
    total = None
    for i, x_i in enumerate(xs):
        terms = [
            x_j if Q[i, j] == 1 else float(Q[i, j]) * x_j
            for j, x_j in enumerate(xs)
            if Q[i, j] != 0
        ]
        if not terms:
            continue
        weighted = x_i * functools.reduce(jnp.add, terms)
        total = weighted if total is None else total + weighted
    return jnp.zeros_like(xs[0]) if total is None else total


def step_components(
    env: Env,
    params: Params,
    F_A: tuple,
    F_B: tuple,
    xs: tuple,
    fs: tuple | None,
    us: tuple,
    ws: tuple | None = None,
    stages_once: bool = False,
) -> tuple[tuple, tuple | None, jax.Array, jax.Array]:
    """:func:`step` on components: every state entry its own array.

    The rollouts' step. Under ``vmap`` each component is one ``(batch,)`` array with
    the batch axes outermost, so XLA's loop over a step runs over the whole batch
    (an ``(n,)`` state becomes a ``(batch, n)`` array with a minor axis of 1 to 4).
    The arithmetic is :func:`step`'s, in the same order, so the two agree bit for bit.

    Args:
        env: static. params: physical parameters.
        F_A, F_B: ``n`` rows of ``n`` fault entries (:func:`~jaxtransfer.systems.base.fault_entries`).
        xs: ``n`` state components. fs: ``n`` components of ``f_prev`` for the
            lagged trapezoid, ``None`` for RK4. us: ``m`` action components.
        ws: ``n`` components of process noise added to the integrated state (before
            the state bound, the angle wrap and the reward), or ``None``.
        stages_once: compute each evaluation of the vector field (RK4's four stages,
            the lagged trapezoid's one) once into buffers that the rest of the step
            reads (:func:`~jaxtransfer._fusion.computed_once`), instead of letting
            XLA:CPU repeat it in every loop of the step. The same numbers, but XLA
            may contract a different set of multiply-adds into FMAs, so the results
            agree to float32 round-off; a state entry that is not finite makes the
            whole derivative ``NaN`` (the rollouts flag such an episode diverged
            either way). Faster for large states only
            (:data:`jaxtransfer.rollout.STAGES_ONCE_FROM`). The MPC's model keeps
            the default: its forward-mode Jacobians ran slower with it (clean
            cart-pole plans 1.6x, in an uncommitted probe).

    Returns:
        ``(xs_next, fs_next, reward, terminated)``; ``fs_next`` is ``None`` for RK4.
    """

    def field(z):
        x_dot = vector_field_components(env.system, params, F_A, F_B, z, us)
        if not stages_once:
            return x_dot
        return tuple(computed_once(k, z[0]) for k in x_dot)

    dt, dtype = env.dt, xs[0].dtype
    if env.integrator == "lagged_trapezoid":
        f = field(xs)
        x_next = [
            x + (0.5 * dt) * (f_p + f_i) for x, f_p, f_i in zip(xs, fs, f, strict=True)
        ]
        f_next = tuple(f_i.astype(dtype) for f_i in f)
    else:
        shift = lambda k, h: tuple(x + h * k_i for x, k_i in zip(xs, k, strict=True))  # noqa: E731
        k1 = field(xs)
        k2 = field(shift(k1, 0.5 * dt))
        k3 = field(shift(k2, 0.5 * dt))
        k4 = field(shift(k3, dt))
        x_next = [
            x + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for x, a, b, c, d in zip(xs, k1, k2, k3, k4, strict=True)
        ]
        f_next = None
    if ws is not None:
        x_next = [x + w for x, w in zip(x_next, ws, strict=True)]
    bound = env.state_bound
    x_next = [jnp.clip(x, -bound, bound).astype(dtype) for x in x_next]
    i = env.system.angle_index
    if i is not None and env.angle_wrap != "signed_mod_2pi":
        x_next[i] = _wrap(env, x_next[i])
    if env.reward == "alive":
        reward = jnp.ones_like(x_next[0])
    else:
        reward = -_quadratic(env.Q, x_next)
    if i is not None and env.angle_wrap == "signed_mod_2pi":
        x_next[i] = _wrap(env, x_next[i])
    terminated = jnp.zeros(x_next[0].shape, bool)
    for index, limit in env.termination_bounds:
        # Not within the bound, so that a NaN state ends the episode too: under the
        # alive reward it would otherwise score every remaining step.
        terminated = terminated | ~(jnp.abs(x_next[index]) <= limit)
    return tuple(x_next), f_next, reward, terminated


def step(
    env: Env, params: Params, fault: Fault, state: EnvState, u: jax.Array
) -> tuple[EnvState, jax.Array, jax.Array]:
    """Advance one ``dt`` under action ``u: (m,)``.

    Returns:
        ``(next_state, reward, terminated)``; ``reward`` and ``terminated`` are scalars.
    """
    F_A, F_B = fault_entries(fault)
    lagged = env.integrator == "lagged_trapezoid"
    fs = split(state.f_prev) if lagged else None
    xs, fs, reward, terminated = step_components(
        env, params, F_A, F_B, split(state.x), fs, split(u)
    )
    f_prev = join(fs) if lagged else state.f_prev.astype(state.x.dtype)
    return EnvState(x=join(xs), f_prev=f_prev), reward, terminated


def sample_initial_states(
    env: Env, key: jax.Array, shape: tuple[int, ...] = ()
) -> jax.Array:
    """``(*shape, n)`` float32 draws of ``U(x0_low, x0_high)`` from ``key``.

    The one initial-state distribution of the task: evaluation states of the ``jax``
    stream, training resets, and the adapters' ``reset`` all draw through it.
    """
    low = jnp.asarray(env.x0_low, jnp.float32)
    high = jnp.asarray(env.x0_high, jnp.float32)
    return jax.random.uniform(
        key, (*shape, low.size), jnp.float32, minval=low, maxval=high
    )


def held_out_states(env: Env, num: int, seed: int = 0) -> jax.Array:
    """``(num, n)`` initial states drawn apart from the evaluation states.

    For buffers that identify a model, so that no fit sees an evaluation episode:
    with ``"randomstate"`` the draws that follow the ``eval_episodes`` evaluation
    draws of ``RandomState(seed)``; with ``"jax"`` :func:`sample_initial_states` from
    ``fold_in(key(seed), 1)``. Independent of, and (almost surely) disjoint from,
    :func:`initial_states` of the same seed.
    """
    if env.initial_state_source == "randomstate":
        skip = env.eval_episodes
        return initial_states(env, skip + num, seed)[skip:]
    key = jax.random.fold_in(jax.random.key(seed), 1)
    return sample_initial_states(env, key, (num,))


def initial_states(env: Env, num: int, seed: int = 0) -> jax.Array:
    """``(num, n)`` float32 initial states of ``num`` consecutive episodes.

    With ``initial_state_source="randomstate"`` these are the first ``num`` draws of
    ``numpy.random.RandomState(seed).uniform(x0_low, x0_high)``, one call per reset, as
    the authors' env drew them (a fresh env per evaluation, so every evaluation sees
    the same states). With ``"jax"``: :func:`sample_initial_states` from
    ``jax.random.key(seed)``.
    """
    if env.initial_state_source == "randomstate":
        low = np.asarray(env.x0_low, np.float64)
        high = np.asarray(env.x0_high, np.float64)
        draws = np.random.RandomState(seed).uniform(low, high, size=(num, low.size))
        return jnp.asarray(draws.astype(np.float32))
    return sample_initial_states(env, jax.random.key(seed), (num,))

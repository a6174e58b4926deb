"""Fixed-length episodes as one ``lax.scan``, with termination handled by masking."""

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtransfer.env import Env, reset, step
from jaxtransfer.systems.base import Fault, Params

PolicyParams = Any
Policy = Callable[[PolicyParams, jax.Array], jax.Array]
"""``policy(policy_params, x: (n,)) -> u: (m,)``; the raw action, before clipping."""


class Trajectory(NamedTuple):
    """One episode of ``T = env.episode_length`` steps.

    Attributes:
        x: ``(T, n)`` state before each step.
        u: ``(T, m)`` action applied (after clipping, if any).
        x_next: ``(T, n)`` state after each step.
        reward: ``(T,)``; zero on steps after termination.
        valid: ``(T,)`` bool, the step happened (the episode had not ended before it).
    """

    x: jax.Array
    u: jax.Array
    x_next: jax.Array
    reward: jax.Array
    valid: jax.Array


def _transition(env, policy, policy_params, params, fault, clip, state, done):
    """One masked step: ``(next_state, done', u, reward, valid)``; frozen once done."""
    u = policy(policy_params, state.x)
    if clip:
        u = jnp.clip(u, -env.action_limit, env.action_limit)
    next_state, reward, terminated = step(env, params, fault, state, u)
    next_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state, next_state)
    valid = ~done
    return next_state, done | terminated, u, jnp.where(valid, reward, 0.0), valid


def rollout(
    env: Env,
    policy: Policy,
    policy_params: PolicyParams,
    fault: Fault,
    x0: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
) -> Trajectory:
    """Run one episode of ``policy`` on the faulted system from ``x0: (n,)``.

    After termination the state is frozen and rewards are masked to zero, so the scan
    has a static length and the return is ``trajectory.reward.sum()``.
    """
    params = env.system.nominal_params if params is None else params

    def one_step(carry, _):
        state, done = carry
        next_state, done_next, u, reward, valid = _transition(
            env, policy, policy_params, params, fault, clip, state, done
        )
        return (next_state, done_next), (state.x, u, next_state.x, reward, valid)

    init = (reset(env, x0), jnp.zeros((), bool))
    _, (x, u, x_next, reward, valid) = jax.lax.scan(
        one_step, init, length=env.episode_length
    )
    return Trajectory(x=x, u=u, x_next=x_next, reward=reward, valid=valid)


def flatten_episodes(trajectories: Trajectory):
    """Rows for identification from ``(E, T, ...)`` episodes: ``(x, u, x_next, valid)``
    of shapes ``(E T, n)``, ``(E T, m)``, ``(E T, n)``, ``(E T,)``."""
    rows = lambda a: a.reshape((-1, *a.shape[2:]))  # noqa: E731
    t = trajectories
    return rows(t.x), rows(t.u), rows(t.x_next), rows(t.valid)


def diverged(env: Env, trajectory: Trajectory) -> jax.Array:
    """Whether the episode hit ``env.state_bound`` (an unstable closed loop). Bool."""
    return jnp.any(jnp.abs(trajectory.x_next) >= env.state_bound)


def episode_return(
    env: Env,
    policy: Policy,
    policy_params: PolicyParams,
    fault: Fault,
    x0: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """``(return, diverged)`` of one episode, accumulated in the scan's carry.

    The same episode as :func:`rollout`, without materialising the ``(T, ...)``
    trajectory: what evaluation over thousands of faults needs.
    """
    params = env.system.nominal_params if params is None else params

    def one_step(carry, _):
        state, done, total, hit = carry
        next_state, done_next, _, reward, _ = _transition(
            env, policy, policy_params, params, fault, clip, state, done
        )
        hit = hit | jnp.any(jnp.abs(next_state.x) >= env.state_bound)
        return (next_state, done_next, total + reward, hit), None

    false = jnp.zeros((), bool)
    init = (reset(env, x0), false, jnp.zeros((), jnp.float32), false)
    (_, _, total, hit), _ = jax.lax.scan(one_step, init, length=env.episode_length)
    return total, hit


def episode_returns(
    env: Env,
    policy: Policy,
    policy_params: PolicyParams,
    fault: Fault,
    x0s: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
) -> jax.Array:
    """Undiscounted returns ``(N,)`` of episodes from each of ``x0s: (N, n)``."""
    run = lambda x0: episode_return(
        env, policy, policy_params, fault, x0, params, clip=clip
    )  # noqa: E731
    return jax.vmap(run)(x0s)[0]


evaluate = jax.jit(episode_returns, static_argnums=(0, 1), static_argnames=("clip",))
"""Jitted :func:`episode_returns`; ``vmap`` it over a batch of faults for sweeps."""

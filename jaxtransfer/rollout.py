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
        u = policy(policy_params, state.x)
        if clip:
            u = jnp.clip(u, -env.action_limit, env.action_limit)
        next_state, reward, terminated = step(env, params, fault, state, u)
        next_state = jax.tree.map(lambda a, b: jnp.where(done, a, b), state, next_state)
        valid = ~done
        out = (state.x, u, next_state.x, jnp.where(valid, reward, 0.0), valid)
        return (next_state, done | terminated), out

    init = (reset(env, x0), jnp.zeros((), bool))
    _, (x, u, x_next, reward, valid) = jax.lax.scan(
        one_step, init, length=env.episode_length
    )
    return Trajectory(x=x, u=u, x_next=x_next, reward=reward, valid=valid)


def diverged(env: Env, trajectory: Trajectory) -> jax.Array:
    """Whether the episode hit ``env.state_bound`` (an unstable closed loop). Bool."""
    return jnp.any(jnp.abs(trajectory.x_next) >= env.state_bound)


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

    def episode_return(x0):
        traj = rollout(env, policy, policy_params, fault, x0, params, clip=clip)
        return traj.reward.sum()

    return jax.vmap(episode_return)(x0s)


evaluate = jax.jit(episode_returns, static_argnums=(0, 1), static_argnames=("clip",))
"""Jitted :func:`episode_returns`; ``vmap`` it over a batch of faults for sweeps."""

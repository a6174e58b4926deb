r"""Gaussian actor-critic policies with the transform in the mean.

The action distribution is ``N(mu(x), diag(exp(log_std))^2)`` with

.. math::  \mu(x) = S x + M a_\theta(x),

where ``a_theta`` is a tanh MLP and ``(S, M)`` a :class:`~jaxtransfer.transform.
Transform`. ``S = 0, M = I`` is a plain policy (``pi_s``, ``pi_s*``); the transform of
the fault gives ``pi_t``. This is the authors' ``XformedPolicy`` on Stable-Baselines3
1.6/1.7 defaults: separate actor and critic MLPs (64-64, tanh), orthogonal init with
gain ``sqrt(2)`` on hidden layers, ``0.01`` on the policy head and ``1`` on the value
head, zero biases, and a state-independent ``log_std`` initialised to 0.
"""

from collections.abc import Callable
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtransfer._linalg import matvec
from jaxtransfer.transform import Transform


@struct.dataclass
class PolicyParams:
    """Parameters of one policy.

    Attributes:
        actor: flax parameters of ``a_theta``: ``(n,) -> (m,)``.
        critic: flax parameters of the value MLP: ``(n,) -> ()``.
        log_std: ``(m,)`` state-independent log standard deviation.
        transform: ``Transform(S: (m, n), M: (m, m))`` applied to the actor's output.
    """

    actor: Any
    critic: Any
    log_std: jax.Array
    transform: Transform


class MLP(nn.Module):
    """Tanh MLP, orthogonal kernels: gain ``sqrt(2)``, ``head_scale`` on the output.

    Attributes:
        hidden_sizes: widths of the hidden layers.
        out_dim: output width.
        head_scale: orthogonal-init gain of the output layer.
    """

    hidden_sizes: tuple[int, ...]
    out_dim: int
    head_scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            dense = nn.Dense(size, kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))
            x = nn.tanh(dense(x))
        head = nn.Dense(
            self.out_dim, kernel_init=nn.initializers.orthogonal(self.head_scale)
        )
        return head(x)


class Networks(NamedTuple):
    """Pure functions of :class:`PolicyParams`; ``x`` may carry leading batch axes.

    Attributes:
        init: ``init(key) -> PolicyParams`` with ``S = 0``, ``M = I``.
        mean: ``mean(params, x: (..., n)) -> (..., m)``, ``S x + M a_theta(x)``. It is
            the deterministic policy (a :data:`jaxtransfer.rollout.Policy`).
        value: ``value(params, x: (..., n)) -> (...)``.
    """

    init: Callable[[jax.Array], PolicyParams]
    mean: Callable[[PolicyParams, jax.Array], jax.Array]
    value: Callable[[PolicyParams, jax.Array], jax.Array]


def make_networks(
    state_dim: int,
    action_dim: int,
    hidden_sizes: tuple[int, ...] = (64, 64),
    log_std_init: float = 0.0,
) -> Networks:
    """The actor-critic of SB3's ``MlpPolicy`` with the authors' transformed mean.

    Args:
        state_dim: ``n``. action_dim: ``m``. hidden_sizes: widths of both MLPs.
        log_std_init: initial value of every ``log_std`` entry.
    """
    actor = MLP(tuple(hidden_sizes), action_dim, head_scale=0.01)
    critic = MLP(tuple(hidden_sizes), 1, head_scale=1.0)

    def init(key: jax.Array) -> PolicyParams:
        key_actor, key_critic = jax.random.split(key)
        x = jnp.zeros((state_dim,), jnp.float32)
        return PolicyParams(
            actor=actor.init(key_actor, x),
            critic=critic.init(key_critic, x),
            log_std=jnp.full((action_dim,), log_std_init, jnp.float32),
            transform=Transform(
                S=jnp.zeros((action_dim, state_dim), jnp.float32),
                M=jnp.eye(action_dim, dtype=jnp.float32),
            ),
        )

    def mean(params: PolicyParams, x: jax.Array) -> jax.Array:
        a = actor.apply(params.actor, x)
        S, M = (
            jnp.broadcast_to(W, x.shape[:-1] + W.shape)
            for W in (params.transform.S, params.transform.M)
        )
        return matvec(S, x) + matvec(M, a)

    def value(params: PolicyParams, x: jax.Array) -> jax.Array:
        return critic.apply(params.critic, x)[..., 0]

    return Networks(init=init, mean=mean, value=value)


def gaussian_log_prob(
    mean: jax.Array, log_std: jax.Array, action: jax.Array
) -> jax.Array:
    """Log-density of ``action`` under ``N(mean, exp(log_std)^2)``: ``(...)``.

    Args:
        mean: ``(..., m)``. log_std: ``(m,)``. action: ``(..., m)``.
    """
    log_std = jnp.broadcast_to(log_std, action.shape)
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * np.log(2.0 * np.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of ``N(., exp(log_std)^2)`` for ``log_std: (m,)``: a scalar."""
    return jnp.sum(log_std + 0.5 * np.log(2.0 * np.pi * np.e))

"""The RL sweep's evaluator: PPO fine-tuning with and without the transform, per fault.

``pi_s`` is trained once per system on ``P_s`` and saved beside the sweep
(``source_policy.msgpack``; reused when present). Then, for each fault (``vmap``-ped
over a chunk): ``pi_s`` and the transformed ``pi_t`` (known and identified fault) are
evaluated on ``P_t``, as is the LQR oracle designed on the target's linearisation;
``pi_s*``, ``pi_t^-`` and ``pi_t^+`` (known fault) are fine-tuned on ``P_t`` with the
source's budget (scaled by ``budget_scale``), keeping their ``ep_rew_mean`` learning
curves for time-to-threshold, and evaluated at the end for asymptotic improvement.
"""

import dataclasses
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp

from jaxtransfer._linalg import matmul
from jaxtransfer.control import linear_feedback, lqr
from jaxtransfer.env import Env, initial_states
from jaxtransfer.identify import fit_linear_core
from jaxtransfer.rl.ppo import config_networks, make_train, sb3_config
from jaxtransfer.rollout import episode_returns, flatten_episodes, rollout
from jaxtransfer.systems import Fault, linearize, no_fault
from jaxtransfer.tables.common import write_atomic
from jaxtransfer.transform import Transform, transform_matrices

SOURCE_FILE = "source_policy.msgpack"
POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "pi_s_star",
    "pi_t_minus",
    "pi_t_plus",
)


def _ppo_config(env: Env, config):
    return sb3_config(env.system.name, env.preset, budget_scale=config.budget_scale)


def _fit(env, networks, params, fault, x0s):
    runs = jax.vmap(lambda x0: rollout(env, networks.mean, params, fault, x0))(x0s)
    return fit_linear_core(*flatten_episodes(runs), env.dt)


def ppo_context(env: Env, config, folder: Path) -> dict:
    """Train (or load) ``pi_s`` and identify the source model from its episodes."""
    ppo = _ppo_config(env, config)
    networks = config_networks(ppo)
    key = jax.random.key(config.seed)
    key_init, key_train, key_tune = jax.random.split(key, 3)
    template = networks.init(key_init)
    path = Path(folder) / SOURCE_FILE
    if path.exists():
        params = flax.serialization.from_bytes(template, path.read_bytes())
    else:
        params = make_train(ppo)(
            key_train, no_fault(env.system.state_dim), template
        ).params
        write_atomic(path, flax.serialization.to_bytes(params))
    x0s = initial_states(env, env.eval_episodes, config.seed)
    nominal = no_fault(env.system.state_dim)
    A_s_hat, B_s_hat, _ = jax.jit(_fit, static_argnums=(0, 1))(
        env, networks, params, nominal, x0s[: config.source_episodes]
    )
    A_s, B_s = linearize(env.system)
    return dict(
        params=params,
        x0s=x0s,
        A_s=A_s,
        B_s=B_s,
        A_s_hat=A_s_hat,
        B_s_hat=B_s_hat,
        key=key_tune,
    )


def ppo_fault(env: Env, config, context: dict, fault: Fault) -> dict:
    """Per-fault RL results (one fault; ``vmap`` it): ``(E,)`` returns of
    :data:`POLICIES`, ``(U,)`` learning curves of the three fine-tunes, flags."""
    ppo = _ppo_config(env, config)
    networks = config_networks(ppo)
    train_frozen = make_train(ppo)
    train_learned = make_train(dataclasses.replace(ppo, learn_transform=True))
    params, x0s, key = context["params"], context["x0s"], context["key"]
    A_s, B_s = context["A_s"], context["B_s"]
    A_t, B_t = matmul(fault.F_A, A_s), matmul(fault.F_B, B_s)
    evaluate = lambda policy, p: episode_returns(env, policy, p, fault, x0s)  # noqa: E731

    A_t_hat, B_t_hat, fit = _fit(
        env, networks, params, fault, x0s[: config.buffer_episodes]
    )
    transforms = transform_matrices(
        jnp.stack([A_s, context["A_s_hat"]]),
        jnp.stack([B_s, context["B_s_hat"]]),
        jnp.stack([A_t, A_t_hat]),
        jnp.stack([B_t, B_t_hat]),
    )
    known = Transform(S=transforms.S[0], M=transforms.M[0])
    identified = Transform(S=transforms.S[1], M=transforms.M[1])
    pi_t = params.replace(transform=known)
    K_oracle, _, E_oracle = lqr(A_t, B_t, env.Q, env.R)
    oracle_ok = jnp.all(jnp.isfinite(K_oracle)) & jnp.all(jnp.real(E_oracle) < 0)

    star = train_frozen(key, fault, params)
    minus = train_frozen(key, fault, pi_t)
    plus = train_learned(key, fault, pi_t)
    returns = {
        "source": evaluate(networks.mean, params),
        "transfer_known": evaluate(networks.mean, pi_t),
        "transfer_identified": evaluate(
            networks.mean, params.replace(transform=identified)
        ),
        "oracle": evaluate(linear_feedback, jnp.where(oracle_ok, K_oracle, 0.0)),
        "pi_s_star": evaluate(networks.mean, star.params),
        "pi_t_minus": evaluate(networks.mean, minus.params),
        "pi_t_plus": evaluate(networks.mean, plus.params),
    }
    out = {f"returns_{name}": returns[name] for name in POLICIES}
    out |= {
        "curve_pi_s_star": star.metrics.ep_rew_mean,
        "curve_pi_t_minus": minus.metrics.ep_rew_mean,
        "curve_pi_t_plus": plus.metrics.ep_rew_mean,
        "oracle_valid": oracle_ok,
        "identified_full_rank": fit.rank == A_s.shape[-1] + B_s.shape[-1],
        "identified_condition": fit.condition,
    }
    return out


def curve_steps(env: Env, config) -> jax.Array:
    """``(U,)`` environment steps at which the learning curves are logged."""
    return jnp.asarray(_ppo_config(env, config).timesteps)

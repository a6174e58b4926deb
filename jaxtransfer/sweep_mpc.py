"""The MPC sweep's evaluator: box-constrained iLQR planning with and without the transform.

Per fault (``vmap``-ped over a chunk), all executed on ``P_t`` with the preset's
:func:`~jaxtransfer.control.mpc.mpc_config`: ``source`` (plan on the source model),
``transfer_known`` / ``transfer_identified`` (plan on the source model, apply ``u = S x
+ M u_mpc`` with the transform of the true / identified fault), ``oracle`` (plan on the
true target model) and ``certainty_equivalent`` (plan on the nominal model under the
*identified* fault ``F_hat = (A_t_hat A_s_hat^+, B_t_hat B_s_hat^+)``). The identified
models come from least squares on ``pi_s``'s own episodes: ``source_episodes`` on
``P_s`` and the first ``buffer_episodes`` of its evaluation episodes on ``P_t``.
"""

from pathlib import Path

import jax
import jax.numpy as jnp

from jaxtransfer._linalg import matmul
from jaxtransfer.control.mpc import mpc_config, mpc_episode, mpc_returns
from jaxtransfer.env import Env, initial_states
from jaxtransfer.identify import estimate_fault, fit_linear_core
from jaxtransfer.rollout import flatten_episodes
from jaxtransfer.systems import Fault, linearize, no_fault
from jaxtransfer.transform import Transform, mismatch_operator, transform_matrices

POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "certainty_equivalent",
)


def _source_fit(env: Env, x0s: jax.Array):
    nominal = no_fault(env.system.state_dim)
    config = mpc_config(env)
    runs = jax.vmap(lambda x0: mpc_episode(env, nominal, nominal, x0, config=config))(
        x0s
    )
    return fit_linear_core(*flatten_episodes(runs), env.dt)


def mpc_context(env: Env, config, folder: Path) -> dict:
    """The analytic and the identified source models (nothing is saved)."""
    del folder
    x0s = initial_states(env, env.eval_episodes, config.seed)
    A_s_hat, B_s_hat, _ = jax.jit(_source_fit, static_argnums=0)(
        env, x0s[: config.source_episodes]
    )
    A_s, B_s = linearize(env.system)
    return dict(x0s=x0s, A_s=A_s, B_s=B_s, A_s_hat=A_s_hat, B_s_hat=B_s_hat)


def mpc_fault(env: Env, config, context: dict, fault: Fault) -> dict:
    """Per-fault MPC results (one fault; ``vmap`` it): ``(E,)`` returns of
    :data:`POLICIES`, divergence flags, identification diagnostics, residuals."""
    settings = mpc_config(env)
    x0s, A_s, B_s = context["x0s"], context["A_s"], context["B_s"]
    nominal = no_fault(env.system.state_dim)
    A_t, B_t = matmul(fault.F_A, A_s), matmul(fault.F_B, B_s)

    source = jax.vmap(lambda x0: mpc_episode(env, nominal, fault, x0, config=settings))(
        x0s
    )
    buffer = jax.tree.map(lambda a: a[: config.buffer_episodes], source)
    A_t_hat, B_t_hat, fit = fit_linear_core(*flatten_episodes(buffer), env.dt)
    A_src = jnp.stack([A_s, context["A_s_hat"]])
    B_src = jnp.stack([B_s, context["B_s_hat"]])
    A_tgt, B_tgt = jnp.stack([A_t, A_t_hat]), jnp.stack([B_t, B_t_hat])
    transforms = transform_matrices(A_src, B_src, A_tgt, B_tgt)
    pick = lambda i: Transform(S=transforms.S[i], M=transforms.M[i])  # noqa: E731
    estimated = estimate_fault(context["A_s_hat"], context["B_s_hat"], A_t_hat, B_t_hat)
    usable = jnp.all(jnp.isfinite(estimated.F_A)) & jnp.all(jnp.isfinite(estimated.F_B))
    estimated = jax.tree.map(lambda a, b: jnp.where(usable, a, b), estimated, nominal)

    run = lambda model, transform=None: mpc_returns(  # noqa: E731
        env, model, fault, x0s, transform, config=settings
    )
    returns = {
        "source": source.reward.sum(-1),
        "transfer_known": run(nominal, pick(0)),
        "transfer_identified": run(nominal, pick(1)),
        "oracle": run(fault),
        "certainty_equivalent": run(estimated),
    }
    residual = jnp.linalg.norm(
        mismatch_operator(A_src, B_src, A_tgt, B_tgt), axis=(-2, -1)
    )
    out = {f"returns_{name}": returns[name] for name in POLICIES}
    out |= {
        "diverged_source": jnp.any(jnp.abs(source.x_next) >= env.state_bound),
        "oracle_valid": jnp.ones((), bool),
        "certainty_equivalent_valid": usable,
        "identified_full_rank": fit.rank == A_s.shape[-1] + B_s.shape[-1],
        "identified_condition": fit.condition,
        "mismatch_known": residual[0],
        "mismatch_identified": residual[1],
    }
    return out

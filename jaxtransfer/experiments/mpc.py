"""The MPC experiment: box-constrained iLQR planning with and without the transform.

Per fault, all executed on ``P_t`` with the preset's
:func:`~jaxtransfer.control.mpc.mpc_config`: ``source`` (plan on the source model),
``transfer_known`` / ``transfer_identified`` (plan on the source model, apply ``u = S
x + M u_mpc`` with the transform of the true / estimated fault), ``oracle`` (plan on
the true target model) and ``certainty_equivalent`` (plan on the nominal model under
the estimated fault). All five are the one transformed MPC policy with params
``(MPCModel, Transform)`` (``S = 0, M = I`` for the untransformed ones), so they run
as one rollout ``vmap``-ped over their params and the compiled program holds one
planner, not five. The safe-adaptation strategies (every one but ``refined``,
:mod:`~jaxtransfer.experiments.candidates`) wrap the same planner.
"""

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxtransfer.control.mpc import cost_matrix, make_mpc_policy, mpc_config, mpc_model
from jaxtransfer.env import Env
from jaxtransfer.experiments import candidates, gate, safety
from jaxtransfer.experiments.adaptation import (
    adapt,
    dither_keys,
    source_model,
    start_states,
)
from jaxtransfer.experiments.base import CLASSICAL_POLICIES as POLICIES
from jaxtransfer.experiments.base import Experiment
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.rollout import episode_return, noise_keys
from jaxtransfer.transform import Transform, make_transformed_policy


def planner_config(env: Env, config):
    """The :class:`~jaxtransfer.control.mpc.MPCConfig` of ``env`` with the sweep's
    ``mpc_planner``."""
    return mpc_config(env, jacobians=config.mpc_planner)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _source_model(env: Env, config, C: jax.Array, x0s: jax.Array):
    settings = planner_config(env, config)
    model = mpc_model(env, no_fault(env.system.state_dim), C=C)
    policy = make_mpc_policy(env, settings)
    keys = noise_keys(env, config.seed, "source", x0s.shape[0])
    return source_model(env, policy, model, x0s, clip=settings.clip, keys=keys)


def context(env: Env, config, folder: Path | None) -> dict:
    """The evaluation, buffer and forecast states, the cost and the source models
    (nothing is saved)."""
    del folder
    x0s, x0s_buffer = start_states(env, config)
    C = cost_matrix(env)
    source = _source_model(env, config, C, x0s_buffer[: config.source_episodes])
    x0s_forecast = gate.forecast_states(env, config.forecast_episodes, config.seed)
    return {
        "x0s": x0s,
        "x0s_buffer": x0s_buffer,
        "x0s_forecast": x0s_forecast,
        "C": C,
        "source": source,
    }


def per_fault(env: Env, config, context: dict, fault: Fault, index: jax.Array) -> dict:
    """Per-fault results (one fault; ``vmap`` it): ``(E,)`` returns and divergence
    flags of :data:`POLICIES`, identification diagnostics and residuals. The oracle
    is valid where its own episodes stayed bounded. Under a noisy preset every policy
    meets the same noise on the same evaluation episode."""
    settings = planner_config(env, config)
    x0s, C, source = context["x0s"], context["C"], context["source"]
    policy = make_mpc_policy(env, settings)
    transformed = make_transformed_policy(policy)
    nominal = mpc_model(env, no_fault(env.system.state_dim), C=C)
    adaptation = adapt(
        env,
        policy,
        nominal,
        source,
        fault,
        context["x0s_buffer"][: config.buffer_episodes],
        clip=settings.clip,
        keys=noise_keys(env, config.seed, "buffer", config.buffer_episodes, index),
        dither=config.buffer_dither,
        excitation_keys=dither_keys(config.seed, config.buffer_episodes, index),
    )
    known = adaptation.known
    none = Transform(
        S=jnp.zeros_like(known.S), M=jnp.eye(*known.M.shape, dtype=known.M.dtype)
    )
    models = [nominal, nominal, nominal, mpc_model(env, fault, C=C)]
    models.append(mpc_model(env, adaptation.fault_hat, C=C))
    transforms = [none, known, adaptation.identified, none, none]
    params = (
        jax.tree.map(lambda *a: jnp.stack(a), *models),
        jax.tree.map(lambda *a: jnp.stack(a), *transforms),
    )
    keys = noise_keys(env, config.seed, "evaluation", x0s.shape[0], index)
    run = lambda p, x0, key: episode_return(  # noqa: E731
        env, transformed, p, fault, x0, clip=settings.clip, key=key
    )
    episodes = jax.vmap(run, (None, 0, 0))
    returns, hit_bound = jax.vmap(episodes, (0, None, None))(params, x0s, keys)
    hit_bound = hit_bound.any(-1)
    out = {f"returns_{name}": returns[i] for i, name in enumerate(POLICIES)}
    out |= {f"diverged_{name}": hit_bound[i] for i, name in enumerate(POLICIES)}
    out |= {
        "oracle_valid": ~out["diverged_oracle"],
        "certainty_equivalent_valid": adaptation.fault_hat_finite,
    }
    if candidates.chosen(config):
        realised = candidates.classical_realised(returns, hit_bound)
        ce = gate.Candidate(policy, models[4], realised["ce"])
        out |= candidates.evaluate(
            env,
            config,
            context,
            fault,
            index,
            adaptation,
            source,
            policy,
            nominal,
            realised,
            ce,
            clip=settings.clip,
        )
    return out | adaptation.diagnostics(source) | adaptation.matrices()


def settings(env: Env, config) -> dict:
    """The resolved :class:`~jaxtransfer.control.mpc.MPCConfig`."""
    return dataclasses.asdict(planner_config(env, config))


EXPERIMENT = Experiment(
    policies=POLICIES,
    context=context,
    per_fault=per_fault,
    options=(
        "mpc_planner",
        "buffer_dither",
        *(o for o in candidates.OPTIONS if o != "refine_steps"),
    ),
    strategies=("plain", "executed", "nonlinear", "ce", "selected"),
    settings=settings,
    summary=safety.summary,
    noise=True,
)

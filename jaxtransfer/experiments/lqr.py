"""The LQR experiment: the source gain, transformed and re-designed, on each target.

Per fault, on ``P_t``: ``source`` (``u = -K_s x``), ``transfer_known`` and
``transfer_identified`` (``u = S x + M (-K_s x)`` with the transform of the true and
of the estimated fault), ``oracle`` (LQR on the true target linearisation) and
``certainty_equivalent`` (LQR on the identified target model). All five are one
transformed linear feedback with params ``(K, Transform)`` (``S = 0, M = I`` for the
untransformed ones), so they run as one rollout ``vmap``-ped over their params.
Gains are continuous-time (CARE) gains applied at ``dt``, as the authors' did.
"""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxtransfer.control import linear_feedback, lqr
from jaxtransfer.control.lqr import lqr_stabilising
from jaxtransfer.env import Env
from jaxtransfer.experiments import candidates, gate, safety, strategies
from jaxtransfer.experiments.adaptation import (
    adapt,
    dither_keys,
    source_model,
    start_states,
)
from jaxtransfer.experiments.base import CLASSICAL_POLICIES as POLICIES
from jaxtransfer.experiments.base import Experiment
from jaxtransfer.faults import Fault
from jaxtransfer.rollout import episode_return, noise_keys
from jaxtransfer.systems.base import linearize
from jaxtransfer.transform import Transform, make_transformed_policy

STRATEGY_OPTIONS = ("buffer_steps", "buffer_dither", *candidates.OPTIONS)
"""The SweepConfig fields of the safe-adaptation strategies and of the buffer (its
length and its excitation)."""
transformed_feedback = make_transformed_policy(linear_feedback)
"""``u = S x + M (-K x)`` with params ``(K, Transform)``."""


@functools.partial(jax.jit, static_argnums=0)
def _source_model(env: Env, K_s: jax.Array, x0s: jax.Array, keys: jax.Array | None):
    return source_model(env, linear_feedback, K_s, x0s, keys=keys)


def context(env: Env, config, folder: Path | None) -> dict:
    """The source gain ``K_s``, the evaluation states and the source models."""
    del folder  # nothing to cache: K_s is a closed-form design
    A_s, B_s = linearize(env.system)
    K_s, _, _ = lqr(A_s, B_s, env.Q, env.R)
    x0s, x0s_buffer = start_states(env, config)
    source = _source_model(
        env,
        K_s,
        x0s_buffer[: config.source_episodes],
        noise_keys(env, config.seed, "source", config.source_episodes),
    )
    x0s_forecast = gate.forecast_states(env, config.forecast_episodes, config.seed)
    return {
        "K_s": K_s,
        "x0s": x0s,
        "x0s_buffer": x0s_buffer,
        "x0s_forecast": x0s_forecast,
        "source": source,
    }


def per_fault(env: Env, config, context: dict, fault: Fault, index: jax.Array) -> dict:
    """Per-fault results (one fault; ``vmap`` it): ``(E,)`` returns and divergence
    flags of :data:`POLICIES`, the designs' validity, identification diagnostics.

    The oracle is valid where its design is stabilising and its own episodes stayed
    bounded (``oracle_design_stabilising`` keeps the first half alone). Under a noisy
    preset every policy meets the same noise on the same evaluation episode."""
    K_s, x0s, source = context["K_s"], context["x0s"], context["source"]
    buffer = context["x0s_buffer"][: config.buffer_episodes]
    adaptation = adapt(
        env,
        linear_feedback,
        K_s,
        source,
        fault,
        buffer,
        steps=config.buffer_steps,
        keys=noise_keys(env, config.seed, "buffer", config.buffer_episodes, index),
        dither=config.buffer_dither,
        excitation_keys=dither_keys(config.seed, config.buffer_episodes, index),
    )
    A_design = jnp.stack([adaptation.A_t, adaptation.A_t_hat])
    B_design = jnp.stack([adaptation.B_t, adaptation.B_t_hat])
    K_design, _, stabilising = lqr_stabilising(A_design, B_design, env.Q, env.R)
    K_design = jnp.where(stabilising[:, None, None], K_design, 0.0)

    m, n = K_s.shape
    none = Transform(S=jnp.zeros((m, n), K_s.dtype), M=jnp.eye(m, dtype=K_s.dtype))
    transforms = [none, adaptation.known, adaptation.identified, none, none]
    gains = jnp.stack([K_s, K_s, K_s, K_design[0], K_design[1]])
    params = (gains, jax.tree.map(lambda *a: jnp.stack(a), *transforms))
    keys = noise_keys(env, config.seed, "evaluation", x0s.shape[0], index)
    run = lambda p, x0, key: episode_return(  # noqa: E731
        env, transformed_feedback, p, fault, x0, key=key
    )
    episodes = jax.vmap(run, (None, 0, 0))
    returns, hit_bound = jax.vmap(episodes, (0, None, None))(params, x0s, keys)
    hit_bound = hit_bound.any(-1)
    out = {f"returns_{name}": returns[i] for i, name in enumerate(POLICIES)}
    out |= {f"diverged_{name}": hit_bound[i] for i, name in enumerate(POLICIES)}
    out |= {
        "oracle_valid": stabilising[0] & ~out["diverged_oracle"],
        "oracle_design_stabilising": stabilising[0],
        "certainty_equivalent_valid": stabilising[1],
    }
    if candidates.chosen(config):
        realised = candidates.classical_realised(returns, hit_bound)
        ce = gate.Candidate(linear_feedback, K_design[1], realised["ce"])
        out |= candidates.evaluate(
            env,
            config,
            context,
            fault,
            index,
            adaptation,
            source,
            linear_feedback,
            K_s,
            realised,
            ce,
        )
    return out | adaptation.diagnostics(source) | adaptation.matrices()


EXPERIMENT = Experiment(
    policies=POLICIES,
    context=context,
    per_fault=per_fault,
    options=STRATEGY_OPTIONS,
    strategies=strategies.STRATEGIES,
    summary=safety.summary,
    noise=True,
)

"""The safe-adaptation strategies inside a controller's sweep: which ones a config asks
for, and their candidates built from what the controller has on one fault.

A controller lists the strategies it defines in ``Experiment.strategies`` and the
:data:`OPTIONS` among its own; ``--strategy all`` means its list. The LQR experiment
defines every one; PPO every one but ``ce`` (a re-design would be RL on the model);
MPC every one but ``refined`` (its gradient would run back through the planner's
iLQR and box-QP iterations at every step of every episode).
"""

import jax
import jax.numpy as jnp

from jaxtransfer.env import Env
from jaxtransfer.experiments.adaptation import Adaptation, SourceModel
from jaxtransfer.experiments.gate import Candidate, GateSettings, run_strategies
from jaxtransfer.experiments.strategies import (
    STREAMS,
    Allocation,
    make_allocation_policy,
    make_executed_policy,
    make_nonlinear_policy,
    refine_transform,
    structured_estimate,
)
from jaxtransfer.faults import Fault
from jaxtransfer.identify import structural_rank
from jaxtransfer.rollout import AnyPolicy, noise_keys
from jaxtransfer.transform import Transform, make_transformed_policy

OPTIONS = (
    "strategy",
    "forecast_episodes",
    "bootstrap",
    "gate_margin",
    "forecast_width",
    "refine_steps",
    "gate_full_rank",
    "fit_rcond",
    "gate_predictive",
)
"""The :class:`~jaxtransfer.experiments.SweepConfig` fields of the strategies."""


def chosen(config) -> tuple[str, ...]:
    """The strategies a sweep's ``config.strategy`` asks for, in the order of its
    controller's ``Experiment.strategies`` (``"all"``: every one; ``"none"``: none)."""
    from jaxtransfer.experiments.base import controller

    defined = controller(config.controller).strategies
    if config.strategy == "none":
        return ()
    if config.strategy == "all":
        return defined
    return tuple(s for s in defined if s in config.strategy.split(","))


def classical_realised(returns: jax.Array, diverged: jax.Array) -> dict:
    """``realised`` for :func:`evaluate` from a classical experiment's evaluation of
    its five policies (``base.CLASSICAL_POLICIES``): ``returns: (5, E)``, ``diverged:
    (5,)``."""
    from jaxtransfer.experiments.base import CLASSICAL_POLICIES

    return {
        strategy: (returns[i], diverged[i])
        for strategy, i in (
            ("source", CLASSICAL_POLICIES.index("source")),
            ("plain", CLASSICAL_POLICIES.index("transfer_identified")),
            ("ce", CLASSICAL_POLICIES.index("certainty_equivalent")),
        )
    }


def gate_settings(env: Env, config) -> GateSettings:
    """The :class:`~jaxtransfer.experiments.gate.GateSettings` of a sweep's
    config on ``env``."""
    system = env.system
    return GateSettings(
        forecast_episodes=config.forecast_episodes,
        bootstrap=config.bootstrap,
        margin=config.gate_margin,
        width=config.forecast_width,
        min_rank=(
            structural_rank(system, system.nominal_params)
            if config.gate_full_rank
            else 0
        ),
        rcond=config.fit_rcond,
        predictive=config.gate_predictive,
    )


def evaluate(
    env: Env,
    config,
    context: dict,
    fault: Fault,
    index: jax.Array,
    adaptation: Adaptation,
    source: SourceModel,
    policy: AnyPolicy,
    params,
    realised: dict,
    ce: Candidate | None = None,
    *,
    clip: bool = True,
) -> dict:
    """The chosen strategies of one fault (``vmap`` it; see
    :func:`~jaxtransfer.experiments.gate.run_strategies` for what it returns).

    Args:
        context: the sweep's ``x0s: (E, n)``, ``x0s_buffer`` and ``x0s_forecast``.
        adaptation: the fault's :class:`~jaxtransfer.experiments.adaptation.Adaptation`.
        source: the source model the transform used.
        policy, params: the source policy ``u_s = policy(params, x)``.
        realised: ``(returns: (E,), diverged)`` of ``"source"`` and ``"plain"`` (the
            experiment's ``source`` and ``transfer_identified``), and of ``"ce"``
            where the controller has it.
        ce: the controller re-designed on the identified model, for ``ce``.
        clip: whether the plant clips actions (MPC under the paper preset does not).

    ``executed``, ``nonlinear`` and ``refined`` transform ``u_s`` as the strategies'
    module docstring says; ``selected`` chooses among the others chosen.
    """
    names = chosen(config)
    seed = config.seed
    buffer_states = context["x0s_buffer"][: config.buffer_episodes]
    noise = None
    if env.noisy:
        episodes, forecasts = context["x0s"].shape[0], config.forecast_episodes
        noise = (
            noise_keys(env, seed, "evaluation", episodes, index),
            noise_keys(env, seed, "forecast", forecasts, index),
        )
    limit = env.action_limit
    transformed = make_transformed_policy(policy)
    identified = adaptation.identified
    unchanged = Transform(
        S=jnp.zeros_like(identified.S),
        M=jnp.eye(identified.M.shape[-1], dtype=identified.M.dtype),
    )
    gate = gate_settings(env, config)
    structured = structured_estimate(env, adaptation.buffer, rcond=gate.rcond)
    estimate = structured[0]
    if adaptation.B_t_hat.shape[1] == 1:
        executed = Candidate(make_executed_policy(policy, limit), (params, identified))
    else:
        model = Allocation(
            A_s=source.A_hat,
            B_s=source.B_hat,
            A_t=adaptation.A_t_hat,
            B_t=adaptation.B_t_hat,
        )
        executed = Candidate(make_allocation_policy(policy, limit), (params, model))
    builders = {
        "plain": lambda: Candidate(
            transformed, (params, identified), realised["plain"]
        ),
        "executed": lambda: executed,
        "nonlinear": lambda: Candidate(
            make_nonlinear_policy(env, policy), (params, estimate)
        ),
        "ce": lambda: ce,
        "refined": lambda: Candidate(
            transformed,
            (
                params,
                refine_transform(
                    env,
                    policy,
                    params,
                    identified,
                    estimate,
                    buffer_states,
                    steps=config.refine_steps,
                    keys=noise_keys(env, seed, "refine", len(buffer_states), index),
                ),
            ),
        ),
    }
    candidates = {name: builders[name]() for name in names if name != "selected"}
    key = jax.random.fold_in(jax.random.key(seed), STREAMS["bootstrap"])
    key = jax.random.fold_in(key, index)
    out = run_strategies(
        env,
        fault,
        context["x0s"],
        context["x0s_forecast"],
        # pi_s as the transform that changes nothing (u = 0 x + I u_s, the same
        # actions), so that it forecasts in one loop with plain and refined.
        Candidate(transformed, (params, unchanged), realised["source"]),
        candidates,
        adaptation.buffer,
        structured,
        key,
        gate,
        noise,
        clip=clip,
    )
    if "selected" not in names:
        out = {k: v for k, v in out.items() if "selected" not in k}
    return out

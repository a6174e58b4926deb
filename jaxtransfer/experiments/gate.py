r"""The forecast and the gate of the ``selected`` strategy.

Each candidate's return (:mod:`~jaxtransfer.experiments.strategies`) is forecast on
the identified target model (the nominal system under the structured estimate) from
fresh initial states, with an interval from a bootstrap over the buffer's
transitions; the candidate with the best lower bound is deployed if it beats the
forecast of ``pi_s`` by the margin, else ``pi_s`` is kept (and, with
``GateSettings.min_rank``, wherever the buffer leaves the structured estimate
undetermined). :func:`run_strategies` evaluates, forecasts and gates the candidates of
one fault.

Everything is a pure function of pytrees, ``jit``-ed and ``vmap``-ed over faults by the
experiment that uses it.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtransfer import metrics
from jaxtransfer.env import Env, sample_initial_states
from jaxtransfer.experiments.strategies import STREAMS, structured_estimate
from jaxtransfer.faults import Fault
from jaxtransfer.identify import RCOND
from jaxtransfer.rollout import AnyPolicy, Trajectory, episode_return


def bootstrap_weights(key: jax.Array, valid: jax.Array, samples: int) -> jax.Array:
    """``(samples, E, T)`` counts of a multinomial resample of the valid transitions of
    a ``(E, T)`` buffer (each sample draws as many transitions as there are)."""
    flat = valid.reshape(-1).astype(jnp.float32)
    count = flat.sum()
    p = flat / jnp.maximum(count, 1.0)

    def one(key):
        draws = jax.random.choice(key, flat.size, (flat.size,), p=p)
        used = jnp.arange(flat.size, dtype=jnp.float32) < count
        counts = (
            jnp.zeros(flat.size, jnp.float32).at[draws].add(used.astype(jnp.float32))
        )
        return counts.reshape(valid.shape)

    return jax.vmap(one)(jax.random.split(key, samples))


class Forecast(NamedTuple):
    """A forecast of a policy's return on ``P_t`` from the identified model.

    Attributes:
        returns: ``(K,)`` episode returns under the main fit, from ``K`` fresh
            initial states.
        draws: ``(B,)`` the mean returns under the bootstrap refits (same states).
    """

    returns: jax.Array
    draws: jax.Array

    @property
    def mean(self) -> jax.Array:
        """The forecast mean return under the main fit."""
        return self.returns.mean(-1)


def forecast(
    env: Env,
    policy: AnyPolicy,
    policy_params,
    models: Fault,
    x0s: jax.Array,
    keys: jax.Array | None = None,
    *,
    clip: bool = True,
) -> Forecast:
    """Roll ``policy`` out from ``x0s: (K, n)`` on the nominal system under each of
    ``models`` (a ``Fault`` batch ``(1 + B, n, n)``: the main fit, then the
    bootstrap refits), with the action limit and the task's reward: a
    :class:`Forecast`. Under a noisy preset the model has the preset's noise, drawn
    from ``keys: (K,)``, the same for every model. ``clip``: as the plant applies
    actions (:func:`~jaxtransfer.rollout.episode_return`)."""
    run = lambda model, x0, key: episode_return(  # noqa: E731
        env, policy, policy_params, model, x0, clip=clip, key=key
    )[0]
    per_model = lambda model: jax.vmap(run, (None, 0, 0))(model, x0s, keys)  # noqa: E731
    returns = jax.vmap(per_model)(models)
    return Forecast(returns=returns[0], draws=returns[1:].mean(-1))


def run_candidates(
    env: Env,
    candidates: dict[str, "Candidate"],
    models: Fault,
    x0s_forecast: jax.Array,
    forecast_keys: jax.Array | None = None,
    evaluation: tuple | None = None,
    *,
    clip: bool = True,
) -> tuple[dict[str, Forecast], dict[str, tuple]]:
    """:func:`forecast` of each of ``candidates`` and, given ``evaluation = (fault,
    x0s: (E, n), keys: (E,) or None)``, the evaluation on ``P_t`` of each without a
    ``realised`` one: ``(forecasts, realised)``, ``realised[name] = (returns: (E,),
    diverged)``.

    Candidates with the same policy function and params structure (``source``,
    ``plain`` and ``refined`` of :func:`~jaxtransfer.experiments.candidates.evaluate`;
    the LQR's ``ce`` has its own gain) run as one rollout ``vmap``-ped over their
    stacked params, and a group's episodes, its evaluation (where one of them needs
    it) and its forecast on every model from every forecast state, as one flat batch
    of episodes: one loop where there were up to two a candidate, which XLA compiles
    once. Each result equals the candidate's own
    :func:`forecast` and evaluation to float32 round-off."""
    count = jax.tree.leaves(models)[0].shape[0]
    states = x0s_forecast.shape[0]
    repeat = lambda a: None if a is None else jnp.concatenate([a] * count)  # noqa: E731
    flat = {  # model j's episodes from the forecast states are j * states + k
        "fault": jax.tree.map(lambda a: jnp.repeat(a, states, axis=0), models),
        "x0": repeat(x0s_forecast),
        "key": repeat(forecast_keys),
    }
    groups: dict = {}
    for name, candidate in candidates.items():
        leaves, tree = jax.tree.flatten(candidate.params)
        shapes = tuple((jnp.shape(a), jnp.result_type(a)) for a in leaves)
        groups.setdefault((candidate.policy, tree, shapes), []).append(name)
    forecasts, realised = {}, {}
    for (policy, *_), names in groups.items():
        unevaluated = [n for n in names if candidates[n].realised is None]
        episodes, evaluated = flat, 0
        if evaluation is not None and unevaluated:
            fault, x0s, keys = evaluation
            evaluated = x0s.shape[0]
            fault = jax.tree.map(
                lambda a: jnp.broadcast_to(a, (evaluated, *a.shape)), fault
            )
            episodes = jax.tree.map(
                lambda a, b: jnp.concatenate([a, b]),
                {"fault": fault, "x0": x0s, "key": keys},
                flat,
            )
        params = jax.tree.map(
            lambda *p: jnp.stack(p), *(candidates[n].params for n in names)
        )

        def per_candidate(p, policy=policy, episodes=episodes):
            def run(fault, x0, key):
                return episode_return(env, policy, p, fault, x0, clip=clip, key=key)

            return jax.vmap(run)(episodes["fault"], episodes["x0"], episodes["key"])

        returns, hit = jax.vmap(per_candidate)(params)
        on_models = returns[:, evaluated:].reshape(len(names), count, states)
        for i, name in enumerate(names):
            forecasts[name] = Forecast(on_models[i, 0], on_models[i, 1:].mean(-1))
            if name in unevaluated and evaluated:
                realised[name] = (returns[i, :evaluated], hit[i, :evaluated].any())
    return forecasts, realised


def sampling_factor(states: int, episodes: int = 0) -> float:
    """The factor on the variance of returns over initial states that gives a
    forecast's sampling variance: ``1/states`` for the forecast's own mean, plus
    ``1/episodes`` (when ``episodes > 0``) for the evaluation mean it forecasts."""
    return 1.0 / states + (1.0 / episodes if episodes else 0.0)


def spread(f: Forecast, episodes: int) -> jax.Array:
    """The standard deviation of the error of ``f.mean`` as a forecast of a mean over
    ``episodes`` evaluation episodes: the model's (the bootstrap spread) and the two
    samples of initial states' (``K`` forecast states, ``episodes`` evaluation
    ones)."""
    sampling = jnp.var(f.returns, -1) * sampling_factor(f.returns.shape[-1], episodes)
    return jnp.sqrt(jnp.var(f.draws, -1) + sampling)


def interval(f: Forecast, episodes: int, width: float) -> tuple[jax.Array, jax.Array]:
    """``(low, high) = mean -+ width * spread(f, episodes)``."""
    sigma = spread(f, episodes)
    return f.mean - width * sigma, f.mean + width * sigma


def select(
    candidates: Forecast,
    source: Forecast,
    margin: float,
    tolerance: Callable,
    episodes: int = 0,
) -> jax.Array:
    """The gate: the index of the candidate (stacked ``Forecast``, leading axis ``C``)
    whose paired lower bound ``gain - margin * sigma`` is best, where ``gain`` is the
    forecast mean gain over ``pi_s`` on the same fresh states and ``sigma^2`` is the
    bootstrap variance of the paired gain plus its sampling variance over the ``K``
    states (and, with ``episodes > 0``, over that many evaluation states as well, as
    :func:`spread` counts them: the bound is then on the gain a mean over
    ``episodes`` evaluation episodes realises); ``-1`` (keep ``pi_s``) unless that
    bound beats ``tolerance(mean_s)``. A candidate whose bound is not finite (a
    non-finite model) is never chosen."""
    gains = candidates.returns - source.returns[None]  # (C, K) paired per state
    gain = gains.mean(-1)
    model = jnp.var(candidates.draws - source.draws[None], axis=-1)
    samples = sampling_factor(gains.shape[-1], episodes)
    sigma = jnp.sqrt(model + jnp.var(gains, -1) * samples)
    lower = gain - margin * sigma
    lower = jnp.where(jnp.isfinite(lower), lower, -jnp.inf)
    best = jnp.argmax(lower)
    return jnp.where(lower[best] > tolerance(source.mean), best, -1)


class Candidate(NamedTuple):
    """A strategy's policy for ``P_t``.

    Attributes:
        policy: the policy function (static).
        params: its params (a pytree).
        realised: ``(returns: (E,), diverged)`` on ``P_t`` if the experiment already
            evaluated it (``plain`` and ``ce`` are its ``transfer_identified`` and
            ``certainty_equivalent``), else ``None``.
    """

    policy: AnyPolicy
    params: object
    realised: tuple | None = None


class GateSettings(NamedTuple):
    """The forecast's and the gate's settings (static).

    Attributes:
        forecast_episodes: fresh initial states each forecast rolls out from.
        bootstrap: refits of the structured model on resampled buffer transitions.
        margin: the gate's lower bound is ``gain - margin * spread``.
        width: the forecast interval is ``mean -+ width * sigma``.
        min_rank: the gate keeps ``pi_s`` where the structured fit's rank is below
            this (the system's :func:`~jaxtransfer.identify.structural_rank`: the
            buffer leaves some fault directions undetermined); 0: never.
        predictive: the gate's spread also counts the evaluation episodes' states
            (:func:`select` with ``episodes``).
        rcond: the structured fit's relative singular-value cut-off (its main fit
            and refits, and the estimate ``nonlinear`` and ``refined`` use).

    :class:`~jaxtransfer.experiments.SweepConfig` holds the defaults, tuned on seed 1.
    """

    forecast_episodes: int
    bootstrap: int
    margin: float
    width: float
    min_rank: int = 0
    rcond: float | str = RCOND
    predictive: bool = False


def forecast_states(env: Env, count: int, seed: int) -> jax.Array:
    """``(count, n)`` fresh initial states for forecasts, from their own stream (apart
    from the evaluation and buffer states). Their noise keys are ``"forecast"``'s
    (:func:`~jaxtransfer.rollout.noise_keys`)."""
    key = jax.random.fold_in(jax.random.key(seed), STREAMS["forecast_states"])
    return sample_initial_states(env, key, (count,))


def run_strategies(
    env: Env,
    fault: Fault,
    x0s: jax.Array,
    x0s_forecast: jax.Array,
    source: Candidate,
    candidates: dict[str, Candidate],
    buffer: Trajectory,
    structured: tuple,
    key: jax.Array,
    gate: GateSettings,
    noise: tuple[jax.Array, jax.Array] | None = None,
    *,
    clip: bool = True,
) -> dict[str, jax.Array]:
    """Evaluate, forecast and gate the ``candidates`` on one fault (``vmap`` it).

    ``structured``: ``structured_estimate(env, buffer, rcond=gate.rcond)``, the main
    fit (the one ``nonlinear`` and ``refined`` were built on); ``key`` draws the
    bootstrap of its refits; ``noise``, under a noisy preset, is ``(keys: (E,),
    keys: (K,))``: the noise of the evaluation episodes (those the experiment's own
    policies met) and of the forecasts. ``clip``: whether the plant clips actions to
    its limit, in the evaluations and the forecasts alike.

    Returns:
        per candidate without a ``realised`` evaluation, ``returns_<name>: (E,)`` and
        ``diverged_<name>``; per candidate and for ``source``, ``forecast_<name>``,
        ``forecast_<name>_low`` and ``forecast_<name>_high`` (the forecast of the mean
        return over ``E`` evaluation episodes and its interval), and the bootstrap
        ``forecast_<name>_draws: (B,)`` and ``forecast_<name>_episode_std`` they come
        from (so a gate can be re-run offline); ``selected_choice``
        (the index in ``candidates``' order, -1 where ``pi_s`` is kept) and the
        deployed policy's ``returns_selected`` / ``diverged_selected``; the structured
        estimate ``structured_F_A``, ``structured_F_B`` and its fit's ``rank``,
        ``residual``.
    """
    episodes = x0s.shape[0]
    eval_keys, forecast_keys = (None, None) if noise is None else noise

    estimate, fit = structured
    weights = bootstrap_weights(key, buffer.valid, gate.bootstrap)
    refits, _ = jax.vmap(
        lambda w: structured_estimate(env, buffer, w, rcond=gate.rcond)
    )(weights)
    models = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), estimate, refits)

    out = {
        "structured_F_A": estimate.F_A,
        "structured_F_B": estimate.F_B,
        "structured_rank": fit.rank,
        "structured_residual": fit.residual,
    }
    everyone = {"source": source, **candidates}
    forecasts, realised = run_candidates(
        env,
        everyone,
        models,
        x0s_forecast,
        forecast_keys,
        (fault, x0s, eval_keys),
        clip=clip,
    )
    for name, candidate in everyone.items():
        low, high = interval(forecasts[name], episodes, gate.width)
        out |= {
            f"forecast_{name}": forecasts[name].mean,
            f"forecast_{name}_low": low,
            f"forecast_{name}_high": high,
            f"forecast_{name}_draws": forecasts[name].draws,
            f"forecast_{name}_returns": forecasts[name].returns,
        }
        if candidate.realised is None and name != "source":
            out[f"returns_{name}"], out[f"diverged_{name}"] = realised[name]
        else:
            realised.setdefault(name, candidate.realised)
    names = list(candidates)
    stacked = jax.tree.map(lambda *f: jnp.stack(f), *(forecasts[n] for n in names))
    tolerance = lambda J: metrics.REL_TOL * jnp.abs(J) + metrics.ABS_TOL  # noqa: E731
    choice = select(
        stacked,
        forecasts["source"],
        gate.margin,
        tolerance,
        episodes if gate.predictive else 0,
    )
    if gate.min_rank:
        choice = jnp.where(fit.rank < gate.min_rank, -1, choice)
    returns = jnp.stack([realised["source"][0], *(realised[n][0] for n in names)])
    hits = jnp.stack([realised["source"][1], *(realised[n][1] for n in names)])
    out |= {
        "selected_choice": choice.astype(jnp.int32),
        "returns_selected": returns[choice + 1],
        "diverged_selected": hits[choice + 1],
    }
    return out

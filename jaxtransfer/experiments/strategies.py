r"""Safe adaptation: strategies that map what a deployed controller has to a policy for
``P_t``, a forecast of each from the identified target model, and a gate.

A strategy sees the source policy, the source model and ``pi_s``'s buffer on ``P_t``,
never the true fault. The candidates:

- ``plain``: the paper's transform from the identified models, ``u = S x + M u_s``;
- ``executed``: the transform of the executed (clipped) source action, ``u = S x + M
  clip(u_s)`` (for ``m > 1``, box-constrained allocation: ``min ||B_t u - r||`` over
  ``|u| <= u_max``, ``r = (A_s - A_t) x + B_s clip(u_s)``);
- ``nonlinear``: the state-dependent transform of the control-affine structure with
  the structured estimate ``(F_A, F_B)`` (:func:`~jaxtransfer.identify.fit_fault_core`),

  .. math::  u_t = (F_B g(x))^+ \big((I - F_A) f(x) + g(x) u_s\big);

- ``ce``: the controller re-designed on the identified target model (the controller's
  own, e.g. LQR on ``(A_t_hat, B_t_hat)``);
- ``refined``: ``(S, M)`` of ``plain`` refined by gradient ascent on the return of the
  identified target model, through the jitted rollout with a straight-through clip;
- ``selected``: each candidate's return forecast on the identified target model (the
  nominal system under the structured estimate) from fresh initial states, with an
  interval from a bootstrap over the buffer's transitions; the candidate with the best
  lower bound is deployed if it beats the forecast of ``pi_s`` by the margin, else
  ``pi_s`` is kept (and, with ``GateSettings.min_rank``, wherever the buffer leaves
  the structured estimate undetermined).

Everything is a pure function of pytrees, ``jit``-ed and ``vmap``-ed over faults by the
experiment that uses it.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxtransfer import metrics
from jaxtransfer._linalg import (
    cholesky_factor,
    cholesky_solve,
    entries,
    matmul,
    matvec_columns,
    trace,
)
from jaxtransfer.control.ilqr import box_qp
from jaxtransfer.env import Env, sample_initial_states
from jaxtransfer.faults import Fault
from jaxtransfer.identify import RCOND, fit_fault_core
from jaxtransfer.rollout import AnyPolicy, Trajectory, episode_return, map_action
from jaxtransfer.transform import Transform, apply

CANDIDATES = ("plain", "executed", "nonlinear", "ce", "refined")
"""The candidates a sweep can evaluate; ``selected`` chooses among those chosen with
it (all of them with ``--strategy all``)."""
STRATEGIES = (*CANDIDATES, "selected")
STREAMS = {"forecast_states": 200, "bootstrap": 201}
"""The strategies' own key streams, ``fold_in(key(seed), stream)``: apart from the
faults' (``FAMILIES.index``), the buffer states' (1), the noise keys' (``100 + s``)
and PPO's (0-4). The bootstrap of fault ``i`` draws from ``fold_in(bootstrap, i)``."""
STRATEGIES_VERSION = 1
"""Enters the fingerprint of sweeps that run strategies (only theirs): bump it when a
change alters what the strategies compute. 1: their own :data:`STREAMS` (before, the
forecast states drew from stream 2 and fault ``i``'s bootstrap from
``fold_in(key(seed), i)``, keys other streams use)."""
ALLOCATION_VERSION = 1
"""Enters the fingerprint of strategy sweeps on systems with several inputs (only
theirs): bump it when a change alters the box allocation of ``executed``. 1: the ridge
:data:`ALLOCATION_RIDGE` (before: an absolute ``1e-8``)."""


def make_executed_policy(source_policy: AnyPolicy, limit: float) -> AnyPolicy:
    """``u = S x + M clip(u_s)`` with params ``(source_params, Transform)`` (one input:
    the closed form; several: box allocation needs the model, see
    :func:`make_allocation_policy`)."""
    return map_action(
        source_policy, lambda t, x, u_s: apply(t, x, jnp.clip(u_s, -limit, limit))
    )


class Allocation(NamedTuple):
    """Params of box-constrained allocation: ``A_s, B_s`` the source model, ``A_t,
    B_t`` the identified target model."""

    A_s: jax.Array
    B_s: jax.Array
    A_t: jax.Array
    B_t: jax.Array


ALLOCATION_RIDGE = 1e-5
"""The box allocation's ridge on ``B_t^T B_t``, relative to its diagonal (each input in
its own scale), above float32's round-off: an input that the buffer never moved leaves
a zero column in the identified ``B_t``, and with an absolute ``1e-8`` the float32
Cholesky of ``B_t^T B_t`` returned NaN actions on a third of the spacecraft's actuator
faults. An exactly zero column gets ``1e-12 trace(B_t^T B_t)``."""


def make_allocation_policy(source_policy: AnyPolicy, limit: float) -> AnyPolicy:
    """``executed`` for several inputs: ``u = argmin_{|u| <= limit} ||B_t u - r||^2``
    (with the ridge :data:`ALLOCATION_RIDGE`), ``r = (A_s - A_t) x + B_s clip(u_s)``,
    by the projected-Newton box QP; params ``(source_params, Allocation)``."""

    def allocate(model: Allocation, x, u_s):
        u_s = jnp.clip(u_s, -limit, limit)
        r = (model.A_s - model.A_t) @ x + model.B_s @ u_s
        H = model.B_t.T @ model.B_t
        floor = 1e-12 * trace(H) + 1e-30  # a column that is exactly zero
        H = H + jnp.diag(ALLOCATION_RIDGE * jnp.diagonal(H) + floor)
        u, _ = box_qp(
            H, -model.B_t.T @ r, -limit * jnp.ones_like(u_s), limit * jnp.ones_like(u_s)
        )
        return u

    return map_action(source_policy, allocate)


def make_nonlinear_policy(env: Env, source_policy: AnyPolicy) -> AnyPolicy:
    """``u = (F_B g(x))^+ ((I - F_A) f(x) + g(x) u_s)`` with params ``(source_params,
    Fault)``; the pseudo-inverse of the ``(n, m)`` matrix ``F_B g(x)`` by its Gram
    matrix (zero where ``F_B g(x)`` vanishes), solved in closed form: a division for
    one input, an unrolled Cholesky for several.

    Every product is elementwise (:mod:`jaxtransfer._linalg`), so that a step of the
    rollouts' loops fuses over the batch: with ``@`` each product was a batched
    ``dot`` per step (docs/safety.md, "The forecast's cost"); with a LAPACK solve
    there, a batched custom call per step, and the spacecraft's chunk program hung on
    XLA:CPU (docs/safety.md)."""
    system, params = env.system, env.system.nominal_params

    def reallocate(fault: Fault, x, u_s):
        g = system.input_field(params, x)
        eye = jnp.eye(x.shape[-1], dtype=x.dtype)
        want = matvec_columns(eye - fault.F_A, system.drift(params, x))
        want = want + matvec_columns(g, u_s)
        G = matmul(fault.F_B, g)
        gram = matmul(G.T, G)
        m = gram.shape[0]
        scale = trace(gram)
        gram = gram + (1e-7 * scale + 1e-30) * jnp.eye(m, dtype=x.dtype)
        rhs = matvec_columns(G.T, want)
        if m == 1:
            u = rhs / gram[0]
        else:
            factor = cholesky_factor(entries(gram))
            u = jnp.stack(cholesky_solve(factor, list(rhs)))
        return jnp.where(scale > 0, u, 0.0 * u_s)

    return map_action(source_policy, reallocate)


def structured_estimate(
    env: Env,
    buffer: Trajectory,
    weights: jax.Array | None = None,
    rcond: float | str = RCOND,
):
    """``(Fault, FitDiagnostics)``: the structured fit of ``buffer: (E, T, ...)``;
    ``weights: (E, T)`` counts each transition (a bootstrap resample), ``None`` takes
    each valid one once; ``rcond``: the fit's singular-value cut-off."""
    return fit_fault_core(
        env.system,
        env.system.nominal_params,
        buffer.x,
        buffer.u,
        buffer.x_next,
        buffer.valid,
        env.dt,
        env.integrator,
        env.state_bound,
        weights,
        rcond,
    )


def refine_transform(
    env: Env,
    source_policy: AnyPolicy,
    source_params,
    transform: Transform,
    model: Fault,
    x0s: jax.Array,
    *,
    steps: int = 10,
    learning_rate: float = 0.05,
    keys: jax.Array | None = None,
) -> Transform:
    """``(S, M)`` after ``steps`` of Adam ascent on the mean return of the transformed
    policy on the model ``(nominal system, model)`` from ``x0s`` (``keys``: their noise
    keys under a noisy preset, the same at every step), starting at ``transform``. The
    action limit is a straight-through clip (the forward pass clips, the gradient
    passes through), so saturated steps still teach; the step size is relative to
    ``max(|S|, |M|)``."""
    limit = env.action_limit

    def policy(policy_params, x):
        params, t = policy_params
        u = apply(t, x, source_policy(params, x))
        return u + jax.lax.stop_gradient(jnp.clip(u, -limit, limit) - u)

    def loss(t):
        run = lambda x0, key: episode_return(  # noqa: E731
            env, policy, (source_params, t), model, x0, clip=False, key=key
        )
        returns, _ = jax.vmap(run)(x0s, keys)
        return -jnp.mean(returns)

    scale = jnp.maximum(jnp.max(jnp.abs(transform.S)), jnp.max(jnp.abs(transform.M)))
    tx = optax.adam(learning_rate)

    def step(carry, _):
        t, state, best, best_loss = carry
        value, grad = jax.value_and_grad(loss)(t)
        better = value < best_loss
        best = jax.tree.map(lambda a, b: jnp.where(better, a, b), t, best)
        best_loss = jnp.where(better, value, best_loss)
        # optax's bias correction computes float ** int32 (see rl.ppo).
        with jax.numpy_dtype_promotion("standard"):
            updates, state = tx.update(grad, state)
        updates = jax.tree.map(lambda u: u * scale, updates)
        return (optax.apply_updates(t, updates), state, best, best_loss), None

    init = (transform, tx.init(transform), transform, jnp.asarray(jnp.inf, jnp.float32))
    (last, _, best, best_loss), _ = jax.lax.scan(step, init, length=steps)
    final = loss(last)
    return jax.tree.map(lambda a, b: jnp.where(final < best_loss, a, b), last, best)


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


def forecast_candidates(
    env: Env,
    candidates: dict[str, "Candidate"],
    models: Fault,
    x0s: jax.Array,
    keys: jax.Array | None = None,
    *,
    clip: bool = True,
) -> dict[str, Forecast]:
    """:func:`forecast` of each of ``candidates``, those with the same policy function
    and params structure as one rollout ``vmap``-ped over their stacked params (the
    LQR's ``source`` and ``ce``, and ``plain`` and ``refined``): one loop where there
    were several, which XLA compiles once."""
    groups: dict = {}
    for name, candidate in candidates.items():
        leaves, tree = jax.tree.flatten(candidate.params)
        shapes = tuple((jnp.shape(a), jnp.result_type(a)) for a in leaves)
        groups.setdefault((candidate.policy, tree, shapes), []).append(name)
    out = {}
    for (policy, *_), names in groups.items():
        params = jax.tree.map(
            lambda *p: jnp.stack(p), *(candidates[n].params for n in names)
        )
        stacked = jax.vmap(
            lambda p: forecast(env, policy, p, models, x0s, keys, clip=clip)  # noqa: B023
        )(params)
        for i, name in enumerate(names):
            out[name] = Forecast(stacked.returns[i], stacked.draws[i])
    return out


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

    def realise(candidate: Candidate):
        if candidate.realised is not None:
            return candidate.realised
        run = lambda x0, k: episode_return(  # noqa: E731
            env, candidate.policy, candidate.params, fault, x0, clip=clip, key=k
        )
        returns, hit = jax.vmap(run)(x0s, eval_keys)
        return returns, hit.any()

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
    forecasts = forecast_candidates(
        env, everyone, models, x0s_forecast, forecast_keys, clip=clip
    )
    realised = {}
    for name, candidate in everyone.items():
        low, high = interval(forecasts[name], episodes, gate.width)
        out |= {
            f"forecast_{name}": forecasts[name].mean,
            f"forecast_{name}_low": low,
            f"forecast_{name}_high": high,
            f"forecast_{name}_draws": forecasts[name].draws,
            f"forecast_{name}_returns": forecasts[name].returns,
        }
        realised[name] = realise(candidate)
        if candidate.realised is None and name != "source":
            out[f"returns_{name}"], out[f"diverged_{name}"] = realised[name]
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

"""The identify-and-transform block, written once for every controller and table.

From the source policy's own episodes: fit the source model on ``P_s`` (once per
sweep) and the target model on ``P_t`` (per fault), estimate the fault, and build the
transform twice, from the true fault (``known``) and from the estimate
(``identified``):

.. math::  \\hat F_A = \\hat A_t \\hat A_s^+, \\quad \\hat F_B = \\hat B_t \\hat B_s^+,
           \\quad u_t = S x + M u_s \\text{ with } (S, M) \\text{ of }
           (\\hat A_s, \\hat B_s, \\hat F_A \\hat A_s, \\hat F_B \\hat B_s).

Pure functions of pytrees: ``jit`` and ``vmap`` them over faults (and over seeds).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxtransfer._linalg import matmul
from jaxtransfer.env import Env, held_out_states, initial_states, sample_initial_states
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.identify import (
    FitDiagnostics,
    add_rows,
    estimate_fault,
    fit_linear_core,
    fit_normal_equations,
    no_rows,
    normal_equations,
)
from jaxtransfer.rollout import (
    AnyPolicy,
    PolicyParams,
    StatefulPolicy,
    StepSum,
    Trajectory,
    as_stateful,
    episode_keys,
    flatten_episodes,
    rollout,
    rollout_with_sum,
)
from jaxtransfer.systems.base import linearize, split
from jaxtransfer.transform import Transform, mismatch_operator, transform_from_fault


def start_states(env: Env, config) -> tuple[jax.Array, jax.Array]:
    """``(x0s: (E, n), x0s_buffer: (B, n))``: the evaluation states and the starts of
    the identification episodes (``B = max(buffer_episodes, source_episodes)``).

    With ``config.held_out_buffer`` the buffer starts are drawn apart from the
    evaluation states (:func:`~jaxtransfer.env.held_out_states`), so no fit sees an
    evaluation episode; without it they are the first evaluation states, as the
    authors' tables had them.
    """
    x0s = initial_states(env, env.eval_episodes, config.seed)
    count = max(config.buffer_episodes, config.source_episodes)
    if config.held_out_buffer:
        return x0s, held_out_states(env, count, config.seed)
    return x0s, x0s[:count]


FAULT_STATES_STREAM = 400
"""The key stream of the states each fault draws for itself with
``config.states_per_fault``: fault ``i``'s evaluation, buffer and forecast states
come from ``fold_in(fold_in(fold_in(key(seed), FAULT_STATES_STREAM), i), j)``, ``j =
0, 1, 2`` (apart from every other stream)."""


def fault_states(env: Env, config, context: dict, index: jax.Array) -> dict:
    """``context`` with fault ``index``'s own ``x0s: (E, n)``, ``x0s_buffer`` and
    ``x0s_forecast`` (the shapes of the shared ones; drawn by
    :func:`~jaxtransfer.env.sample_initial_states`, whatever the preset's stream)
    where ``config.states_per_fault`` (else ``context``). The source model stays the
    one fitted on ``P_s`` once."""
    if not config.states_per_fault:
        return context
    names = ("x0s", "x0s_buffer", "x0s_forecast")
    keys = episode_keys(config.seed, FAULT_STATES_STREAM, len(names), index)
    own = {
        name: sample_initial_states(env, key, context[name].shape[:1])
        for key, name in zip(keys, names)
    }
    if not config.held_out_buffer:  # the buffer reuses the first evaluation states
        own["x0s_buffer"] = own["x0s"][: context["x0s_buffer"].shape[0]]
    return context | own


DITHER_STREAM = 300
"""The buffer dither's key stream, ``fold_in(key(seed), DITHER_STREAM)`` (apart from
the strategies' and the noise's): fault ``i``'s episode ``e`` draws from
``fold_in(fold_in(stream, i), e)``, step ``t`` from ``fold_in`` of that with ``t``."""


def dither_keys(seed: int, count: int, index: jax.Array) -> jax.Array:
    """``(count,)`` dither keys of fault ``index``'s buffer episodes."""
    return episode_keys(seed, DITHER_STREAM, count, index)


def dithered(policy: AnyPolicy, std: float, limit: float = jnp.inf) -> StatefulPolicy:
    """``policy`` with seeded Gaussian excitation about its executed action, ``u_t =
    clip(u(x_t), -limit, limit) + std * N(0, I)``, step ``t``'s drawn from
    ``fold_in(key, t)``: params ``(policy_params, key)``. About the executed action,
    so that a saturated input is excited too (``u(x_t) + std N`` would stay clipped).
    The step counter is the carry's, so it stays unbatched under ``vmap``."""
    inner = as_stateful(policy)

    def init(params, state):
        return inner.init(params[0], state), jnp.zeros((), jnp.int32)

    def act(params, carry, state):
        policy_params, key = params
        memory, t = carry
        u, memory = inner.act(policy_params, memory, state)
        noise = jax.random.normal(jax.random.fold_in(key, t), u.shape, u.dtype)
        return jnp.clip(u, -limit, limit) + std * noise, (memory, t + 1)

    return StatefulPolicy(init=init, act=act, period=inner.period)


class SourceModel(NamedTuple):
    """The source's linear models.

    Attributes:
        A, B: ``(n, n)``, ``(n, m)``: the analytic linearisation about the origin.
        A_hat, B_hat: the same fitted to episodes of ``pi_s`` on ``P_s``.
        fit: the source fit's :class:`~jaxtransfer.identify.FitDiagnostics`.
    """

    A: jax.Array
    B: jax.Array
    A_hat: jax.Array
    B_hat: jax.Array
    fit: FitDiagnostics


def episodes(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0s: jax.Array,
    *,
    clip: bool = True,
    keys: jax.Array | None = None,
) -> Trajectory:
    """Episodes of ``policy`` on ``fault`` from ``x0s: (E, n)``: ``(E, T, ...)``
    (``keys: (E,)``: their noise keys under a noisy preset)."""
    return jax.vmap(
        lambda x0, key: rollout(
            env, policy, policy_params, fault, x0, clip=clip, key=key
        )
    )(x0s, keys)


def fit_episodes(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0s: jax.Array,
    *,
    clip: bool = True,
    keys: jax.Array | None = None,
):
    """``(A_hat, B_hat, FitDiagnostics)`` from episodes of ``policy`` on ``fault``
    started at ``x0s: (E, n)`` (``keys``: as :func:`episodes`)."""
    runs = episodes(env, policy, policy_params, fault, x0s, clip=clip, keys=keys)
    return fit_linear_core(*flatten_episodes(runs), env.dt)


def source_model(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    x0s: jax.Array,
    *,
    clip: bool = True,
    keys: jax.Array | None = None,
) -> SourceModel:
    """:class:`SourceModel` of ``env`` from ``pi_s``'s episodes on ``P_s`` at ``x0s``
    (``keys``: as :func:`episodes`)."""
    A, B = linearize(env.system)
    nominal = no_fault(env.system.state_dim)
    A_hat, B_hat, fit = fit_episodes(
        env, policy, policy_params, nominal, x0s, clip=clip, keys=keys
    )
    return SourceModel(A=A, B=B, A_hat=A_hat, B_hat=B_hat, fit=fit)


class Adaptation(NamedTuple):
    """What a deployed controller learns about one fault, and the transforms.

    Attributes:
        known: the :class:`~jaxtransfer.transform.Transform` of the true fault and the
            analytic source model.
        identified: the transform of the estimated fault and the fitted source model.
        A_t, B_t: the true target linearisation ``F_A A_s``, ``F_B B_s``.
        A_t_hat, B_t_hat: the target model fitted to ``pi_s``'s buffer on ``P_t``.
        fault_hat: the estimated :class:`~jaxtransfer.faults.Fault` (the identity
            where the estimate was not finite).
        fault_hat_finite: bool, the estimate was finite.
        fit: the target fit's diagnostics.
        buffer: ``pi_s``'s episodes on ``P_t`` that the fit used, ``(E_b, T, ...)``.
        buffer_returns: with a dither, ``(returns, undithered)``, each ``(E_b,)``:
            the buffer episodes' returns with it and without (what the excitation
            costs); ``None`` without.
    """

    known: Transform
    identified: Transform
    A_t: jax.Array
    B_t: jax.Array
    A_t_hat: jax.Array
    B_t_hat: jax.Array
    fault_hat: Fault
    fault_hat_finite: jax.Array
    fit: FitDiagnostics
    buffer: Trajectory
    buffer_returns: tuple | None = None

    def diagnostics(self, source: SourceModel) -> dict[str, jax.Array]:
        """Per-fault scalars: the target fit's rank (and whether it is full), condition
        number and RMS residual, and the pseudo-inverse residuals ``||(I - B_t B_t^+)[A_s - A_t,
        B_s]||_F`` of the known and identified models (what no target action can
        reproduce); with a dither, ``buffer_returns`` and ``buffer_returns_undithered``
        (``(E_b,)``)."""
        n, m = self.B_t.shape
        residual = jnp.linalg.norm(
            mismatch_operator(
                jnp.stack([source.A, source.A_hat]),
                jnp.stack([source.B, source.B_hat]),
                jnp.stack([self.A_t, self.A_t_hat]),
                jnp.stack([self.B_t, self.B_t_hat]),
            ),
            axis=(-2, -1),
        )
        dither = {}
        if self.buffer_returns is not None:
            returns, undithered = self.buffer_returns
            dither = {
                "buffer_returns": returns,
                "buffer_returns_undithered": undithered,
            }
        return dither | {
            "identified_full_rank": self.fit.rank == n + m,
            "identified_rank": self.fit.rank,
            "identified_condition": self.fit.condition,
            "identified_residual": self.fit.residual,
            "mismatch_known": residual[0],
            "mismatch_identified": residual[1],
        }

    def matrices(self) -> dict[str, jax.Array]:
        """The identified target model, the estimated fault and both transforms."""
        return {
            "identified_A_t": self.A_t_hat,
            "identified_B_t": self.B_t_hat,
            "identified_F_A": self.fault_hat.F_A,
            "identified_F_B": self.fault_hat.F_B,
            "transform_known_S": self.known.S,
            "transform_known_M": self.known.M,
            "transform_identified_S": self.identified.S,
            "transform_identified_M": self.identified.M,
        }


@functools.cache
def fit_sums(n: int, m: int) -> StepSum:
    """The target fit's :class:`~jaxtransfer.identify.NormalEquations` of ``n``
    states and ``m`` inputs, summed over each buffer episode's steps in the rollout's
    carry (no rows are written). Cached: one object per shape, as the batch-last
    episodes are cached on it."""
    return StepSum(
        zeros=lambda shape: no_rows(n + m, n, shape),
        add=lambda sums, xs, us, xs_next, valid: add_rows(
            sums, xs + us, xs_next, valid
        ),
    )


def adapt(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    source: SourceModel,
    fault: Fault,
    x0s_buffer: jax.Array,
    *,
    clip: bool = True,
    steps: int = 0,
    keys: jax.Array | None = None,
    dither: float = 0.0,
    excitation_keys: jax.Array | None = None,
) -> Adaptation:
    """Identify ``P_t`` from ``pi_s``'s episodes at ``x0s_buffer: (E_b, n)`` (``keys:
    (E_b,)``, their noise keys under a noisy preset) and build both transforms;
    ``steps > 0`` keeps only the buffer's first ``steps`` transitions (episode by
    episode). ``dither > 0`` excites the buffer episodes (:func:`dithered`, standard
    deviation ``dither`` times the action limit, ``excitation_keys: (E_b,)`` from
    :func:`dither_keys`) and also runs them without, for the cost.

    The estimated fault falls back to the identity where the fit leaves it non-finite
    (a rank-deficient buffer), so the transforms built from it stay finite.
    """
    A_t, B_t = matmul(fault.F_A, source.A), matmul(fault.F_B, source.B)
    summed = fit_sums(*B_t.shape)

    def buffer_episodes(policy, excitation_keys=None):  # (E_b, T, ...) and the sums
        def run(x0, key, excitation):
            params = (
                policy_params if excitation is None else (policy_params, excitation)
            )
            return rollout_with_sum(
                env, policy, params, fault, x0, summed, clip=clip, key=key
            )

        return jax.vmap(run)(x0s_buffer, keys, excitation_keys)

    buffer, sums = buffer_episodes(policy)
    buffer_returns = None
    if dither:
        limit = env.action_limit if clip else jnp.inf
        excited = dithered(policy, dither * env.action_limit, limit)
        undithered = buffer
        buffer, sums = buffer_episodes(excited, excitation_keys)
        buffer_returns = (buffer.reward.sum(-1), undithered.reward.sum(-1))
    if steps:
        taken = jnp.cumsum(buffer.valid.reshape(-1)).reshape(buffer.valid.shape)
        buffer = buffer._replace(valid=buffer.valid & (taken <= steps))
        columns = split(buffer.x) + split(buffer.u)
        sums = normal_equations(columns, split(buffer.x_next), buffer.valid)
    A_t_hat, B_t_hat, fit = fit_normal_equations(sums, env.dt, A_t.dtype)
    estimated = estimate_fault(source.A_hat, source.B_hat, A_t_hat, B_t_hat)
    finite = jnp.all(jnp.isfinite(estimated.F_A)) & jnp.all(jnp.isfinite(estimated.F_B))
    nominal = no_fault(env.system.state_dim)
    estimated = jax.tree.map(lambda a, b: jnp.where(finite, a, b), estimated, nominal)
    return Adaptation(
        known=transform_from_fault(source.A, source.B, fault.F_A, fault.F_B),
        identified=transform_from_fault(
            source.A_hat, source.B_hat, estimated.F_A, estimated.F_B
        ),
        A_t=A_t,
        B_t=B_t,
        A_t_hat=A_t_hat,
        B_t_hat=B_t_hat,
        fault_hat=estimated,
        fault_hat_finite=finite,
        fit=fit,
        buffer=buffer,
        buffer_returns=buffer_returns,
    )

r"""Safe adaptation: the strategies that map what a deployed controller has to a policy
for ``P_t``. Their forecast and the gate: :mod:`~jaxtransfer.experiments.gate`.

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
- ``selected``: a forecast of each and a gate between them
  (:mod:`~jaxtransfer.experiments.gate`).

Everything is a pure function of pytrees, ``jit``-ed and ``vmap``-ed over faults by the
experiment that uses it.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxtransfer._linalg import (
    cholesky_factor,
    cholesky_solve,
    entries,
    matmul,
    matvec_columns,
    trace,
)
from jaxtransfer.control.ilqr import box_qp
from jaxtransfer.env import Env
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
    """``(S, M)``: the best on the model of ``transform`` and the ``steps`` iterates of
    Adam ascent from it on the mean return of the transformed policy on the model
    ``(nominal system, model)`` from ``x0s`` (``keys``: their noise keys under a noisy
    preset, the same at every step). The action limit is a straight-through clip (the
    forward pass clips, the gradient passes through), so saturated steps still teach;
    the step size is relative to ``max(|S|, |M|)``. Each iterate's return comes from
    the pass that takes its gradient (the last gradient goes unused), so the rollout
    is one loop."""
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
    (_, _, best, _), _ = jax.lax.scan(step, init, length=steps + 1)
    return best

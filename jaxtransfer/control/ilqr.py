r"""Box-constrained iLQR (control-limited DDP) on a generic differentiable model.

Minimises, over ``T`` stages of a model ``z' = model(z, u)``,

.. math::  \sum_{t=0}^{T-1} \tfrac12 \tau_t^T C \tau_t, \quad
           \tau_t = [z_t; u_t], \quad |u_t| \le u_{max},

as mpc.pytorch (Amos et al. 2018) does, following Tassa, Mansard and Todorov (2014).
As there, there is no terminal state: the cost counts ``z_0 .. z_{T-1}``, so the last
action only pays its own cost and is zero. From the initial plan, each of a fixed
number of iterations (i) linearises the model along the current plan by forward-mode
derivatives (``jax.jvp``, one per input direction), (ii) runs a Riccati backward pass
whose control step solves the box-constrained QP (closed form for one control,
projected Newton for more; clamped controls get zero feedback), and (iii) rolls the
new plan out through the model with the step sizes ``decay^j``, keeping the first
that does not raise the model cost (the last if none). The best plan seen is
returned; the iterations freeze once the full step is below ``CONVERGENCE_EPS`` or
more than ``NOT_IMPROVED_LIMIT`` in a row found no better plan. Nothing here knows an
environment: :mod:`jaxtransfer.control.mpc` makes one the model.

Layout. Every array of the solver carries its batch axes last (matrices ``(p, q,
...)``), and :func:`ilqr` is a ``custom_vmap`` whose rule puts each ``vmap`` axis
there instead of batching the solver: XLA's loops then run over the batch, whose
entries are contiguous, not over tiny matrices, and the small solves are unrolled
Cholesky on the entries, not one LAPACK call per matrix. The scans that step the
model carry the state by components, so that XLA does not fuse every component's
step into one loop per output entry. For the same reason the Riccati pass's ``V F``,
``Q`` and ``q`` and the forward pass's feedback are each one reduce
(:func:`~jaxtransfer._fusion.kept_sum`), computed once, rather than sums of products that XLA:CPU would
recompute inside every consumer (``benchmarks/mpc_plan.py``; docs/benchmarks.md,
target 5).
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer._fusion import kept_sum
from jaxtransfer._linalg import cholesky_factor, cholesky_solve

CONVERGENCE_EPS = 1e-7
"""Stop once ``||u_new(alpha=1) - u||`` is below this (mpc.pytorch ``eps``)."""
BEST_COST_EPS = 1e-4
"""A new plan replaces the best when its cost is at most ``best + BEST_COST_EPS``."""
NOT_IMPROVED_LIMIT = 5
"""Stop after this many iterations in a row (plus one) without a new best plan."""
QP_ITERATIONS = 10
"""Projected-Newton iterations of the box QP (more than one control only)."""
QP_BACKTRACKS = 10
"""Step sizes ``0.1^j`` tried by the QP's Armijo search."""
QP_ARMIJO = 0.1
"""Armijo fraction of the QP's line search."""


@dataclasses.dataclass(frozen=True)
class ILQRConfig:
    """Static settings of the solver.

    Attributes:
        iterations: iLQR iterations per plan.
        action_limit: the box ``|u| <= action_limit``.
        line_search_steps: the forward pass tries the step sizes
            ``line_search_decay^j`` for ``j < line_search_steps``.
        line_search_decay: their ratio.
    """

    iterations: int = 10
    action_limit: float = 1.0
    line_search_steps: int = 10
    line_search_decay: float = 0.2

    def __post_init__(self):
        for name in ("iterations", "line_search_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if not self.action_limit > 0:
            raise ValueError(f"action_limit must be > 0, got {self.action_limit!r}")
        if not 0 < self.line_search_decay < 1:
            raise ValueError(
                f"line_search_decay must be in (0, 1), got {self.line_search_decay!r}"
            )


# ---------------------------------------------------------------------------------
# Batch-last arrays: matrices ``(p, q, ...)``, vectors ``(p, ...)``, with the batch
# axes ``...`` last (none for one problem).


def _mv(M: jax.Array, v: jax.Array) -> jax.Array:
    """``M @ v`` for ``M: (p, q, ...)``, ``v: (q, ...)`` -> ``(p, ...)``."""
    return functools.reduce(jnp.add, [M[:, j] * v[j][None] for j in range(M.shape[1])])


def _mm(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for ``A: (p, q, ...)``, ``B: (q, r, ...)`` -> ``(p, r, ...)``."""
    terms = [A[:, k][:, None] * B[k][None] for k in range(A.shape[1])]
    return functools.reduce(jnp.add, terms)


def _t(M: jax.Array) -> jax.Array:
    return jnp.swapaxes(M, 0, 1)


def _where(condition: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """``jnp.where`` of a batch-shaped ``condition: (...)`` over ``a, b`` with
    leading axes of their own before the batch axes."""
    return jnp.where(
        condition.reshape((1,) * (a.ndim - condition.ndim) + condition.shape), a, b
    )


def _first_accepted(accepted: jax.Array, trials):
    """The trial of the first ``True`` in ``accepted: (S, ...)``, the last if none;
    ``trials``: a pytree of ``(S, ...)`` leaves (with their own axes between)."""

    def pick(a):
        chosen = a[-1]
        for s in reversed(range(a.shape[0] - 1)):
            chosen = _where(accepted[s], a[s], chosen)
        return chosen

    return jax.tree.map(pick, trials)


# ---------------------------------------------------------------------------------
# The box-constrained QP of the backward pass.


def _solve_free(H: jax.Array, b: jax.Array, free: jax.Array) -> jax.Array:
    """``y`` with ``H_ff y_f = b_f`` and ``y_c = 0``; ``H: (m, m, ...)`` symmetric
    positive definite, ``b: (m, ...)`` or ``(m, k, ...)``, ``free: (m, ...)`` bool.
    Unrolled Cholesky on the entries (the clamped rows and columns replaced by the
    identity's)."""
    m, column = H.shape[0], b.ndim == H.ndim
    rhs = jnp.where(free[:, None] if column else free, b, 0.0)
    if m == 1:
        return rhs / (H[0, 0][None, None] if column else H[0, 0][None])
    pair = lambda i, j: free[i] & free[j]  # noqa: E731
    rows = [
        [
            jnp.where(pair(i, j), H[i, j], jnp.asarray(float(i == j), H.dtype))
            for j in range(m)
        ]
        for i in range(m)
    ]
    L = cholesky_factor(rows)
    if not column:
        return jnp.stack(cholesky_solve(L, [rhs[i] for i in range(m)]))
    columns = [
        jnp.stack(cholesky_solve(L, [rhs[i, c] for i in range(m)]))
        for c in range(b.shape[1])
    ]
    return jnp.stack(columns, 1)


def _clamped(x, g, lower, upper):
    return ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))


def box_qp(
    H: jax.Array, q: jax.Array, lower: jax.Array, upper: jax.Array
) -> tuple[jax.Array, jax.Array]:
    r"""``argmin 0.5 x^T H x + q^T x`` subject to ``lower <= x <= upper``.

    For ``m = 1`` the solution is ``clip(-q/H, lower, upper)``. For more controls it
    is projected Newton (Bertsekas 1982, as mpc.pytorch's ``pnqp``): from the clipped
    unconstrained minimiser, :data:`QP_ITERATIONS` Newton steps on the free
    variables, each projected onto the box with an Armijo backtracking search.

    Args:
        H: ``(m, m, ...)`` symmetric positive definite.
        q: ``(m, ...)``. lower, upper: ``(m, ...)``. The batch axes ``...`` are
            last and broadcast (none for one QP).

    Returns:
        ``x: (m, ...)`` and ``free: (m, ...)`` bool, the variables not held at a
        bound by the gradient (the others get zero feedback in iLQR).
    """
    if H.shape[0] == 1:
        x = jnp.clip(-q / H[0], lower, upper)
    else:
        steps = jnp.asarray(0.1 ** np.arange(QP_BACKTRACKS), H.dtype)
        steps = steps.reshape((-1,) + (1,) * q.ndim)

        def objective(x):
            return functools.reduce(
                jnp.add,
                [x[i] * (0.5 * Hx_i + q[i]) for i, Hx_i in enumerate(_mv(H, x))],
            )

        def newton(x, _):
            g = _mv(H, x) + q
            dx = -_solve_free(H, g, ~_clamped(x, g, lower, upper))
            trials = jnp.clip(x[None] + steps * dx[None], lower[None], upper[None])
            decrease = objective(x)[None] - jax.vmap(objective)(trials)
            predicted = functools.reduce(
                jnp.add,
                [g[i][None] * (x[i][None] - trials[:, i]) for i in range(len(g))],
            )
            return _first_accepted(decrease >= QP_ARMIJO * predicted, trials), None

        x0 = jnp.clip(-_solve_free(H, q, jnp.ones(q.shape, bool)), lower, upper)
        x, _ = jax.lax.scan(newton, x0, length=QP_ITERATIONS)
    g = _mv(H, x) + q
    return x, ~_clamped(x, g, lower, upper)


# ---------------------------------------------------------------------------------
# iLQR on batch-last arrays.


def _trajectory_cost(C, z, u):
    """``sum_t 0.5 tau_t^T C tau_t`` for ``z: (T, nz, ...)``, ``u: (T, m, ...)``:
    ``(...)``.

    Summed by unrolled adds, not a reduce, which XLA:CPU keeps out of the loop fusion
    (see :mod:`jaxtransfer._linalg`).
    """
    tau = jnp.concatenate([z, u], 1)
    terms = tau * jax.vmap(_mv, (None, 0))(C, tau)
    per_stage = functools.reduce(jnp.add, [terms[:, i] for i in range(tau.shape[1])])
    return 0.5 * functools.reduce(jnp.add, [per_stage[t] for t in range(tau.shape[0])])


def _components(a: jax.Array) -> tuple:
    """``a: (p, ...)`` as ``p`` arrays ``(...)``."""
    return tuple(a[i] for i in range(a.shape[0]))


def _model_rollout(model, params, z0, u):
    """States ``(T, nz, ...)`` from ``z0`` under ``u: (T, m, ...)``; ``u[-1]`` moves
    nothing. The scan carries the state's components, which keeps XLA from fusing
    each component's step, trigonometry included, into one loop per output entry."""

    def body(zs, u_t):
        return model(params, zs, _components(u_t)), zs

    z_last, head = jax.lax.scan(body, _components(z0), u[:-1])
    return jnp.concatenate([jnp.stack(head, 1), jnp.stack(z_last)[None]], 0)


def _jacobian(model, params, z, u):
    """``[dz'/dz, dz'/du]: (nz, nz + m, ...)`` at ``z: (nz, ...)``, ``u: (m, ...)``, by
    one forward-mode derivative per input direction."""
    nz, m = z.shape[0], u.shape[0]
    basis = jnp.eye(nz + m, dtype=z.dtype).reshape(
        (nz + m, nz + m) + (1,) * (z.ndim - 1)
    )

    def column(e):
        tangents = (
            jnp.broadcast_to(e[:nz], z.shape),
            jnp.broadcast_to(e[nz:], u.shape),
        )
        step = lambda z, u: jnp.stack(model(params, _components(z), _components(u)))  # noqa: E731
        return jax.jvp(step, (z, u), tangents)[1]

    return _t(jax.vmap(column)(basis))


def _backward(C, F, z, u, limit):
    """Feedback ``K: (T, m, nz, ...)`` and steps ``k: (T, m, ...)`` of one Riccati pass.

    ``F: (T, nz, nz + m, ...)`` are the model Jacobians ``[dz'/dz, dz'/du]``, zero at
    the last stage. The cost is expanded about the plan (``q_t = C tau_t``), so ``k``
    is the change of ``u``, boxed to ``[-limit - u, limit - u]``.
    """
    nz, batch = z.shape[1], z.shape[2:]
    tau = jnp.concatenate([z, u], 1)
    C_batch = jnp.broadcast_to(C, C.shape[:2] + batch)

    def stage(carry, inputs):
        V, v = carry
        F_t, tau_t, u_t = inputs
        F_T = _t(F_t)
        VF = kept_sum(V[:, :, None] * F_t[None], (1,))
        Q_terms = jnp.concatenate([C_batch[:, None], F_T[:, :, None] * VF[None]], 1)
        Q = kept_sum(Q_terms, (1,))
        q_terms = jnp.concatenate([C * tau_t[None], F_T * v[None]], 1)
        q = kept_sum(q_terms, (1,))
        Q_xx, Q_xu, Q_ux, Q_uu = Q[:nz, :nz], Q[:nz, nz:], Q[nz:, :nz], Q[nz:, nz:]
        q_x, q_u = q[:nz], q[nz:]
        k, free = box_qp(Q_uu, q_u, -limit - u_t, limit - u_t)
        K = -_solve_free(Q_uu, Q_ux, free)
        K_T = _t(K)
        V = Q_xx + _mm(Q_xu, K) + _mm(K_T, Q_ux) + _mm(_mm(K_T, Q_uu), K)
        v = q_x + _mv(Q_xu, k) + _mv(K_T, q_u) + _mv(_mm(K_T, Q_uu), k)
        return (V, v), (K, k)

    init = (jnp.zeros((nz, nz) + batch, z.dtype), jnp.zeros((nz,) + batch, z.dtype))
    _, (K, k) = jax.lax.scan(stage, init, (F, tau, u), reverse=True)
    return K, k


def _forward(model, params, C, z0, z, u, K, k, alpha, limit):
    """Roll out ``u_t' = clip(u_t + alpha k_t + K_t (z_t' - z_t))`` from ``z0``, the
    state carried by components (as in :func:`_model_rollout`)."""

    def control(zs_new, z_t, u_t, K_t, k_t):
        dz = [z_i - z_t[i] for i, z_i in enumerate(zs_new)]
        products = jnp.stack([K_t[:, j] * d[None] for j, d in enumerate(dz)], 1)
        feedback = kept_sum(products, (1,))
        return jnp.clip(u_t + alpha * k_t + feedback, -limit, limit)

    def body(zs_new, inputs):
        u_new = control(zs_new, *inputs)
        return model(params, zs_new, _components(u_new)), (zs_new, u_new)

    steps = (z[:-1], u[:-1], K[:-1], k[:-1])
    z_last, (z_head, u_head) = jax.lax.scan(body, _components(z0), steps)
    u_last = control(z_last, z[-1], u[-1], K[-1], k[-1])
    z_new = jnp.concatenate([jnp.stack(z_head, 1), jnp.stack(z_last)[None]], 0)
    u_new = jnp.concatenate([u_head, u_last[None]], 0)
    return z_new, u_new, _trajectory_cost(C, z_new, u_new)


class _Iterate(NamedTuple):
    """The iLQR carry: the current plan, the best one so far, and the stopping state."""

    u: jax.Array
    z: jax.Array
    cost: jax.Array
    best_u: jax.Array
    best_z: jax.Array
    best_cost: jax.Array
    stale: jax.Array
    done: jax.Array


def _at_batch_shape(model, params, zs, us):
    """``model``'s components broadcast to the state's batch shape (a model may give
    a constant component, such as a zero drift entry)."""
    return tuple(jnp.broadcast_to(c, jnp.shape(zs[0])) for c in model(params, zs, us))


def _solve(model, config: ILQRConfig, params, C, z0, u0):
    """:func:`ilqr` on batch-last arrays, every leaf with the same number of trailing
    batch axes (size 1 where it is not batched)."""
    limit = config.action_limit
    steps = config.line_search_steps
    alphas = jnp.asarray(config.line_search_decay ** np.arange(steps), u0.dtype)
    leaves = jax.tree.leaves((params, C, z0, u0))
    depth = z0.ndim - 1
    batch = jnp.broadcast_shapes(*(jnp.shape(a)[jnp.ndim(a) - depth :] for a in leaves))
    z0 = jnp.broadcast_to(z0, z0.shape[:1] + batch)
    u0 = jnp.broadcast_to(u0, u0.shape[:2] + batch)
    model = functools.partial(_at_batch_shape, model)
    jacobians = jax.vmap(functools.partial(_jacobian, model), (None, 0, 0))
    trials = jax.vmap(_forward, in_axes=(None,) * 8 + (0, None))

    def iteration(it: _Iterate, index):
        F = jacobians(params, it.z[:-1], it.u[:-1])
        F = jnp.concatenate([F, jnp.zeros_like(F[:1])], 0)
        K, k = _backward(C, F, it.z, it.u, limit)
        tried = trials(model, params, C, z0, it.z, it.u, K, k, alphas, limit)
        z_try, u_try, cost_try = tried
        z, u, cost = _first_accepted(cost_try <= it.cost[None], tried)
        full_step = jnp.sqrt(jnp.sum((u_try[0] - it.u) ** 2, (0, 1)))
        improved = (index == 0) | (cost <= it.best_cost + BEST_COST_EPS)
        stale = jnp.where(improved & (index > 0), 0, it.stale + 1)
        keep = lambda new, old: _where(improved, new, old)  # noqa: E731
        updated = _Iterate(
            u=u,
            z=z,
            cost=cost,
            best_u=keep(u, it.best_u),
            best_z=keep(z, it.best_z),
            best_cost=keep(cost, it.best_cost),
            stale=stale,
            done=(full_step < CONVERGENCE_EPS) | (stale > NOT_IMPROVED_LIMIT),
        )
        frozen = jax.tree.map(lambda old, new: _where(it.done, old, new), it, updated)
        return frozen, None

    z = _model_rollout(model, params, z0, u0)
    cost = _trajectory_cost(C, z, u0)
    init = _Iterate(
        u=u0,
        z=z,
        cost=cost,
        best_u=u0,
        best_z=z,
        best_cost=jnp.full(batch, jnp.inf, u0.dtype),
        stale=jnp.zeros(batch, jnp.int32),
        done=jnp.zeros(batch, bool),
    )
    last, _ = jax.lax.scan(iteration, init, jnp.arange(config.iterations))
    return last.best_u, last.best_z, last.best_cost


def _batched(model, config: ILQRConfig, depth: int):
    """:func:`_solve` on leaves with ``depth`` trailing batch axes, as a
    ``custom_vmap`` whose rule moves a further ``vmap`` axis last (a size-1 axis on
    unbatched leaves) and calls the same at ``depth + 1``."""
    solve = jax.custom_batching.custom_vmap(functools.partial(_solve, model, config))

    @solve.def_vmap
    def rule(axis_size, in_batched, params, C, z0, u0):
        del axis_size
        args = (params, C, z0, u0)
        moved = jax.tree.map(
            lambda x, b: jnp.moveaxis(x, 0, -1) if b else jnp.asarray(x)[..., None],
            list(args),
            list(in_batched),
        )
        out = _batched(model, config, depth + 1)(*moved)
        return jax.tree.map(lambda y: jnp.moveaxis(y, -1, 0), out), (True,) * 3

    return solve


def ilqr(model, params, C: jax.Array, z0: jax.Array, u0: jax.Array, config: ILQRConfig):
    """Box-constrained iLQR for ``z' = model(params, z, u)``: the best ``(u, z, cost)``
    found.

    Written for one problem; under ``jax.vmap`` (a ``custom_vmap``) it lays every
    ``vmap`` axis last instead of batching the solver's tiny matrices, so that
    XLA's loops run over the whole batch, contiguous (``benchmarks/compile_profile.py``
    on the spacecraft's MPC). The model must therefore also work on batch-last
    arrays, elementwise in the trailing axes, and it takes and gives the state by
    components: ``model(params, zs, us) -> zs'``, with ``zs`` a tuple of ``nz``
    arrays ``(...)``, ``us`` of ``m``, and every leaf of ``params`` carrying the
    same trailing axes (size 1 where unbatched). No reverse-mode derivative (``custom_vmap`` has
    none).

    Args:
        model: the dynamics, differentiable; static.
        params: pytree of the model's parameters.
        C: ``(nz + m, nz + m)`` cost of ``tau = [z; u]``.
        z0: ``(nz,)`` initial state. u0: ``(T, m)`` initial plan, in the box; its
            length is the horizon.
        config: iterations, box and line search.

    Returns:
        ``u: (T, m)``, ``z: (T, nz)`` and the scalar cost of the best plan.
    """
    return _batched(model, config, 0)(params, C, z0, u0)

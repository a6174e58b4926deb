r"""Box-constrained iLQR model-predictive control over any env's discrete step.

The planner is control-limited DDP (Tassa, Mansard and Todorov 2014) with a
first-order model, as in mpc.pytorch (Amos et al. 2018), the solver the authors used.
From the current state it solves, over ``T`` stages,

.. math::  \min_{u_{0:T-1}} \sum_{t=0}^{T-1} \tfrac12 \tau_t^T C \tau_t, \quad
           \tau_t = [x_t; u_t], \quad x_{t+1} = \mathrm{step}(x_t, u_t)\ (t < T-1),
           \quad |u_t| \le u_{max}.

As in mpc.pytorch there is no terminal state: the cost counts ``x_0 .. x_{T-1}``, so
the last action only pays its own cost and is zero. From ``u = 0`` (no warm start),
each of a fixed number of iterations (i) linearises the model along the current plan
with ``jax.jacfwd``, (ii) runs a Riccati backward pass whose control step solves the
box-constrained QP (closed form for one control, projected Newton for more; clamped
controls get zero feedback), and (iii) rolls the new plan out through the model with
the step sizes ``decay^j``, keeping the first that does not raise the model cost (the
last if none). The best plan seen is returned; the iterations freeze once the full
step is below ``CONVERGENCE_EPS`` or more than ``NOT_IMPROVED_LIMIT`` in a row found
no better plan.

The model is ``(env, params, fault)``, so "MPC on the source model" and "on the target
model" are the same function with different faults. Its state is the env's whole
``EnvState``: with the lagged-trapezoid integrator ``x_{n+1} = x_n + dt/2 (f_{n-1} +
f_n)`` that is ``(x, f_prev)``, carried along the plan and differentiated through, so
the linearisation is that of the integrator itself. ``MPCConfig.f_prev`` says where the
plan's ``f_prev`` comes from: ``"plant"``, the executing env's current ``f_prev`` (exact
when the model is the plant), or ``"zero"``, as after a reset. (The authors' model env
instead kept the derivative of whatever it evaluated last, finite-difference probes
included.)

Execution modes: ``"plan"`` (the authors') executes all ``T`` planned actions open-loop
and then re-plans; the episode is checked for its end only after a plan, so it runs
to the next multiple of ``T`` steps (temperature: 2005 at ``T = 5``), and a
termination counts only when it holds at a plan's last step. ``"first"`` is the
receding horizon: re-plan every step and apply the first action. A
:class:`~jaxtransfer.transform.Transform` gives the transformed policy ``u = S x + M
u_mpc`` with the executing state ``x`` of each step.
"""

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import _checks
from jaxtransfer._linalg import matmul, matvec
from jaxtransfer.env import Env, EnvState, reset, step
from jaxtransfer.rollout import Trajectory
from jaxtransfer.systems.base import Fault, Params
from jaxtransfer.transform import Transform, apply

HORIZONS = {"temperature": 5, "spring_mass": 5, "pendulum": 5, "cartpole": 10}
"""Horizon per system: the values that reproduce the paper's Table I(b) (its text
says 5 throughout; the authors' cartpole run used 10)."""
MODES = ("plan", "first")
F_PREV_SOURCES = ("plant", "zero")
CONTROL_WEIGHT = 1e-3
"""Default control weight of the MPC cost (the authors' ``ctrl_penalty``)."""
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
class MPCConfig:
    """Static settings of the planner and of how its plans are executed.

    Attributes:
        horizon: ``T``, stages per plan.
        mode: ``"plan"``: execute every planned action, then re-plan (the authors');
            ``"first"``: re-plan every step and apply the first action.
        clip: clip every applied action (transformed ones included) to
            ``[-action_limit, action_limit]``. Planned actions are always in the box.
        iterations: iLQR iterations per plan.
        action_limit: the box ``|u| <= action_limit`` of the planner.
        line_search_steps: the forward pass tries the step sizes
            ``line_search_decay^j`` for ``j < line_search_steps``.
        line_search_decay: their ratio.
        f_prev: where a plan's integrator state ``f_prev`` comes from: ``"plant"``
            (the executing env's) or ``"zero"``. Ignored by integrators without one.
    """

    horizon: int
    mode: str = "plan"
    clip: bool = False
    iterations: int = 10
    action_limit: float = 1.0
    line_search_steps: int = 10
    line_search_decay: float = 0.2
    f_prev: str = "plant"

    def __post_init__(self):
        for name in ("horizon", "iterations", "line_search_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.f_prev not in F_PREV_SOURCES:
            raise ValueError(
                f"f_prev must be one of {F_PREV_SOURCES}, got {self.f_prev!r}"
            )
        if not self.action_limit > 0:
            raise ValueError(f"action_limit must be > 0, got {self.action_limit!r}")
        if not 0 < self.line_search_decay < 1:
            raise ValueError(
                f"line_search_decay must be in (0, 1), got {self.line_search_decay!r}"
            )


def default_horizon(env: Env) -> int:
    """The horizon of ``env``'s system in :data:`HORIZONS` (5, or 10 for cartpole)."""
    if env.name not in HORIZONS:
        raise ValueError(f"no default horizon for system {env.name!r}; pass horizon=")
    return HORIZONS[env.name]


def mpc_config(env: Env, **overrides) -> MPCConfig:
    """The preset's :class:`MPCConfig` for ``env``, with ``overrides`` applied.

    ``paper``: ``mode="plan"``, ``clip=False`` (the authors never clipped the
    transformed action); ``clean``: ``mode="first"``, ``clip=True``. Both use
    :func:`default_horizon` and ``env.action_limit``.

    Raises:
        ValueError: for an unknown or invalid override.
    """
    fields = {field.name for field in dataclasses.fields(MPCConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown MPCConfig fields {unknown}; choose from {sorted(fields)}"
        )
    paper = env.preset == "paper"
    defaults = {
        "mode": "plan" if paper else "first",
        "clip": not paper,
        "action_limit": float(env.action_limit),
    }
    if "horizon" not in overrides:
        defaults["horizon"] = default_horizon(env)
    return MPCConfig(**{**defaults, **overrides})


def cost_matrix(env: Env, control_weight: float = CONTROL_WEIGHT) -> jax.Array:
    """``C = diag(diag(Q), control_weight I_m)``: ``(n + m, n + m)`` float32."""
    diag = np.concatenate(
        [np.diag(np.asarray(env.Q)), np.full(env.system.action_dim, control_weight)]
    )
    return jnp.asarray(np.diag(diag), jnp.float32)


class Plan(NamedTuple):
    """A planned action sequence.

    Attributes:
        u: ``(T, m)`` actions, in the box.
        x: ``(T, n)`` the model's states ``x_0 .. x_{T-1}`` under them.
        cost: scalar model cost ``sum_t 0.5 tau_t^T C tau_t``.
    """

    u: jax.Array
    x: jax.Array
    cost: jax.Array


# ---------------------------------------------------------------------------------
# The box-constrained QP of the backward pass.


def _solve_free(H: jax.Array, b: jax.Array, free: jax.Array) -> jax.Array:
    """``y`` with ``H_ff y_f = b_f`` and ``y_c = 0``; ``H: (m, m)``, ``b: (m,)`` or
    ``(m, k)``, ``free: (m,)`` bool."""
    free_b = free if b.ndim == 1 else free[:, None]
    b = jnp.where(free_b, b, 0.0)
    if H.shape[-1] == 1:
        return b / H[0, 0]
    H_free = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(
        (~free).astype(H.dtype)
    )
    return jnp.linalg.solve(H_free, b)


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
        H: ``(m, m)`` symmetric positive definite.
        q: ``(m,)``. lower, upper: ``(m,)``.

    Returns:
        ``x: (m,)`` and ``free: (m,)`` bool, the variables not held at a bound by the
        gradient (the others get zero feedback in iLQR).
    """
    if H.shape[-1] == 1:
        x = jnp.clip(-q / H[0, 0], lower, upper)
    else:
        steps = jnp.asarray(0.1 ** np.arange(QP_BACKTRACKS), H.dtype)[:, None]

        def objective(x):
            return 0.5 * jnp.sum(x * matvec(H, x)) + jnp.sum(q * x)

        def newton(x, _):
            g = matvec(H, x) + q
            dx = -_solve_free(H, g, ~_clamped(x, g, lower, upper))
            trials = jnp.clip(x[None] + steps * dx[None], lower[None], upper[None])
            decrease = objective(x) - jax.vmap(objective)(trials)
            predicted = jnp.sum(g[None] * (x[None] - trials), -1)
            accepted = decrease >= QP_ARMIJO * predicted
            index = jnp.where(accepted.any(), jnp.argmax(accepted), QP_BACKTRACKS - 1)
            return trials[index], None

        x0 = jnp.clip(-jnp.linalg.solve(H, q), lower, upper)
        x, _ = jax.lax.scan(newton, x0, length=QP_ITERATIONS)
    g = matvec(H, x) + q
    return x, ~_clamped(x, g, lower, upper)


# ---------------------------------------------------------------------------------
# iLQR on a generic model z' = model(z, u).


def _trajectory_cost(C, z, u):
    """``sum_t 0.5 tau_t^T C tau_t`` for ``z: (T, nz)``, ``u: (T, m)``.

    Summed by unrolled adds, not a reduce, which XLA:CPU keeps out of the loop fusion
    (see :mod:`jaxtransfer._linalg`).
    """
    tau = jnp.concatenate([z, u], -1)
    terms = tau * matvec(jnp.broadcast_to(C, tau.shape[:1] + C.shape), tau)
    per_stage = functools.reduce(jnp.add, [terms[:, i] for i in range(tau.shape[1])])
    return 0.5 * functools.reduce(jnp.add, [per_stage[t] for t in range(tau.shape[0])])


def _rollout(model, z0, u):
    """States ``(T, nz)`` from ``z0`` under ``u: (T, m)``; ``u[-1]`` moves nothing."""

    def body(z, u_t):
        return model(z, u_t), z

    z_last, head = jax.lax.scan(body, z0, u[:-1])
    return jnp.concatenate([head, z_last[None]], 0)


def _backward(C, F, z, u, limit):
    """Feedback ``K: (T, m, nz)`` and steps ``k: (T, m)`` of one Riccati pass.

    ``F: (T, nz, nz + m)`` are the model Jacobians ``[dz'/dz, dz'/du]``, zero at the
    last stage. The cost is expanded about the plan (``q_t = C tau_t``), so ``k`` is
    the change of ``u``, boxed to ``[-limit - u, limit - u]``.
    """
    nz = z.shape[-1]
    tau = jnp.concatenate([z, u], -1)

    def stage(carry, inputs):
        V, v = carry
        F_t, tau_t, u_t = inputs
        F_T = F_t.T
        Q = C + matmul(matmul(F_T, V), F_t)
        q = matvec(C, tau_t) + matvec(F_T, v)
        Q_xx, Q_xu, Q_ux, Q_uu = Q[:nz, :nz], Q[:nz, nz:], Q[nz:, :nz], Q[nz:, nz:]
        q_x, q_u = q[:nz], q[nz:]
        k, free = box_qp(Q_uu, q_u, -limit - u_t, limit - u_t)
        K = -_solve_free(Q_uu, Q_ux, free)
        K_T = K.T
        V = Q_xx + matmul(Q_xu, K) + matmul(K_T, Q_ux) + matmul(matmul(K_T, Q_uu), K)
        v = q_x + matvec(Q_xu, k) + matvec(K_T, q_u) + matvec(matmul(K_T, Q_uu), k)
        return (V, v), (K, k)

    init = (jnp.zeros((nz, nz), z.dtype), jnp.zeros((nz,), z.dtype))
    _, (K, k) = jax.lax.scan(stage, init, (F, tau, u), reverse=True)
    return K, k


def _forward(model, C, z0, z, u, K, k, alpha, limit):
    """Roll out ``u_t' = clip(u_t + alpha k_t + K_t (z_t' - z_t))`` from ``z0``."""

    def control(z_new, z_t, u_t, K_t, k_t):
        return jnp.clip(u_t + alpha * k_t + matvec(K_t, z_new - z_t), -limit, limit)

    def body(z_new, inputs):
        u_new = control(z_new, *inputs)
        return model(z_new, u_new), (z_new, u_new)

    z_last, (z_head, u_head) = jax.lax.scan(body, z0, (z[:-1], u[:-1], K[:-1], k[:-1]))
    u_last = control(z_last, z[-1], u[-1], K[-1], k[-1])
    z_new = jnp.concatenate([z_head, z_last[None]], 0)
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


def ilqr(model, C: jax.Array, z0: jax.Array, u0: jax.Array, config: MPCConfig):
    """Box-constrained iLQR for ``z' = model(z, u)``: the best ``(u, z, cost)`` found.

    Args:
        model: ``(z: (nz,), u: (m,)) -> (nz,)``, differentiable.
        C: ``(nz + m, nz + m)`` cost of ``tau = [z; u]``.
        z0: ``(nz,)`` initial state. u0: ``(T, m)`` initial plan, in the box.
        config: iterations, box and line search.

    Returns:
        ``u: (T, m)``, ``z: (T, nz)`` and the scalar cost of the best plan.
    """
    limit = config.action_limit
    steps = config.line_search_steps
    alphas = jnp.asarray(config.line_search_decay ** np.arange(steps), u0.dtype)
    jacobians = jax.vmap(jax.jacfwd(model, argnums=(0, 1)))
    trials = jax.vmap(_forward, in_axes=(None,) * 7 + (0, None))

    def iteration(it: _Iterate, index):
        F_z, F_u = jacobians(it.z[:-1], it.u[:-1])
        F = jnp.concatenate([F_z, F_u], -1)
        F = jnp.concatenate([F, jnp.zeros_like(F[:1])], 0)
        K, k = _backward(C, F, it.z, it.u, limit)
        z_try, u_try, cost_try = trials(model, C, z0, it.z, it.u, K, k, alphas, limit)
        accepted = cost_try <= it.cost
        pick = jnp.where(accepted.any(), jnp.argmax(accepted), steps - 1)
        u, z, cost = u_try[pick], z_try[pick], cost_try[pick]
        full_step = jnp.sqrt(jnp.sum((u_try[0] - it.u) ** 2))
        improved = (index == 0) | (cost <= it.best_cost + BEST_COST_EPS)
        stale = jnp.where(improved & (index > 0), 0, it.stale + 1)
        updated = _Iterate(
            u=u,
            z=z,
            cost=cost,
            best_u=jnp.where(improved, u, it.best_u),
            best_z=jnp.where(improved, z, it.best_z),
            best_cost=jnp.where(improved, cost, it.best_cost),
            stale=stale,
            done=(full_step < CONVERGENCE_EPS) | (stale > NOT_IMPROVED_LIMIT),
        )
        frozen = jax.tree.map(
            lambda old, new: jnp.where(it.done, old, new), it, updated
        )
        return frozen, None

    z = _rollout(model, z0, u0)
    cost = _trajectory_cost(C, z, u0)
    init = _Iterate(
        u=u0,
        z=z,
        cost=cost,
        best_u=u0,
        best_z=z,
        best_cost=jnp.asarray(jnp.inf, u0.dtype),
        stale=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), bool),
    )
    last, _ = jax.lax.scan(iteration, init, jnp.arange(config.iterations))
    return last.best_u, last.best_z, last.best_cost


# ---------------------------------------------------------------------------------
# The env as a planning model.


def _carries_f_prev(env: Env) -> bool:
    return env.integrator == "lagged_trapezoid"


def _pack(env: Env, state: EnvState) -> jax.Array:
    if _carries_f_prev(env):
        return jnp.concatenate([state.x, state.f_prev])
    return state.x


def _unpack(env: Env, z: jax.Array) -> EnvState:
    n = env.system.state_dim
    if _carries_f_prev(env):
        return EnvState(x=z[:n], f_prev=z[n:])
    return EnvState(x=z, f_prev=jnp.zeros_like(z))


def _model_cost(env: Env, C: jax.Array) -> jax.Array:
    """``C`` on ``[x; u]`` embedded in the model's ``[z; u]`` (zero on ``f_prev``)."""
    n, m = env.system.state_dim, env.system.action_dim
    if not _carries_f_prev(env):
        return C
    index = np.concatenate([np.arange(n), 2 * n + np.arange(m)])
    size = 2 * n + m
    return jnp.zeros((size, size), C.dtype).at[index[:, None], index[None, :]].set(C)


def plan(
    env: Env,
    params: Params,
    fault: Fault,
    state: EnvState,
    C: jax.Array,
    config: MPCConfig,
    u_init: jax.Array | None = None,
) -> Plan:
    """Plan ``T`` actions from ``state`` on the model ``(env, params, fault)``.

    Pure; ``jit`` and ``vmap`` it (``env`` and ``config`` are static). The model's
    ``f_prev`` is ``state.f_prev`` (pass zeros for ``config.f_prev="zero"``).

    Args:
        env: the model's env (integrator, angle wrap); static.
        params: the model's physical parameters.
        fault: the model's fault (the identity for the source model).
        state: ``EnvState`` with ``x: (n,)``, ``f_prev: (n,)``.
        C: ``(n + m, n + m)`` cost, e.g. :func:`cost_matrix`.
        config: static settings.
        u_init: ``(T, m)`` initial plan; zeros (no warm start) by default.

    Returns:
        The best :class:`Plan` found.
    """
    m = env.system.action_dim
    if u_init is None:
        u_init = jnp.zeros((config.horizon, m), state.x.dtype)
    limit = config.action_limit
    u_init = jnp.clip(u_init, -limit, limit)

    def model(z, u):
        next_state, _, _ = step(env, params, fault, _unpack(env, z), u)
        return _pack(env, next_state)

    u, z, cost = ilqr(model, _model_cost(env, C), _pack(env, state), u_init, config)
    return Plan(u=u, x=z[:, : env.system.state_dim], cost=cost)


# ---------------------------------------------------------------------------------
# Episodes.


def _planner_state(config: MPCConfig, state: EnvState) -> EnvState:
    if config.f_prev == "zero":
        return EnvState(x=state.x, f_prev=jnp.zeros_like(state.f_prev))
    return state


def _applied(config: MPCConfig, transform, x, u_mpc):
    u = u_mpc if transform is None else apply(transform, x, u_mpc)
    if config.clip:
        u = jnp.clip(u, -config.action_limit, config.action_limit)
    return u


def _episode(env, config, params, model_fault, true_fault, x0, transform, C):
    """:func:`mpc_episode` without the checks."""

    def replan(state):
        return plan(
            env, params, model_fault, _planner_state(config, state), C, config
        ).u

    def act(state, u_mpc):
        u = _applied(config, transform, state.x, u_mpc)
        next_state, reward, terminated = step(env, params, true_fault, state, u)
        return next_state, (state.x, u, next_state.x, reward, terminated)

    def freeze(done, old, new):
        return jax.tree.map(lambda a, b: jnp.where(done, a, b), old, new)

    init = (reset(env, x0), jnp.zeros((), bool))
    if config.mode == "first":

        def one_step(carry, _):
            state, done = carry
            next_state, (x, u, x_next, reward, terminated) = act(
                state, replan(state)[0]
            )
            next_state = freeze(done, state, next_state)
            out = (x, u, next_state.x, jnp.where(done, 0.0, reward), ~done)
            return (next_state, done | terminated), out

        _, (x, u, x_next, reward, valid) = jax.lax.scan(
            one_step, init, length=env.episode_length
        )
        return Trajectory(x=x, u=u, x_next=x_next, reward=reward, valid=valid)

    T = config.horizon

    def one_plan(carry, index):
        state, done = carry
        end, (x, u, x_next, reward, terminated) = jax.lax.scan(
            act, state, replan(state)
        )
        end = freeze(done, state, end)
        stay = jnp.broadcast_to(state.x, x.shape)
        x, x_next = jnp.where(done, stay, x), jnp.where(done, stay, x_next)
        # The authors' loop reads `done` once, after the plan's last action.
        finished = done | terminated[-1] | ((index + 1) * T >= env.episode_length)
        valid = jnp.broadcast_to(~done, (T,))
        return (end, finished), (x, u, x_next, jnp.where(valid, reward, 0.0), valid)

    plans = math.ceil(env.episode_length / T)
    _, out = jax.lax.scan(one_plan, init, jnp.arange(plans))
    x, u, x_next, reward, valid = (a.reshape((plans * T,) + a.shape[2:]) for a in out)
    return Trajectory(x=x, u=u, x_next=x_next, reward=reward, valid=valid)


def _returns(env, config, params, model_fault, true_fault, x0s, transform, C):
    def episode_return(x0):
        traj = _episode(env, config, params, model_fault, true_fault, x0, transform, C)
        return traj.reward.sum()

    return jax.vmap(episode_return)(x0s)


_episode_jit = jax.jit(_episode, static_argnums=(0, 1))
_returns_jit = jax.jit(_returns, static_argnums=(0, 1))


def _validated(env, model_fault, true_fault, x0, x0_ndim, transform, config, params, C):
    if not isinstance(env, Env):
        raise ValueError(f"env must be a jaxtransfer Env, got {type(env).__name__}")
    n, m = env.system.state_dim, env.system.action_dim
    config = mpc_config(env) if config is None else config
    if not isinstance(config, MPCConfig):
        raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
    faults = []
    for name, fault in (("model_fault", model_fault), ("true_fault", true_fault)):
        if not isinstance(fault, Fault):
            raise ValueError(f"{name} must be a Fault, got {type(fault).__name__}")
        for part in ("F_A", "F_B"):
            value = _checks.array(f"{name}.{part}", getattr(fault, part), ndim=2)
            _checks.trailing_shape(f"{name}.{part}", value, (n, n))
        faults.append(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), fault))
    x0 = _checks.array("x0s" if x0_ndim == 2 else "x0", x0, ndim=x0_ndim)
    _checks.trailing_shape("x0s" if x0_ndim == 2 else "x0", x0, (n,))
    if transform is not None:
        if not isinstance(transform, Transform):
            raise ValueError(
                f"transform must be a Transform, got {type(transform).__name__}"
            )
        _checks.trailing_shape(
            "transform.S", _checks.array("transform.S", transform.S), (m, n)
        )
        _checks.trailing_shape(
            "transform.M", _checks.array("transform.M", transform.M), (m, m)
        )
        transform = Transform(
            S=jnp.asarray(transform.S, jnp.float32),
            M=jnp.asarray(transform.M, jnp.float32),
        )
    C = cost_matrix(env) if C is None else _checks.array("C", C, ndim=2)
    _checks.trailing_shape("C", C, (n + m, n + m))
    params = env.system.nominal_params if params is None else params
    x0, C = jnp.asarray(x0, jnp.float32), jnp.asarray(C, jnp.float32)
    return config, *faults, x0, transform, C, params


def mpc_episode(
    env: Env,
    model_fault: Fault,
    true_fault: Fault,
    x0: jax.Array,
    transform: Transform | None = None,
    *,
    config: MPCConfig | None = None,
    params: Params | None = None,
    C: jax.Array | None = None,
) -> Trajectory:
    """One MPC episode: plan on ``(env, params, model_fault)``, act on ``true_fault``.

    Jitted (``env`` and ``config`` static) and ``vmap``-able over faults, states and
    transforms. In ``"plan"`` mode the trajectory has ``ceil(L / T) T`` steps
    (``L = env.episode_length``), in ``"first"`` mode ``L``; steps after the end are
    frozen and masked as in :func:`jaxtransfer.rollout.rollout`.

    Args:
        env: the env; the model uses the same integrator and physics.
        model_fault: the planner's fault (``no_fault(n)`` for the source model).
        true_fault: the executing system's fault.
        x0: ``(n,)`` initial state.
        transform: optional ``Transform(S: (m, n), M: (m, m))``: apply ``S x + M u``.
        config: :class:`MPCConfig`; :func:`mpc_config` of ``env`` by default.
        params: physical parameters of both; the nominal ones by default.
        C: ``(n + m, n + m)`` cost; :func:`cost_matrix` of ``env`` by default.

    Returns:
        :class:`~jaxtransfer.rollout.Trajectory` of the executed steps.

    Raises:
        ValueError: for a wrong type or shape, or NaN/inf in a concrete input.
    """
    config, model_fault, true_fault, x0, transform, C, params = _validated(
        env, model_fault, true_fault, x0, 1, transform, config, params, C
    )
    return _episode_jit(env, config, params, model_fault, true_fault, x0, transform, C)


def mpc_returns(
    env: Env,
    model_fault: Fault,
    true_fault: Fault,
    x0s: jax.Array,
    transform: Transform | None = None,
    *,
    config: MPCConfig | None = None,
    params: Params | None = None,
    C: jax.Array | None = None,
) -> jax.Array:
    """Undiscounted returns ``(N,)`` of :func:`mpc_episode` from each ``x0s: (N, n)``.

    Jitted and ``vmap``-able like :func:`mpc_episode`, whose arguments it takes with
    ``x0s: (N, n)`` for ``x0``; the episodes from ``x0s`` run as one ``vmap``.

    Examples:
        >>> from jaxtransfer.systems import make
        >>> env = make("temperature")  # paper preset: whole plans of 5 actions
        >>> fault = env.system.paper_fault
        >>> returns = mpc_returns(env, fault, fault, [[0.5]], config=mpc_config(env))
        >>> returns.shape, bool(-20.0 < returns[0] < -1.0)  # x: 0.5 -> 0 in ~1.2 s
        ((1,), True)
    """
    config, model_fault, true_fault, x0s, transform, C, params = _validated(
        env, model_fault, true_fault, x0s, 2, transform, config, params, C
    )
    return _returns_jit(env, config, params, model_fault, true_fault, x0s, transform, C)

r"""Model-predictive control as a policy: box-constrained iLQR on the env's own step.

From each state it plans, with :func:`~jaxtransfer.control.ilqr.ilqr`, ``T`` actions
minimising

.. math::  \sum_{t=0}^{T-1} \tfrac12 [x_t; u_t]^T C [x_t; u_t], \quad
           C = \mathrm{diag}(\mathrm{diag}(Q), w I_m), \quad |u_t| \le u_{max}

on the model ``(env, params, fault)``, so "MPC on the source model" and "on the target
model" are one policy with different policy params (:class:`MPCModel`). The model's
state is the env's whole ``EnvState``: with the lagged-trapezoid integrator ``x_{n+1}
= x_n + dt/2 (f_{n-1} + f_n)`` that is ``(x, f_prev)``, carried along the plan and
differentiated through, so the linearisation is that of the integrator itself.
``MPCConfig.f_prev`` says where the plan's ``f_prev`` comes from: ``"plant"``, the
executing env's current ``f_prev`` (exact when the model is the plant), or
``"zero"``, as after a reset.

``MPCConfig.jacobians`` picks the planner. ``"exact"`` (the default) is the above:
:func:`~jaxtransfer.control.ilqr.ilqr` with forward-mode (``jax.jvp``) Jacobians of
the model ``(x, f_prev) -> (x', f)``. ``"authors"`` is the planner behind the paper's Table
I(b), :mod:`jaxtransfer.control.authors_planner`: mpc.pytorch's finite-difference
iLQR on a model env that kept the derivative of whatever it evaluated last,
finite-difference probes included, in a hidden ``dxdt``; that stored derivative is
carried in the policy's carry from plan to plan (zero at the episode's start), and
``f_prev`` is ignored.

Execution modes (:func:`make_mpc_policy`): ``"plan"`` (the authors') executes all
``T`` planned actions open-loop, then re-plans: the policy's carry holds the plan and
the position in it, and its ``period`` is ``T``, so the episode is checked for its end
only after a plan and runs to the next multiple of ``T`` steps (temperature: 2005 at
``T = 5``). ``"first"`` is the receding horizon: re-plan every step and apply the first
action. :func:`~jaxtransfer.transform.make_transformed_policy` wraps it like any
policy (``u = S x + M u_mpc``, with the executing state ``x`` of each step), and
:func:`~jaxtransfer.rollout.rollout` runs it with ``clip=config.clip``.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxtransfer import _checks
from jaxtransfer.control import authors_planner
from jaxtransfer.control.authors_planner import AuthorsPlan
from jaxtransfer.control.ilqr import ILQRConfig, ilqr
from jaxtransfer.env import Env, EnvState, step, step_components
from jaxtransfer.faults import Fault
from jaxtransfer.rollout import StatefulPolicy, Trajectory, episode_returns, rollout
from jaxtransfer.systems.base import Params
from jaxtransfer.tasks import MPC_MODES

F_PREV_SOURCES = ("plant", "zero")
JACOBIANS = ("exact", "authors")
CONTROL_WEIGHT = 1e-3
"""Default control weight ``w`` of the MPC cost (the authors' ``ctrl_penalty``)."""


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Static settings of the planner and of how its plans are executed.

    Attributes:
        horizon: ``T``, stages per plan.
        mode: ``"plan"``: execute every planned action, then re-plan (the authors');
            ``"first"``: re-plan every step and apply the first action.
        clip: clip every applied action (transformed ones included) to the env's
            action limit. Planned actions are always in the solver's box.
        f_prev: where a plan's integrator state ``f_prev`` comes from: ``"plant"``
            (the executing env's) or ``"zero"``. Ignored by integrators without one
            and by the authors' planner, which carries its own.
        jacobians: ``"exact"``: the model's Jacobians by forward-mode ``jax.jvp``;
            ``"authors"``: the authors' planner
            (:mod:`~jaxtransfer.control.authors_planner`), mpc.pytorch's finite
            differences with the model's stored derivative overwritten by every call.
        solver: the iLQR settings (iterations, box, line search).
    """

    horizon: int
    mode: str = "plan"
    clip: bool = False
    f_prev: str = "plant"
    jacobians: str = "exact"
    solver: ILQRConfig = ILQRConfig()

    def __post_init__(self):
        if (
            not isinstance(self.horizon, int)
            or isinstance(self.horizon, bool)
            or self.horizon < 1
        ):
            raise ValueError(f"horizon must be an integer >= 1, got {self.horizon!r}")
        if self.mode not in MPC_MODES:
            raise ValueError(f"mode must be one of {MPC_MODES}, got {self.mode!r}")
        if self.f_prev not in F_PREV_SOURCES:
            raise ValueError(
                f"f_prev must be one of {F_PREV_SOURCES}, got {self.f_prev!r}"
            )
        if self.jacobians not in JACOBIANS:
            raise ValueError(
                f"jacobians must be one of {JACOBIANS}, got {self.jacobians!r}"
            )
        if not isinstance(self.solver, ILQRConfig):
            raise ValueError(
                f"solver must be an ILQRConfig, got {type(self.solver).__name__}"
            )


def mpc_config(env: Env, **overrides) -> MPCConfig:
    """The :class:`MPCConfig` of ``env``'s settings and preset, with ``overrides``.

    The horizon is the system's ``settings.mpc_horizon``, the mode and clip rule the
    preset's ``mpc_mode`` and ``mpc_clip``, the solver's box ``env.action_limit``.

    Raises:
        ValueError: for an unknown or invalid override.
    """
    fields = {field.name for field in dataclasses.fields(MPCConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(
            f"unknown MPCConfig fields {unknown}; choose from {sorted(fields)}"
        )
    defaults = {
        "horizon": env.settings.mpc_horizon,
        "mode": env.preset.mpc_mode,
        "clip": env.preset.mpc_clip,
        "solver": ILQRConfig(action_limit=float(env.action_limit)),
    }
    return MPCConfig(**{**defaults, **overrides})


def cost_matrix(env: Env, control_weight: float = CONTROL_WEIGHT) -> jax.Array:
    """``C = diag(diag(Q), control_weight I_m)``: ``(n + m, n + m)`` float32."""
    diag = np.concatenate(
        [np.diag(np.asarray(env.Q)), np.full(env.system.action_dim, control_weight)]
    )
    return jnp.asarray(np.diag(diag), jnp.float32)


@struct.dataclass
class MPCModel:
    """The planner's model: MPC's policy params.

    Attributes:
        fault: the model's fault (the identity for the source model).
        params: the model's physical parameters.
        C: ``(n + m, n + m)`` cost, e.g. :func:`cost_matrix`.
    """

    fault: Fault
    params: Params
    C: jax.Array


def mpc_model(
    env: Env, fault: Fault, params: Params | None = None, C: jax.Array | None = None
) -> MPCModel:
    """:class:`MPCModel` with the nominal parameters and :func:`cost_matrix` by default."""
    return MPCModel(
        fault=fault,
        params=env.system.nominal_params if params is None else params,
        C=cost_matrix(env) if C is None else C,
    )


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


def _carries_f_prev(env: Env) -> bool:
    return env.integrator == "lagged_trapezoid"


def _pack(env: Env, state: EnvState) -> jax.Array:
    if _carries_f_prev(env):
        return jnp.concatenate([state.x, state.f_prev])
    return state.x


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
    model: MPCModel,
    state: EnvState,
    config: MPCConfig,
    u_init: jax.Array | None = None,
) -> Plan:
    """Plan ``T`` actions from ``state`` on ``model``.

    Pure; ``jit`` and ``vmap`` it (``env`` and ``config`` are static; under ``vmap``
    the solver lays the batch last, see :func:`~jaxtransfer.control.ilqr.ilqr`). The
    model's ``f_prev`` is ``state.f_prev`` (pass zeros for ``config.f_prev="zero"``).

    Args:
        env: the model's env (integrator, angle wrap); static.
        model: the planner's :class:`MPCModel`.
        state: ``EnvState`` with ``x: (n,)``, ``f_prev: (n,)``.
        config: static settings.
        u_init: ``(T, m)`` initial plan; zeros (no warm start) by default.

    Returns:
        The best :class:`Plan` found.
    """
    m = env.system.action_dim
    if u_init is None:
        u_init = jnp.zeros((config.horizon, m), state.x.dtype)
    limit = config.solver.action_limit
    u_init = jnp.clip(u_init, -limit, limit)

    z0 = _pack(env, state)
    C = _model_cost(env, model.C)
    dynamics = functools.partial(_dynamics, env)
    u, z, cost = ilqr(
        dynamics, (model.params, model.fault), C, z0, u_init, config.solver
    )
    return Plan(u=u, x=z[:, : env.system.state_dim], cost=cost)


def _dynamics(env: Env, model_params, zs: tuple, us: tuple) -> tuple:
    """The model ``z' = (x', f)`` by components, as the iLQR takes it
    (:func:`~jaxtransfer.env.step_components`; each component and each leaf of the
    params with the same trailing batch axes)."""
    params, fault = model_params
    n = env.system.state_dim
    entries = lambda F: tuple(tuple(F[i, j] for j in range(n)) for i in range(n))  # noqa: E731
    fs = zs[n:] if _carries_f_prev(env) else None
    xs, fs, _, _ = step_components(
        env, params, entries(fault.F_A), entries(fault.F_B), zs[:n], fs, us
    )
    return xs + (fs if fs is not None else ())


def make_mpc_policy(env: Env, config: MPCConfig) -> StatefulPolicy:
    """MPC as a :class:`~jaxtransfer.rollout.StatefulPolicy` with params :class:`MPCModel`.

    ``"first"`` mode re-plans every step (empty carry, period 1). ``"plan"`` mode
    keeps ``(plan u: (T, m), position)`` and re-plans when the position returns to 0
    (period ``T``); the position never depends on batched values, so under ``vmap``
    the re-planning stays a ``lax.cond`` branch. With ``jacobians="authors"`` the
    carry also holds the planner's stored derivative ``d: (n,)`` (``"first"``: the
    carry is ``d``), which each plan reads and leaves for the next.
    """

    if config.jacobians == "authors":
        return _make_authors_policy(env, config)

    def replan(model: MPCModel, state: EnvState) -> jax.Array:
        if config.f_prev == "zero":
            state = EnvState(x=state.x, f_prev=jnp.zeros_like(state.f_prev))
        return plan(env, model, state, config).u

    if config.mode == "first":
        return StatefulPolicy(
            init=lambda model, state: (),
            act=lambda model, carry, state: (replan(model, state)[0], carry),
        )
    T, m = config.horizon, env.system.action_dim

    def init(model: MPCModel, state: EnvState):
        return jnp.zeros((T, m), state.x.dtype), jnp.zeros((), jnp.int32)

    def act(model: MPCModel, carry, state: EnvState):
        planned, position = carry
        planned = jax.lax.cond(
            position == 0, lambda: replan(model, state), lambda: planned
        )
        return planned[position], (planned, (position + 1) % T)

    return StatefulPolicy(init=init, act=act, period=T)


def authors_plan(
    env: Env,
    model: MPCModel,
    x: jax.Array,
    d: jax.Array,
    config: MPCConfig,
    u_init: jax.Array | None = None,
) -> AuthorsPlan:
    """Plan ``T`` actions from ``x: (n,)`` with the authors' planner.

    :func:`jaxtransfer.control.authors_planner.plan` on the model env ``(env, model)``
    whose stored derivative is ``d: (n,)``: each model call is ``step`` from
    ``EnvState(x, f_prev=d)`` and leaves ``d = f(x, u)`` for the next (with an
    integrator without a stored derivative, ``d`` stays as it is). The state is
    ``x`` alone; the cost is ``model.C``.

    Returns:
        :class:`~jaxtransfer.control.authors_planner.AuthorsPlan`: ``u: (T, m)``, its
        cost and the stored derivative after the plan.
    """
    m = env.system.action_dim
    if u_init is None:
        u_init = jnp.zeros((config.horizon, m), x.dtype)
    limit = config.solver.action_limit
    u_init = jnp.clip(u_init, -limit, limit)

    def dynamics(x, u, d):
        next_state, _, _ = step(
            env, model.params, model.fault, EnvState(x=x, f_prev=d), u
        )
        return next_state.x, next_state.f_prev

    return authors_planner.plan(dynamics, model.C, x, d, u_init, config.solver)


def _make_authors_policy(env: Env, config: MPCConfig) -> StatefulPolicy:
    """:func:`make_mpc_policy` for ``jacobians="authors"``: the model's stored
    derivative ``d`` is carried from plan to plan, zero at the episode's start."""

    def replan(model: MPCModel, state: EnvState, d: jax.Array):
        result = authors_plan(env, model, state.x, d, config)
        return result.u, result.d

    def zero_d(state: EnvState) -> jax.Array:
        return jnp.zeros_like(state.x)

    if config.mode == "first":

        def act_first(model: MPCModel, d, state: EnvState):
            u, d = replan(model, state, d)
            return u[0], d

        return StatefulPolicy(init=lambda model, state: zero_d(state), act=act_first)
    T, m = config.horizon, env.system.action_dim

    def init(model: MPCModel, state: EnvState):
        planned = jnp.zeros((T, m), state.x.dtype)
        return planned, jnp.zeros((), jnp.int32), zero_d(state)

    def act(model: MPCModel, carry, state: EnvState):
        planned, position, d = carry
        planned, d = jax.lax.cond(
            position == 0,
            lambda: replan(model, state, d),
            lambda: (planned, d),
        )
        return planned[position], (planned, (position + 1) % T, d)

    return StatefulPolicy(init=init, act=act, period=T)


def _episode(env, config, model, true_fault, x0):
    """:func:`mpc_episode` without the checks."""
    policy = make_mpc_policy(env, config)
    return rollout(env, policy, model, true_fault, x0, model.params, clip=config.clip)


def _returns(env, config, model, true_fault, x0s):
    policy = make_mpc_policy(env, config)
    return episode_returns(
        env, policy, model, true_fault, x0s, model.params, clip=config.clip
    )


_episode_jit = jax.jit(_episode, static_argnums=(0, 1))
_returns_jit = jax.jit(_returns, static_argnums=(0, 1))


def _validated(env, model_fault, true_fault, x0, x0_ndim, config, params, C):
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
    C = cost_matrix(env) if C is None else _checks.array("C", C, ndim=2)
    _checks.trailing_shape("C", C, (n + m, n + m))
    model = mpc_model(env, faults[0], params, jnp.asarray(C, jnp.float32))
    return config, model, faults[1], jnp.asarray(x0, jnp.float32)


def mpc_episode(
    env: Env,
    model_fault: Fault,
    true_fault: Fault,
    x0: jax.Array,
    *,
    config: MPCConfig | None = None,
    params: Params | None = None,
    C: jax.Array | None = None,
) -> Trajectory:
    """One MPC episode: plan on ``(env, params, model_fault)``, act on ``true_fault``.

    A checked, jitted :func:`~jaxtransfer.rollout.rollout` of :func:`make_mpc_policy`
    (``env`` and ``config`` static), ``vmap``-able over faults and states. In
    ``"plan"`` mode the trajectory has ``ceil(L / T) T`` steps (``L =
    env.episode_length``), in ``"first"`` mode ``L``. For the transformed MPC, wrap
    :func:`make_mpc_policy` in :func:`~jaxtransfer.transform.make_transformed_policy`
    and roll it out.

    Args:
        env: the env; the model uses the same integrator and physics.
        model_fault: the planner's fault (``no_fault(n)`` for the source model).
        true_fault: the executing system's fault.
        x0: ``(n,)`` initial state.
        config: :class:`MPCConfig`; :func:`mpc_config` of ``env`` by default.
        params: physical parameters of both; the nominal ones by default.
        C: ``(n + m, n + m)`` cost; :func:`cost_matrix` of ``env`` by default.

    Returns:
        :class:`~jaxtransfer.rollout.Trajectory` of the executed steps.

    Raises:
        ValueError: for a wrong type or shape, or NaN/inf in a concrete input.
    """
    config, model, true_fault, x0 = _validated(
        env, model_fault, true_fault, x0, 1, config, params, C
    )
    return _episode_jit(env, config, model, true_fault, x0)


def mpc_returns(
    env: Env,
    model_fault: Fault,
    true_fault: Fault,
    x0s: jax.Array,
    *,
    config: MPCConfig | None = None,
    params: Params | None = None,
    C: jax.Array | None = None,
) -> jax.Array:
    """Undiscounted returns ``(N,)`` of :func:`mpc_episode` from each ``x0s: (N, n)``.

    Jitted and ``vmap``-able like :func:`mpc_episode`, whose arguments it takes with
    ``x0s: (N, n)`` for ``x0``; the episodes from ``x0s`` run as one ``vmap``.

    Examples:
        >>> from jaxtransfer import make
        >>> env = make("temperature")  # paper preset: whole plans of 5 actions
        >>> fault = env.paper_fault
        >>> returns = mpc_returns(env, fault, fault, [[0.5]], config=mpc_config(env))
        >>> returns.shape, bool(-20.0 < returns[0] < -1.0)  # x: 0.5 -> 0 in ~1.2 s
        ((1,), True)
    """
    config, model, true_fault, x0s = _validated(
        env, model_fault, true_fault, x0s, 2, config, params, C
    )
    return _returns_jit(env, config, model, true_fault, x0s)

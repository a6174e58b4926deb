"""Box-constrained iLQR MPC: LQR and L-BFGS-B references, the box, vmap, the authors'
planner and Table I(b) in both modes."""

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from jaxtransfer import Fault, linearize, make, no_fault
from jaxtransfer.control import (
    ILQRConfig,
    MPCConfig,
    authors_planner,
    box_qp,
    ilqr,
    make_mpc_policy,
    mpc_config,
    mpc_episode,
    mpc_model,
    mpc_returns,
)
from jaxtransfer.control.mpc import authors_plan
from jaxtransfer.env import initial_states
from jaxtransfer.rollout import episode_returns, rollout
from jaxtransfer.tables.paper_values import MPC
from jaxtransfer.transform import make_transformed_policy, transform_from_fault

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


def random_problem(seed, n, m):
    """A random discrete linear system and PSD/PD weights, in float64."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.3 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    L = rng.normal(size=(n, n))
    Q = L @ L.T + 0.1 * np.eye(n)
    R = np.diag(rng.uniform(0.05, 0.5, m))
    return A, B, Q, R, rng.normal(size=n) * 3


@jax.jit(static_argnums=(5, 6))
def solve_linear(A, B, Q, R, x0, horizon, config):
    """iLQR on ``x' = A x + B u`` with cost ``blockdiag(Q, R)``, from ``u = 0``."""
    n, m = B.shape
    C = jnp.zeros((n + m, n + m), A.dtype).at[:n, :n].set(Q).at[n:, n:].set(R)
    u0 = jnp.zeros((horizon, m), A.dtype)
    return ilqr(linear_model, (A, B), C, x0, u0, config)


def linear_model(params, zs, us):
    """``x' = A x + B u`` by components, as :func:`ilqr` takes a model."""
    A, B = params
    return tuple(
        sum(A[i, j] * z for j, z in enumerate(zs))
        + sum(B[i, k] * u for k, u in enumerate(us))
        for i in range(len(zs))
    )


def finite_horizon_lqr(A, B, Q, R, x0, T):
    """Minimiser of sum_{t<T} 0.5 (x'Qx + u'Ru), x_{t+1} = A x + B u for t < T-1.

    Backward Riccati recursion from P_{T-1} = Q (the last action moves nothing, so it
    is zero), then the closed loop u_t = -K_t x_t forward.
    """
    P, gains = Q, []
    for _ in range(T - 1):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ A - A.T @ P @ B @ K
        gains.append(K)
    x, u = x0, []
    for K in reversed(gains):
        u.append(-K @ x)
        x = A @ x + B @ u[-1]
    return np.array(u + [np.zeros(len(R))])


@pytest.mark.parametrize("m", [1, 2])
def test_one_iteration_with_inactive_bounds_is_finite_horizon_lqr(m):
    A, B, Q, R, x0 = random_problem(m, n=3, m=m)
    T = 6
    config = ILQRConfig(iterations=1, action_limit=1e6)
    with jax.enable_x64(True):
        u, _, _ = solve_linear(*map(jnp.asarray, (A, B, Q, R, x0)), T, config)
        np.testing.assert_allclose(
            np.asarray(u), finite_horizon_lqr(A, B, Q, R, x0, T), rtol=1e-8, atol=1e-10
        )


def lbfgsb_plan(A, B, Q, R, x0, T, limit):
    """The same objective minimised over the stacked actions by scipy's L-BFGS-B."""
    n, m = B.shape

    def objective(flat):
        u = flat.reshape(T, m)
        x, J, lam = [x0], 0.0, np.zeros(n)
        for t in range(T - 1):
            x.append(A @ x[-1] + B @ u[t])
        grad = np.zeros((T, m))
        for t in reversed(range(T)):
            J += 0.5 * (x[t] @ Q @ x[t] + u[t] @ R @ u[t])
            grad[t] = R @ u[t] + B.T @ lam  # lam is dJ/dx_{t+1} (zero at the end)
            lam = Q @ x[t] + A.T @ lam  # costate: dJ/dx_t
        return J, grad.ravel()

    result = scipy.optimize.minimize(
        objective,
        np.zeros(T * m),
        jac=True,
        method="L-BFGS-B",
        bounds=[(-limit, limit)] * (T * m),
        options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10_000},
    )
    return result.x.reshape(T, m), result.fun


@pytest.mark.parametrize("seed, m", [(0, 1), (1, 1), (2, 2), (3, 2)])
def test_active_bounds_match_lbfgsb(seed, m):
    A, B, Q, R, x0 = random_problem(10 + seed, n=2, m=m)
    T, limit = 5, 0.3
    expected, expected_cost = lbfgsb_plan(A, B, Q, R, x0, T, limit)
    assert np.any(np.isclose(np.abs(expected), limit)), "the bounds should be active"
    config = ILQRConfig(iterations=20, action_limit=limit)
    with jax.enable_x64(True):
        u, _, cost = solve_linear(*map(jnp.asarray, (A, B, Q, R, x0)), T, config)
    np.testing.assert_allclose(np.asarray(u), expected, atol=1e-5)
    assert float(cost) <= expected_cost + 1e-9


def test_ilqr_under_vmap_equals_a_loop():
    """The custom_vmap rule lays the batch last: two levels (initial states, and
    models of which one leaf is batched) against one problem at a time, two controls
    with active bounds (a convex problem, so a unique plan)."""
    problems = [random_problem(20 + i, n=3, m=2) for i in range(3)]
    A = np.stack([p[0] for p in problems])
    _, B, Q, R, _ = problems[0]
    x0s = np.stack([p[4] for p in problems[:2]])
    config = ILQRConfig(iterations=20, action_limit=0.3)
    with jax.enable_x64(True):
        solve = lambda A, x0: solve_linear(A, B, Q, R, x0, 5, config)  # noqa: E731
        batched = jax.vmap(jax.vmap(solve, (None, 0)), (0, None))(A, x0s)
        for i in range(len(A)):
            for j in range(len(x0s)):
                one = solve(A[i], x0s[j])
                for a, b in zip(batched, one, strict=True):
                    np.testing.assert_allclose(a[i, j], b, rtol=1e-10, atol=1e-12)
    u = np.asarray(batched[0])
    assert np.any(np.isclose(np.abs(u), 0.3)), "the bounds should be active"


def test_box_qp_matches_lbfgsb_with_three_controls():
    rng = np.random.default_rng(5)
    problems, solutions = [], []
    for _ in range(5):
        L = rng.normal(size=(3, 3))
        H, q = L @ L.T + 0.1 * np.eye(3), 3 * rng.normal(size=3)
        lower, upper = -rng.uniform(0.1, 1, 3), rng.uniform(0.1, 1, 3)
        expected = scipy.optimize.minimize(
            lambda x: (0.5 * x @ H @ x + q @ x, H @ x + q),
            np.zeros(3),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lower, upper, strict=True)),
            options={"ftol": 1e-15, "gtol": 1e-12},
        ).x
        with jax.enable_x64(True):
            x, free = jax.jit(box_qp)(*map(jnp.asarray, (H, q, lower, upper)))
        np.testing.assert_allclose(np.asarray(x), expected, atol=1e-6)
        at_bound = np.isclose(expected, lower) | np.isclose(expected, upper)
        assert np.all(np.asarray(free) | at_bound)
        problems.append((H, q, lower, upper))
        solutions.append(expected)
    # All five at once, batch axis last.
    stacked = [np.stack(a, -1) for a in zip(*problems, strict=True)]
    with jax.enable_x64(True):
        x, _ = jax.jit(box_qp)(*map(jnp.asarray, stacked))
    np.testing.assert_allclose(np.asarray(x), np.stack(solutions, -1), atol=1e-6)


def transformed_mpc_episode(env, transform, fault, x0):
    """MPC planning on the source model, transformed, executed on ``fault``."""
    config = mpc_config(env)
    policy = make_transformed_policy(make_mpc_policy(env, config))
    model = mpc_model(env, no_fault(env.system.state_dim))
    run = jax.jit(
        lambda params, x0: rollout(env, policy, params, fault, x0, clip=config.clip)
    )
    return run((model, transform), x0)


def test_plan_mode_actions_lie_in_the_box_and_run_whole_plans():
    env = make("temperature", "paper")
    fault = env.paper_fault
    x0 = jnp.asarray([4.5], jnp.float32)
    planned = mpc_episode(env, fault, fault, x0)
    u = np.asarray(planned.u)
    assert np.abs(u).max() <= 1.0 and np.abs(u).max() == 1.0
    # 2001 steps end inside the 401st plan, which runs to its end with its rewards.
    assert planned.reward.shape == (2005,) and bool(planned.valid.all())
    # The last of each plan's 5 actions moves nothing in the model, so it is zero.
    assert np.all(u[4::5] == 0.0) and np.any(u[3::5] != 0.0)
    A_s, B_s = linearize(env.system)
    transform = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    transformed = transformed_mpc_episode(env, transform, fault, x0)
    # u = 0.1 x - 2 u_mpc, applied unclipped as the authors did: up to about 2.45.
    assert np.abs(np.asarray(transformed.u)).max() > 2.0


def test_clean_preset_replans_every_step_and_clips_the_transformed_action():
    env = make("temperature", "clean")
    fault = env.paper_fault
    A_s, B_s = linearize(env.system)
    transform = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    x0 = jnp.asarray([4.5], jnp.float32)
    transformed = transformed_mpc_episode(env, transform, fault, x0)
    assert transformed.reward.shape == (2001,)
    assert np.abs(np.asarray(transformed.u)).max() == 1.0


def test_plan_mode_ends_an_episode_at_the_end_of_a_plan():
    env = make("cartpole", "paper")
    fault = env.paper_fault
    returns = np.asarray(mpc_returns(env, no_fault(4), fault, initial_states(env, 3)))
    # +1 per step to the end of the plan (T = 10) whose last step is past the bounds.
    assert np.all(returns % 10 == 0) and np.all((returns > 0) & (returns < 500))


def random_faults(num, n, seed):
    rng = np.random.default_rng(seed)
    return Fault(
        F_A=jnp.asarray(np.eye(n) + 0.2 * rng.normal(size=(num, n, n)), jnp.float32),
        F_B=jnp.asarray(np.eye(n) + 0.2 * rng.normal(size=(num, n, n)), jnp.float32),
    )


def test_vmap_over_faults_equals_a_loop_and_does_not_recompile():
    env = make("spring_mass", "paper")
    x0s = initial_states(env, env.eval_episodes)

    def returns(fault):
        return mpc_returns(env, fault, fault, x0s)

    batched = jax.jit(jax.vmap(returns))
    faults = random_faults(3, 2, seed=0)
    looped = [returns(jax.tree.map(lambda a, i=i: a[i], faults)) for i in range(3)]
    np.testing.assert_allclose(np.asarray(batched(faults)), np.stack(looped), rtol=1e-5)

    second = random_faults(3, 2, seed=1)
    single = jax.tree.map(lambda a: a[0], second)
    compiles = []

    def listener(event, *_, **__):
        if event == BACKEND_COMPILE:
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        jax.block_until_ready(batched(second))
        jax.block_until_ready(returns(single))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []


def test_bad_inputs_raise_naming_the_argument():
    env = make("spring_mass")
    fault = env.paper_fault
    with pytest.raises(ValueError, match="horizon"):
        mpc_config(env, horizon=0)
    with pytest.raises(ValueError, match="unknown MPCConfig fields"):
        mpc_config(env, horizn=5)
    with pytest.raises(ValueError, match="mode"):
        MPCConfig(horizon=5, mode="all")
    with pytest.raises(ValueError, match="x0s"):
        mpc_returns(env, fault, fault, jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="model_fault.F_A"):
        mpc_returns(env, no_fault(3), fault, jnp.zeros((1, 2)))
    with pytest.raises(ValueError, match="true_fault.F_B"):
        mpc_returns(
            env, fault, Fault(F_A=fault.F_A, F_B=fault.F_B * np.nan), jnp.zeros((1, 2))
        )


# ---------------------------------------------------------------------------------
# The authors' planner (jacobians="authors") and Table I(b).


def test_authors_jacobians_are_those_of_the_overwritten_stored_derivative():
    # Linear f = A x + B u, model x' = x + dt/2 (d + f(x, u)), d := f(x, u) after each
    # call. Stage 0 calls (x, u), then probes x +- eps e_0, x +- eps e_1, u +- eps.
    # The + and - probes of column j integrate with different stored derivatives,
    # d_j = f of the call before the + probe, and f(x + eps e_j) cancels:
    #   column_j = e_j + dt/2 (d_j - f(x - eps e_j)) / (2 eps)
    # with d_0 = f(x, u), d_1 = f(x - eps e_0), d_u = f(x - eps e_1), so
    #   F = [e_0 + dt/4 A_0, e_1 + dt/4 (A_1 - A_0), dt/4 (B - A_1)]
    # where the correct Jacobian is [I + dt/2 A, dt/2 B].
    dt = 0.01
    A = np.array([[0.0, 1.0], [-20.0, -0.05]])
    B = np.array([[0.0], [5.0]])

    def model(x, u, d):
        f = A @ x + B @ u
        return x + 0.5 * dt * (d + f), f

    with jax.enable_x64(True):
        x0, u = jnp.array([0.3, -0.2]), jnp.array([[0.7], [0.1]])
        F, d = authors_planner.linearize(model, x0, u, jnp.zeros(2))
    expected = np.concatenate(
        [
            np.eye(2)[:, :1] + dt / 4 * A[:, :1],
            np.eye(2)[:, 1:] + dt / 4 * (A[:, 1:] - A[:, :1]),
            dt / 4 * (B - A[:, 1:]),
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.asarray(F[0]), expected, atol=1e-9)
    # The stored derivative left behind is that of the last probe, u - eps.
    np.testing.assert_allclose(
        np.asarray(d), A @ np.asarray(x0) + B @ (np.asarray(u[0]) - 1e-4), atol=1e-12
    )


@pytest.mark.parametrize("seed, m", [(0, 1), (1, 1), (2, 2)])
def test_authors_planner_on_a_model_without_memory_matches_lbfgsb(seed, m):
    A, B, Q, R, x0 = random_problem(10 + seed, n=2, m=m)
    T, limit = 5, 0.3
    expected, expected_cost = lbfgsb_plan(A, B, Q, R, x0, T, limit)
    assert np.any(np.isclose(np.abs(expected), limit)), "the bounds should be active"
    n = len(x0)
    C = np.zeros((n + m, n + m))
    C[:n, :n], C[n:, n:] = Q, R
    config = ILQRConfig(iterations=20, action_limit=limit)
    with jax.enable_x64(True):
        result = authors_planner.plan(
            lambda x, u, d: (A @ x + B @ u, d),
            jnp.asarray(C),
            jnp.asarray(x0),
            jnp.zeros(()),
            jnp.zeros((T, m)),
            config,
        )
    np.testing.assert_allclose(np.asarray(result.u), expected, atol=1e-4)
    assert float(result.cost) <= expected_cost + 1e-6


def test_authors_plans_under_vmap_equal_a_loop_and_do_not_recompile():
    # Bit for bit: the planner's while loops freeze each member once it is done.
    # (Whole episodes agree only to ~1e-5 relative under vmap, as the exact planner's
    # do, and the finite differences amplify that; so the plans are compared.)
    env = make("spring_mass", "paper")
    config = mpc_config(env, jacobians="authors")

    @jax.jit
    def plan(fault, x, d):
        result = authors_plan(env, mpc_model(env, fault), x, d, config)
        return result.u, result.d, result.cost

    def inputs(seed):
        rng = np.random.default_rng(seed)
        states = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)
        stored = jnp.asarray(rng.normal(size=(4, 2)), jnp.float32)
        return random_faults(4, 2, seed), states, stored

    batched = jax.jit(jax.vmap(plan))
    first = inputs(0)
    together = batched(*first)
    for i in range(4):
        alone = plan(*jax.tree.map(lambda a, i=i: a[i], first))
        for a, b in zip(together, alone, strict=True):
            np.testing.assert_array_equal(np.asarray(a[i]), np.asarray(b))
    assert np.abs(np.asarray(together[0])).max() == 1.0  # the box is active

    compiles = []

    def listener(event, *_, **__):
        if event == BACKEND_COMPILE:
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        jax.block_until_ready(batched(*inputs(1)))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert compiles == []


def table_ib_rows(system: str, jacobians: str) -> dict:
    """Table I(b)'s three rows of ``system`` (paper preset, seed 0): ``{row: (10,)}``.

    The table's policies (:mod:`jaxtransfer.experiments.mpc` without the
    identification): the MPC on the source model, on the target model, and on the
    source model transformed with the known fault, in one ``vmap`` (the first two
    with the identity transform, ``u = 0 x + 1 u_mpc``, which is ``u_mpc`` exactly).
    """
    env = make(system, "paper")
    fault = env.paper_fault
    n, m = env.system.state_dim, env.system.action_dim
    config = mpc_config(env, jacobians=jacobians)
    policy = make_transformed_policy(make_mpc_policy(env, config))
    A_s, B_s = linearize(env.system)
    known = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    identity = known.replace(
        S=jnp.zeros_like(known.S), M=jnp.eye(m, dtype=known.M.dtype)
    )
    source, target = mpc_model(env, no_fault(n)), mpc_model(env, fault)
    stack = lambda *trees: jax.tree.map(lambda *a: jnp.stack(a), *trees)  # noqa: E731
    params = (stack(source, target, source), stack(identity, identity, known))
    x0s = initial_states(env, env.eval_episodes)

    @jax.jit
    def returns(params):
        return jax.vmap(
            lambda p: episode_returns(env, policy, p, fault, x0s, clip=config.clip)
        )(params)

    rows = np.asarray(returns(params), np.float64)
    return dict(zip(("pi_s_on_Pt", "pi_mpc_on_Pt", "pi_t_on_Pt"), rows, strict=True))


# |ours - paper| allowed per system in the paper-exact mode: the targets are
# 1 % (temperature, spring), 0.5 (pendulum) and the paper's std (cartpole); temperature
# and cartpole are held tighter. `jaxtransfer reproduce --tables mpc`
# (results/paper/mpc.md) prints 7 of the 12 cells to the paper's digits and
# temperature pi_s 0.01 below (-36478.05, 2e-7, as with exact Jacobians); temperature
# pi_mpc is 0.1 % off (-1139.60 vs -1138.50), spring pi_s 0.03 % (-208.85 vs -208.92)
# and spring pi_mpc 0.5 % (-2.834 vs -2.82); pendulum pi_s is -23.13 vs -23.53. The
# overwritten derivative makes the planner amplify float32 round-off: this test's
# one-vmap evaluation differs from the table's in the last digits, and round-off-level
# code changes moved pendulum pi_s by 0.4 (docs/paper.md).
PAPER_EXACT_TOLERANCE = {
    "temperature": lambda paper: 0.005 * abs(paper),
    "spring_mass": lambda paper: 0.01 * abs(paper),
    "pendulum": lambda paper: 0.5,
    "cartpole": lambda paper: 5.0,
}


@pytest.mark.parametrize("system", sorted(MPC))
def test_authors_planner_reproduces_table_ib(system):
    rows = table_ib_rows(system, "authors")
    for row, (paper_mean, paper_std) in MPC[system].items():
        ours = rows[row].mean()
        tolerance = min(PAPER_EXACT_TOLERANCE[system](paper_mean), paper_std)
        assert abs(ours - paper_mean) <= tolerance, (row, ours, paper_mean)
    assert rows["pi_t_on_Pt"].mean() > rows["pi_s_on_Pt"].mean()


# Table I(b) with the exact planner (exact Jacobians of the lagged-trapezoid model,
# f_prev from the plant): the means of results/paper/mpc.md's bare rows.
EXACT_PLANNER_MEANS = {
    "temperature": (-36478.0541, -1068.67345, -533.084882),
    "spring_mass": (-210.46498, -2.549116, -4.553551),
    "pendulum": (-155.794919, -7.467208, -7.340647),
    "cartpole": (73.0, 175.0, 192.0),
}


@pytest.mark.parametrize("system", sorted(EXACT_PLANNER_MEANS))
def test_exact_planner_values_of_table_ib(system):
    rows = table_ib_rows(system, "exact")
    means = [rows[row].mean() for row in ("pi_s_on_Pt", "pi_mpc_on_Pt", "pi_t_on_Pt")]
    np.testing.assert_allclose(means, EXACT_PLANNER_MEANS[system], rtol=1e-5)
    assert rows["pi_t_on_Pt"].mean() > rows["pi_s_on_Pt"].mean()

"""Least-squares identification: exact recovery on noise-free linear data, masks, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtransfer import linearize, make, no_fault
from jaxtransfer.env import initial_states
from jaxtransfer.identify import (
    add_rows,
    estimate_fault,
    fit_linear,
    fit_linear_batched,
    fit_normal_equations,
    gcv_keep,
    no_rows,
    structural_rank,
)
from jaxtransfer.rollout import noise_keys, rollout


def euler_data(A, B, T, dt, rng):
    n, m = B.shape
    x = rng.normal(size=(T, n))
    u = rng.uniform(-1, 1, size=(T, m))
    return x, u, x + dt * (x @ A.T + u @ B.T)


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 4), st.integers(1, 2), st.integers(0, 2**31 - 1))
def test_recovers_A_B_exactly_from_noise_free_data(n, m, seed):
    rng = np.random.default_rng(seed)
    A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
    x, u, x_next = euler_data(A, B, 40, 0.1, rng)
    A_hat, B_hat, info = fit_linear(x, u, x_next, dt=0.1)
    np.testing.assert_allclose(A_hat, A, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(B_hat, B, rtol=1e-4, atol=1e-4)
    assert int(info.rank) == n + m and float(info.residual) < 1e-6


@pytest.mark.parametrize("n, m", [(2, 1), (4, 1), (10, 4)])
def test_sums_added_step_by_step_fit_numpys_least_squares(n, m):
    """``add_rows`` in a scan's carry (as a rollout keeps a buffer's sums, up to the
    spacecraft's n + m = 14, where the eigendecomposition is LAPACK's) and
    ``fit_normal_equations`` give NumPy's ``lstsq`` of the same float32 rows, masked
    rows left out, and its RMS residual (three draws a shape)."""
    T, dt = 60, 0.1

    def add(sums, row):
        x_t, u_t, y_t, v = row
        return add_rows(sums, tuple(x_t) + tuple(u_t), tuple(y_t), v), None

    fit = jax.jit(
        lambda rows: fit_normal_equations(
            jax.lax.scan(add, no_rows(n + m, n), rows)[0], dt
        )
    )
    for seed in range(3):
        rng = np.random.default_rng(seed)
        A, B = rng.normal(size=(n, n)), rng.normal(size=(n, m))
        x, u, x_next = (a.astype(np.float32) for a in euler_data(A, B, T, dt, rng))
        x_next += rng.normal(scale=1e-3, size=x_next.shape).astype(np.float32)
        valid = rng.random(T) < 0.8
        valid[: 2 * (n + m)] = True
        A_hat, B_hat, info = fit((x, u, x_next, valid))
        Z = np.concatenate([x, u], 1).astype(np.float64)[valid]
        Y = x_next.astype(np.float64)[valid]
        P_T = np.linalg.lstsq(Z, Y, rcond=None)[0]
        np.testing.assert_allclose(A_hat, (P_T[:n].T - np.eye(n)) / dt, 1e-5, 1e-5)
        np.testing.assert_allclose(B_hat, P_T[n:].T / dt, 1e-5, 1e-5)
        assert int(info.rank) == n + m
        residual = np.sqrt(np.mean((Y - Z @ P_T) ** 2))
        np.testing.assert_allclose(float(info.residual), residual, rtol=1e-3)


def test_mask_ignores_padded_rows():
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(2, 2)), rng.normal(size=(2, 1))
    x, u, x_next = euler_data(A, B, 30, 0.01, rng)
    x_next[20:] = 1e3  # garbage after "termination"
    mask = np.arange(30) < 20
    A_hat, B_hat, _ = fit_linear(x, u, x_next, dt=0.01, mask=mask)
    np.testing.assert_allclose(A_hat, A, atol=1e-3)
    np.testing.assert_allclose(B_hat, B, atol=1e-3)


def test_clean_spring_trajectories_give_the_zero_order_hold_map():
    """RK4 on a linear system is a linear one-step map, so LS recovers it exactly:
    ``I + dt A_hat = expm(A dt)`` and ``dt B_hat = int_0^dt expm(A s) ds B``."""
    env = make("spring_mass", "clean")
    A, B = (np.asarray(M, np.float64) for M in linearize(env.system))
    # Linear feedback alone makes [x; u] rank n; a nonlinear policy excites every column.
    exciting = lambda params, x: jnp.sin(40.0 * x[:1]) * 0.9  # noqa: E731
    traj = rollout(env, exciting, None, no_fault(2), initial_states(env, 1, seed=2)[0])
    A_hat, B_hat, info = fit_linear(traj.x, traj.u, traj.x_next, env.dt)
    assert int(info.rank) == 3
    n = 2
    augmented = np.zeros((n + 1, n + 1))
    augmented[:n, :n], augmented[:n, n:] = A * env.dt, B * env.dt
    zoh = scipy.linalg.expm(augmented)
    np.testing.assert_allclose(
        np.eye(n) + env.dt * np.asarray(A_hat), zoh[:n, :n], atol=1e-4
    )
    np.testing.assert_allclose(env.dt * np.asarray(B_hat), zoh[:n, n:], atol=1e-5)


def test_batched_equals_single_and_reports_rank_deficiency():
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(2, 2)), rng.normal(size=(2, 1))
    data = [euler_data(A, B, 25, 0.05, rng) for _ in range(3)]
    x, u, x_next = (np.stack(d) for d in zip(*data, strict=True))
    u[2] = 0.0  # no excitation in the third buffer
    A_b, B_b, info = fit_linear_batched(x, u, x_next, np.ones((3, 25), bool), 0.05)
    for i in range(2):
        A_i, B_i, _ = fit_linear(x[i], u[i], x_next[i], 0.05)
        np.testing.assert_allclose(A_b[i], A_i, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(B_b[i], B_i, rtol=1e-5, atol=1e-6)
    assert list(np.asarray(info.rank)) == [3, 3, 2]
    assert np.isinf(info.condition[2]) and np.all(np.isfinite(A_b[2]))


def test_estimate_fault_recovers_fault():
    rng = np.random.default_rng(4)
    A_s, B_s = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    F_A, F_B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    fault = estimate_fault(A_s, B_s, F_A @ A_s, F_B @ B_s)
    np.testing.assert_allclose(fault.F_A, F_A, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(fault.F_B, F_B, rtol=1e-4, atol=1e-4)
    # m < n: F_B is rank 1 but reproduces B_t exactly.
    b_s, F = rng.normal(size=(3, 1)), rng.normal(size=(3, 3))
    F_B_hat = estimate_fault(A_s, b_s, A_s, F @ b_s).F_B
    np.testing.assert_allclose(np.asarray(F_B_hat) @ b_s, F @ b_s, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda x, u, y: (x, 0 * u, y), r"rank-deficient.*u is all zero"),
        (lambda x, u, y: (x, u, np.where(y > 1, np.nan, y)), "x_next contains NaN"),
        (lambda x, u, y: (x, u[:-1], y), "u must have"),
        (lambda x, u, y: (x, u, y[:, :1]), "x_next must have shape"),
        (lambda x, u, y: (x[:, 0], u, y), "x must be 2-D"),
    ],
)
def test_bad_data_is_named(change, match):
    rng = np.random.default_rng(5)
    x, u, y = euler_data(rng.normal(size=(2, 2)), rng.normal(size=(2, 1)), 20, 0.1, rng)
    with pytest.raises(ValueError, match=match):
        fit_linear(*change(x, u, y), dt=0.1)
    with pytest.raises(ValueError, match="dt must be a positive"):
        fit_linear(x, u, y, dt=0.0)
    with pytest.raises(ValueError, match="valid rows"):
        fit_linear(x, u, y, dt=0.1, mask=np.arange(20) < 2)


def _open_loop_episodes(env, fault, seed=0, episodes=5):
    """Random-action episodes of ``env`` under ``fault``: a Trajectory ``(E, T, ...)``."""
    from jaxtransfer.rollout import StatefulPolicy

    rng = np.random.default_rng(seed)
    actions = jnp.asarray(
        rng.uniform(-1, 1, (episodes, env.episode_length, 1)), jnp.float32
    )
    replay = StatefulPolicy(
        init=lambda p, s: jnp.zeros((), jnp.int32),
        act=lambda p, c, s: (p[c], c + 1),
    )
    x0s = initial_states(env, episodes, seed + 1)
    return jax.vmap(lambda a, x0: rollout(env, replay, a, fault, x0))(actions, x0s)


@pytest.mark.parametrize("name", ["spring_mass", "pendulum", "cartpole"])
@pytest.mark.parametrize("preset", ["paper", "clean"])
def test_structured_fit_recovers_the_fault(name, preset):
    """The lagged trapezoid is linear in (F_A, F_B) given f and g: exact recovery; RK4
    through the midpoint rule: to O(dt^2)."""
    from jaxtransfer.faults import Fault
    from jaxtransfer.identify import fit_fault_core

    env = make(name, preset)
    n = env.system.state_dim
    rng = np.random.default_rng(3)
    fault = Fault(
        F_A=jnp.asarray(np.eye(n) + 0.2 * rng.normal(size=(n, n)), jnp.float32),
        F_B=jnp.asarray(np.eye(n) + 0.3 * rng.normal(size=(n, n)), jnp.float32),
    )
    runs = _open_loop_episodes(env, fault)
    params = env.system.nominal_params
    estimate, info = fit_fault_core(
        env.system,
        params,
        runs.x,
        runs.u,
        runs.x_next,
        runs.valid,
        env.dt,
        env.integrator,
        env.state_bound,
    )
    g = np.asarray(env.system.input_field(params, jnp.zeros(n)))
    tol = 1e-4 if preset == "paper" else 3e-3
    np.testing.assert_allclose(estimate.F_A, fault.F_A, atol=tol)
    # Only F_B g(x) is seen by the data; the rest stays nominal (minimum norm).
    np.testing.assert_allclose(
        np.asarray(estimate.F_B) @ g, np.asarray(fault.F_B) @ g, atol=tol
    )
    unseen = np.all(g == 0, axis=1)
    np.testing.assert_allclose(
        np.asarray(estimate.F_B)[:, unseen], np.eye(n)[:, unseen], atol=1e-6
    )
    assert int(info.rank) == n + int(np.sum(~unseen))
    assert int(info.rank) == structural_rank(env.system, params)


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
@pytest.mark.parametrize("seed", [0, 1])
def test_structured_fit_is_numpys_truncated_least_squares(name, seed):
    """The fit (from the regressors' Gram matrix) against NumPy's SVD least squares
    of the same regressors in float64, at the same cut-off: the same minimum-norm
    deviation, rank and residual, also with bootstrap weights (zeros among them) and
    the regressors' structural zeros (rank-deficient)."""
    from jaxtransfer.faults import Fault
    from jaxtransfer.identify import RCOND, fit_fault_core

    env = make(name, "clean")
    system, params, n = env.system, env.system.nominal_params, env.system.state_dim
    rng = np.random.default_rng(seed)
    fault = Fault(
        F_A=jnp.asarray(np.eye(n) + 0.2 * rng.normal(size=(n, n)), jnp.float32),
        F_B=jnp.asarray(np.eye(n) + 0.3 * rng.normal(size=(n, n)), jnp.float32),
    )
    runs = _open_loop_episodes(env, fault, seed, episodes=2)
    weights = rng.poisson(1.0, runs.valid.shape).astype(np.float32)
    estimate, info = fit_fault_core(
        system, params, runs.x, runs.u, runs.x_next, runs.valid, env.dt,
        env.integrator, env.state_bound, jnp.asarray(weights),
    )  # fmt: skip

    x, x_next = (
        np.asarray(a, np.float64).reshape(-1, n) for a in (runs.x, runs.x_next)
    )
    u = np.asarray(runs.u, np.float64).reshape(x.shape[0], -1)
    mid = jnp.asarray(0.5 * (x + x_next), jnp.float32)
    f = np.asarray(jax.vmap(lambda z: system.drift(params, z))(mid), np.float64)
    g = np.asarray(jax.vmap(lambda z: system.input_field(params, z))(mid), np.float64)
    gu = np.einsum("tij,tj->ti", g, u)
    smooth = np.all(np.abs(x_next - x) < np.pi, -1) & np.all(
        np.abs(x_next) < env.state_bound, -1
    )
    w = np.sqrt(weights.reshape(-1) * (np.asarray(runs.valid).reshape(-1) & smooth))
    Phi = np.concatenate([f, gu], -1) * w[:, None]
    y = np.asarray((runs.x_next - runs.x) / env.dt, np.float64).reshape(-1, n)  # f32
    Y = (y - f - gu) * w[:, None]
    delta, _, rank, _ = np.linalg.lstsq(Phi, Y, rcond=RCOND)
    assert int(info.rank) == rank < 2 * n
    np.testing.assert_allclose(estimate.F_A, np.eye(n) + delta[:n].T, atol=2e-5)
    np.testing.assert_allclose(estimate.F_B, np.eye(n) + delta[n:].T, atol=2e-5)
    residual = np.sqrt(np.sum((Y - Phi @ delta) ** 2) / (w.sum() * n))
    # The residual is float32 data's: the targets' rounding, 1e-7 of their size.
    scale = np.sqrt(np.mean(y**2))
    np.testing.assert_allclose(info.residual, residual, rtol=1e-4, atol=1e-6 * scale)


@pytest.mark.parametrize(
    "name, expected",
    [
        ("temperature", 2),
        ("spring_mass", 3),
        ("pendulum", 3),
        ("cartpole", 6),
        ("spacecraft", 13),
    ],
)
def test_the_structural_rank_counts_the_regressors_data_can_tell_apart(name, expected):
    """The counts by hand: the fields' components that are not always zero (the
    spacecraft's 10 drift and 4 input rows), less those always a combination of
    others (its spin, a sum of its thrust states). Checked on the NumPy reference
    fields too: ``f(x)`` is the field at ``u = 0``, ``F_A = I``; ``g(x) u`` the field
    at ``F_A = 0``."""
    from numpy_reference import FIELDS

    from jaxtransfer.identify import RCOND

    env = make(name, "clean")
    n, m = env.system.state_dim, env.system.action_dim
    assert structural_rank(env.system, env.system.nominal_params) == expected
    rng = np.random.default_rng(5)
    eye, zero = np.eye(n), np.zeros((n, n))
    rows = []
    for x, u in zip(rng.uniform(-1, 1, (8 * n, n)), rng.uniform(-1, 1, (8 * n, m))):
        f = FIELDS[name](x, np.zeros(m), eye, eye)
        rows.append(np.concatenate([f, FIELDS[name](x, u, zero, eye)]))
    s = np.linalg.svd(np.asarray(rows), compute_uv=False)
    assert int(np.sum(s > RCOND * s[0])) == expected


@settings(max_examples=40, deadline=None)
@given(
    st.integers(8, 40),
    st.integers(1, 6),
    st.floats(1e-4, 1.0),
    st.integers(0, 2**31 - 1),
)
def test_gcv_keeps_the_count_that_minimises_cross_validation(rows, p, noise, seed):
    """Against the truncated fits themselves, in NumPy: for each kept count ``k``
    the least-squares fit on the ``k`` largest singular directions, its residual
    ``r_k`` and the score ``r_k / (N - k)^2``; the first minimiser over ``k = 0 ..
    rank`` is the count :func:`gcv_keep` keeps."""
    rng = np.random.default_rng(seed)
    left = np.linalg.qr(rng.normal(size=(rows, p)))[0]
    right = np.linalg.qr(rng.normal(size=(p, p)))[0]
    s = np.logspace(0, -4, p)
    Phi = left @ np.diag(s) @ right
    Y = Phi @ rng.normal(size=(p, 3)) + noise * rng.normal(size=(rows, 3))
    U, s, Vt = np.linalg.svd(Phi, full_matrices=False)
    scores = []
    for k in range(p + 1):
        theta = Vt[:k].T @ ((U[:, :k].T @ Y) / s[:k, None])
        residual = np.sum((Y - Phi @ theta) ** 2)
        scores.append(residual / (rows - k) ** 2 if k < rows else np.inf)
    with jax.enable_x64(True):
        keep = gcv_keep(
            jnp.asarray(s), jnp.asarray(U.T @ Y), jnp.sum(Y**2), jnp.float64(rows)
        )
    assert int(np.sum(keep)) == int(np.argmin(scores))
    assert np.all(np.diff(np.asarray(keep, int)) <= 0)  # the largest ones


def test_a_larger_cut_off_trades_noise_free_accuracy_for_noise_robustness():
    """pi_s's closed-loop buffers on the noisy cart-pole stay near the origin, where
    sensor noise is comparable with the regressors: at the default cut-off the
    structured fit of F_A is far off, a cut-off of 1e-3 keeps the directions the noise
    dominates nominal; without noise the default is the more accurate. The cut-off
    that cross-validation chooses per fit is as good as the better of the two on
    both."""
    from jaxtransfer.control import linear_feedback, lqr
    from jaxtransfer.env import held_out_states
    from jaxtransfer.experiments.adaptation import episodes
    from jaxtransfer.experiments.strategies import structured_estimate
    from jaxtransfer.faults import sample
    from jaxtransfer.identify import GCV, RCOND

    faults = sample("diagonal", 4, 16, 0)

    def median_errors(preset):
        """Median ``||F_A_hat - F_A||`` over the faults at the default cut-off, at
        1e-3 and by cross-validation."""
        env = make("cartpole", preset)
        K_s, _, _ = lqr(*linearize(env.system), env.Q, env.R)
        x0s = held_out_states(env, 5, 0)

        def estimates(fault, index):
            keys = noise_keys(env, 0, "buffer", 5, index)
            runs = episodes(env, linear_feedback, K_s, fault, x0s, keys=keys)
            return [
                structured_estimate(env, runs, rcond=rcond)[0].F_A
                for rcond in (RCOND, 1e-3, GCV)
            ]

        F_As = jax.jit(jax.vmap(estimates))(faults, jnp.arange(16))
        return [
            np.median(np.linalg.norm(np.asarray(F_A - faults.F_A), axis=(-2, -1)))
            for F_A in F_As
        ]

    default, larger, chosen = median_errors("noisy")
    assert larger < 0.1 * default, (default, larger)
    assert chosen < 1.1 * larger, (larger, chosen)
    default, larger, chosen = median_errors("clean")
    assert default < 0.1 * larger, (default, larger)
    assert chosen < 1.1 * default, (default, chosen)

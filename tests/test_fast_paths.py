"""The performance paths agree with the straightforward ones they replace.

Component-wise steps, the batch-last rollout layout, the vector field computed once a
stage, the buffer fits summed in the rollouts' carry, the vectorised sin/cos, the exact
mod 2 pi, and the unrolled small linear
algebra (inverse, least squares, Jacobi eigen, Routh-Hurwitz, closed-form
pseudo-inverse): each against ``jnp``/NumPy/SciPy or the path it replaces.
"""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxtransfer import Fault, _linalg, linearize, make
from jaxtransfer.control import linear_feedback
from jaxtransfer.control.lqr import lqr, lqr_stabilising
from jaxtransfer.env import TWO_PI, initial_states, mod_2pi
from jaxtransfer.experiments import adaptation
from jaxtransfer.rollout import episode_return, rollout
from jaxtransfer.systems import NAMES
from jaxtransfer.systems._trig import cos, sin

RNG = np.random.default_rng(7)


def bits(a):
    return np.asarray(a).view(np.uint32)


def test_sin_cos_are_bit_identical_to_jnp():
    parts = [
        RNG.uniform(-4, 4, 200_000),
        RNG.uniform(-130, 130, 200_000),
        RNG.uniform(-3e4, 3e4, 50_000),
        RNG.standard_normal(20_000) * 1e30,
        np.arange(-400, 400) * (np.pi / 4),
        [0.0, -0.0, 1e-4, -1e-4, 119.99, 120.0, 120.01, 0.7853981, 0.7853982],
    ]
    x = np.concatenate([np.asarray(p, np.float64) for p in parts]).astype(np.float32)
    ours = jax.jit(lambda x: (sin(x), cos(x)))(x)
    ref = jax.jit(lambda x: (jnp.sin(x), jnp.cos(x)))(x)
    for a, b in zip(ours, ref, strict=True):
        np.testing.assert_array_equal(bits(a), bits(b))
    special = np.array([np.inf, -np.inf, np.nan], np.float32)
    assert np.all(np.isnan(np.asarray(sin(special)))) and np.all(
        np.isnan(np.asarray(cos(special)))
    )
    # Derivatives are jnp's; float64 goes to jnp itself.
    g = jax.vmap(jax.grad(lambda v: sin(v) * cos(v)))(x[:1000])
    g_ref = jax.vmap(jax.grad(lambda v: jnp.sin(v) * jnp.cos(v)))(x[:1000])
    np.testing.assert_array_equal(bits(g), bits(g_ref))
    with jax.enable_x64(True):
        y = jnp.asarray(x[:10], jnp.float64)
        assert sin(y).dtype == jnp.float64
        np.testing.assert_array_equal(np.asarray(sin(y)), np.asarray(jnp.sin(y)))


def test_mod_2pi_is_jnp_mod_bit_for_bit():
    periods = (np.arange(-4000, 4000) * np.float64(TWO_PI)).astype(np.float32)
    x = np.concatenate(
        [
            RNG.uniform(-25_000, 25_000, 300_000).astype(np.float32),
            RNG.uniform(-13, 13, 300_000).astype(np.float32),
            periods,
            np.nextafter(periods, np.float32(0)),
            np.nextafter(periods, np.float32(np.inf)),
            np.array([0.0, -0.0, 1e-30, -1e-30], np.float32),
        ]
    )
    x = x[(x == 0) | (np.abs(x) >= np.finfo(np.float32).tiny)]  # XLA flushes subnormals
    ours = jax.jit(mod_2pi)(x)
    ref = jax.jit(lambda y: jnp.mod(y, 2 * jnp.pi))(x)
    np.testing.assert_array_equal(bits(ours), bits(ref))


def _faults(n, count):
    draw = lambda: (np.eye(n) + 0.3 * RNG.standard_normal((count, n, n))).astype(  # noqa: E731
        np.float32
    )
    return Fault(F_A=draw(), F_B=draw())


@pytest.mark.parametrize(
    "name, preset",
    [
        ("temperature", "clean"),
        ("spring_mass", "paper"),
        ("pendulum", "clean"),
        ("cartpole", "paper"),
    ],
)
def test_batch_last_rollouts_equal_the_vmapped_ones(name, preset):
    """The same arithmetic in the same order; XLA may contract other multiply-adds
    into FMAs in the two layouts, so they agree to float32 round-off (a gentle gain,
    R = 1, keeps the closed loops from amplifying it)."""
    env = make(name, preset)
    A, B = linearize(env.system)
    K = lqr(A, B, env.Q, 1.0)[0]
    x0s = initial_states(env, 3, seed=2)
    faults = _faults(env.system.state_dim, 4)
    plain = lambda K, x: linear_feedback(K, x)  # noqa: E731  (not marked batch_last)

    def returns(policy):
        run = lambda f: jax.vmap(  # noqa: E731
            lambda x0: episode_return(env, policy, K, f, x0)
        )(x0s)
        return jax.jit(jax.vmap(run))(faults)

    def trajectories(policy):
        run = lambda f: jax.vmap(lambda x0: rollout(env, policy, K, f, x0))(x0s)  # noqa: E731
        return jax.jit(jax.vmap(run))(faults)

    (ours, ours_hit), (ref, ref_hit) = returns(linear_feedback), returns(plain)
    np.testing.assert_allclose(ours, ref, rtol=2e-6)
    np.testing.assert_array_equal(ours_hit, ref_hit)
    for a, b in zip(trajectories(linear_feedback), trajectories(plain), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-6)


@pytest.mark.parametrize("preset", ["paper", "clean"])
def test_stages_computed_once_agree_with_the_repeated_ones(preset, monkeypatch):
    """``stages_once`` (on by default for the cart-pole, jaxtransfer.rollout's
    STAGES_ONCE_FROM) changes where XLA computes the vector field, not what: with a
    gentle gain the returns agree to float32 round-off and the divergence flags
    exactly; the trajectories within one rounding of their largest entry a step,
    accumulated over the episode."""
    env = make("cartpole", preset)
    A, B = linearize(env.system)
    K = lqr(A, B, env.Q, 1.0)[0]
    x0s = initial_states(env, 3, seed=2)
    rng = np.random.default_rng(3)
    draw = lambda: (np.eye(4) + 0.3 * rng.standard_normal((4, 4, 4))).astype(np.float32)  # noqa: E731
    faults = Fault(F_A=draw(), F_B=draw())
    module = importlib.import_module("jaxtransfer.rollout")

    def run(threshold):
        monkeypatch.setattr(module, "STAGES_ONCE_FROM", threshold)
        one = lambda f, x0: (  # noqa: E731
            episode_return(env, linear_feedback, K, f, x0),
            rollout(env, linear_feedback, K, f, x0),
        )
        per_fault = lambda f: jax.vmap(lambda x0: one(f, x0))(x0s)  # noqa: E731
        return jax.tree.leaves(jax.jit(jax.vmap(per_fault))(faults))

    assert env.system.state_dim >= module.STAGES_ONCE_FROM  # the default path
    once, repeated = run(1), run(10**9)
    (returns, hit, *steps), (ref_returns, ref_hit, *ref_steps) = once, repeated
    np.testing.assert_allclose(returns, ref_returns, rtol=2e-6)
    np.testing.assert_array_equal(hit, ref_hit)
    per_step = env.episode_length * np.finfo(np.float32).eps
    for a, b in zip(steps, ref_steps, strict=True):
        b = np.asarray(b, np.float64)
        np.testing.assert_allclose(a, b, rtol=0, atol=per_step * np.abs(b).max())


@pytest.mark.parametrize(
    "name, preset, dither",
    [("pendulum", "clean", 0.1), ("cartpole", "paper", 0.0)],
)
def test_buffer_fits_summed_in_the_carry_are_numpys_least_squares(name, preset, dither):
    """The target fit sums its normal equations over the buffer's steps in the
    rollout's carry (``rollout_with_sum``) instead of reading the recorded rows: the
    same least squares as NumPy's ``lstsq`` of those rows (float64), to the float32
    round-off in which the carry's and the recorded states may differ (the residual
    from sums: tests/test_identify.py). Both integrators, and both rollout paths: the paper's
    bang-bang gains (R = 1e-5) excite ``u`` of a batch-last linear feedback, a dither
    (a stateful policy) the rest. (Several inputs: tests/test_identify.py.)"""
    env = make(name, preset)
    n, m = env.system.state_dim, env.system.action_dim
    A, B = linearize(env.system)
    K = lqr(A, B, env.Q, env.R)[0]
    source = adaptation.source_model(env, linear_feedback, K, initial_states(env, 2))
    x0s = initial_states(env, 3, seed=5)
    faults = _faults(n, 3)
    keys = jax.vmap(lambda i: adaptation.dither_keys(0, 3, i))(jnp.arange(3))

    def one(fault, excitation):
        return adaptation.adapt(
            env,
            linear_feedback,
            K,
            source,
            fault,
            x0s,
            dither=dither,
            excitation_keys=excitation,
        )

    adapted = jax.jit(jax.vmap(one))(faults, keys)
    for i in range(3):
        t = jax.tree.map(lambda a: np.asarray(a[i], np.float64), adapted.buffer)
        valid = t.valid.reshape(-1) > 0
        Z = np.concatenate([t.x, t.u], -1).reshape(-1, n + m)[valid]
        Y = t.x_next.reshape(-1, n)[valid]
        P_T = np.linalg.lstsq(Z, Y, rcond=None)[0]
        assert np.linalg.matrix_rank(Z) == n + m == int(adapted.fit.rank[i])
        A_ref, B_ref = (P_T[:n].T - np.eye(n)) / env.dt, P_T[n:].T / env.dt
        for ours, ref in ((adapted.A_t_hat[i], A_ref), (adapted.B_t_hat[i], B_ref)):
            scale = np.abs(ref).max() * np.linalg.cond(Z) * 1e-6
            np.testing.assert_allclose(ours, ref, rtol=0, atol=scale)


def test_small_linear_algebra_matches_numpy():
    with jax.enable_x64(True):
        for N in (2, 4, 6):
            M = RNG.standard_normal((50, N, N)) + 2 * np.eye(N)
            inverse, logdet = _linalg.inverse_and_logdet(jnp.asarray(M))
            np.testing.assert_allclose(inverse, np.linalg.inv(M), rtol=1e-8, atol=1e-9)
            np.testing.assert_allclose(logdet, np.linalg.slogdet(M)[1], atol=1e-10)
        for N in (1, 2, 4, 6):  # Cholesky on entries, batch axis last
            G = RNG.standard_normal((N, N + 2, 40))
            M = np.einsum("ikb,jkb->ijb", G, G)
            b = RNG.standard_normal((N, 40))
            rows = [[jnp.asarray(M[i, j]) for j in range(N)] for i in range(N)]
            x = _linalg.cholesky_solve(_linalg.cholesky_factor(rows), list(b))
            ref = np.linalg.solve(np.moveaxis(M, -1, 0), b.T[..., None])[..., 0].T
            np.testing.assert_allclose(np.stack(x), ref, rtol=1e-8, atol=1e-10)
        for p, q in ((4, 2), (8, 4)):
            A, B = RNG.standard_normal((30, p, q)), RNG.standard_normal((30, p, 3))
            ref = np.stack([np.linalg.lstsq(a, b, rcond=None)[0] for a, b in zip(A, B)])
            np.testing.assert_allclose(_linalg.lstsq(A, B), ref, rtol=1e-9, atol=1e-10)
        for p in (3, 5):
            S = RNG.standard_normal((30, p, p))
            S = S @ np.swapaxes(S, 1, 2)
            w, V = _linalg.symmetric_eigen(jnp.asarray(S), 8)
            np.testing.assert_allclose(
                np.sort(np.asarray(w), -1),
                np.linalg.eigvalsh(S),
                rtol=1e-10,
                atol=1e-10,
            )
            rebuilt = np.asarray(V) @ (np.asarray(w)[..., None] * np.swapaxes(V, 1, 2))
            np.testing.assert_allclose(rebuilt, S, atol=1e-10)
        for n in (2, 4):
            M = RNG.standard_normal((400, n, n)) - 0.4 * np.sqrt(n) * np.eye(n)
            expected = (np.linalg.eigvals(M).real < 0).all(-1)
            assert 0.1 < expected.mean() < 0.95
            np.testing.assert_array_equal(
                _linalg.routh_hurwitz(jnp.asarray(M)), expected
            )
        columns = RNG.standard_normal((20, 4, 1))
        columns[0] = 0.0
        for M in (columns, np.swapaxes(columns, 1, 2)):
            np.testing.assert_allclose(
                _linalg.pinv(jnp.asarray(M)), np.linalg.pinv(M), atol=1e-12
            )


@pytest.mark.parametrize("name", NAMES)
def test_lqr_stabilising_agrees_with_lqr_and_scipy(name):
    env = make(name)
    A, B = (np.asarray(v, np.float64) for v in linearize(env.system))
    faults = _faults(A.shape[0], 16)
    A_t, B_t = faults.F_A @ A, faults.F_B @ B
    K, S, E = lqr(A_t, B_t, env.Q, env.R)
    K2, S2, stabilising = lqr_stabilising(A_t, B_t, env.Q, env.R)
    np.testing.assert_array_equal(K, K2)
    np.testing.assert_array_equal(stabilising, np.all(np.real(E) < 0, -1))
    X = scipy.linalg.solve_continuous_are(A, B, env.Q, env.R)
    K_ref = np.linalg.solve(env.R, B.T @ X)
    np.testing.assert_allclose(lqr(A, B, env.Q, env.R)[0], K_ref, rtol=1e-5)

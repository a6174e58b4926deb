"""Systems, presets and rollouts against an independent NumPy implementation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from jax.test_util import check_grads
from numpy_reference import FIELDS, paper_episode

from jaxtransfer import Fault, linearize, make, no_fault
from jaxtransfer.control import linear_feedback
from jaxtransfer.env import EnvState, initial_states, reset, step
from jaxtransfer.rollout import diverged, episode_return, evaluate, rollout
from jaxtransfer.systems import NAMES, vector_field

RNG = np.random.default_rng(0)
jitted_step = jax.jit(step, static_argnums=0)


def random_fault(n, rng=RNG):
    return Fault(
        F_A=jnp.asarray(np.eye(n) + 0.3 * rng.normal(size=(n, n)), jnp.float32),
        F_B=jnp.asarray(np.eye(n) + 0.3 * rng.normal(size=(n, n)), jnp.float32),
    )


@pytest.mark.parametrize("name", NAMES)
def test_vector_field_matches_numpy(name):
    env = make(name)
    n = env.system.state_dim
    for _ in range(20):
        fault = random_fault(n)
        x = RNG.uniform(-1, 1, n).astype(np.float32)
        u = RNG.uniform(-1, 1, 1).astype(np.float32)
        ours = vector_field(env.system, env.system.nominal_params, fault, x, u)
        ref = FIELDS[name](x, u, np.asarray(fault.F_A), np.asarray(fault.F_B))
        np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_paper_step_matches_numpy_authors_env(name):
    """10 episodes x 150 steps of random actions, faulted, as gymnax tests (atol 1e-4)."""
    env = make(name, "paper")
    n = env.system.state_dim
    fault = env.paper_fault
    x0s = initial_states(env, 10, seed=0)
    for x0 in x0s:
        actions = RNG.uniform(-1, 1, (150, 1)).astype(np.float32)
        ref_x, ref_r, ref_done = paper_episode(
            name, np.asarray(x0), actions, np.asarray(fault.F_A), np.asarray(fault.F_B)
        )
        state = reset(env, x0)
        for t in range(150):
            state, r, done = jitted_step(
                env, env.system.nominal_params, fault, state, actions[t]
            )
            np.testing.assert_allclose(state.x, ref_x[t], rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(r, ref_r[t], rtol=1e-4, atol=1e-4)
            assert bool(done) == bool(ref_done[t]) or name != "cartpole"
            if ref_done[t]:
                break
        assert state.x.shape == (n,)


@pytest.mark.parametrize("name", ["temperature", "spring_mass"])
def test_clean_rk4_matches_exact_zero_order_hold(name):
    """For linear systems the clean step is the exact ZOH map to O(dt^5)."""
    env = make(name, "clean")
    A, B = (np.asarray(M, np.float64) for M in linearize(env.system))
    n = A.shape[0]
    C, D = np.eye(n), np.zeros((n, 1))
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, C, D), env.dt, method="zoh")
    for _ in range(10):
        x = RNG.uniform(-1, 1, n).astype(np.float32)
        u = RNG.uniform(-1, 1, 1).astype(np.float32)
        state, _, _ = step(
            env, env.system.nominal_params, no_fault(n), reset(env, x), u
        )
        np.testing.assert_allclose(state.x, Ad @ x + Bd @ u, rtol=1e-5, atol=1e-6)


def _linearisation_closed_forms():
    # The facts file's analytic linearisations about the origin.
    return {
        "temperature": ([[-0.1]], [[1.0]]),
        "spring_mass": ([[0, 1], [-20, -0.05]], [[0], [5]]),
        "pendulum": ([[0, 1], [-10, -0.2]], [[0], [10]]),
        "cartpole": (
            [[0, 1, 0, 0], [12, -0.1, 0, 0], [0, 0, 0, 1], [2, 0, 0, 0]],
            [[0], [2], [0], [2]],
        ),
    }


@pytest.mark.parametrize("name", NAMES)
def test_linearize_closed_form_and_fault(name):
    env = make(name)
    A_ref, B_ref = _linearisation_closed_forms()[name]
    A, B = linearize(env.system)
    np.testing.assert_allclose(A, A_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(B, B_ref, rtol=1e-6, atol=1e-6)
    fault = env.paper_fault
    A_t, B_t = linearize(env.system, fault=fault)
    np.testing.assert_allclose(A_t, np.asarray(fault.F_A) @ A_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(B_t, np.asarray(fault.F_B) @ B_ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_step_gradients_match_finite_differences(name):
    env = make(name, "clean")
    n = env.system.state_dim
    fault = random_fault(n)
    with jax.enable_x64(True):
        x = jnp.asarray(RNG.uniform(-0.1, 0.1, n))
        u = jnp.asarray(RNG.uniform(-0.5, 0.5, 1))
        to64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
        fault64 = jax.tree.map(to64, fault)

        @jax.jit
        def next_state(x, u):
            state = EnvState(x=x, f_prev=jnp.zeros_like(x))
            return step(env, env.system.nominal_params, fault64, state, u)[0].x

        check_grads(next_state, (x, u), order=1, modes=("fwd", "rev"), eps=1e-4)


def test_rollout_masks_after_termination():
    env = make("cartpole", "paper")
    fault = env.paper_fault
    pushing = lambda params, x: jnp.ones(1, jnp.float32)  # noqa: E731
    traj = rollout(env, pushing, None, fault, jnp.zeros(4, jnp.float32))
    steps = int(traj.valid.sum())
    assert 0 < steps < env.episode_length
    assert bool(traj.valid[:steps].all()) and not bool(traj.valid[steps:].any())
    assert float(traj.reward.sum()) == steps
    # The state freezes at the failing step.
    np.testing.assert_array_equal(
        traj.x_next[steps:],
        traj.x_next[steps - 1][None].repeat(env.episode_length - steps, 0),
    )


@pytest.mark.parametrize("name", NAMES)
def test_jit_vmap_over_faults_and_states_shapes(name):
    env = make(name, "clean")
    n = env.system.state_dim
    faults = jax.tree.map(lambda *a: jnp.stack(a), *[random_fault(n) for _ in range(3)])
    x0s = initial_states(env, 5, seed=1)
    K = jnp.zeros((1, n), jnp.float32)
    batched = jax.jit(
        jax.vmap(evaluate, in_axes=(None, None, None, 0, None)), static_argnums=(0, 1)
    )
    returns = batched(env, linear_feedback, K, faults, x0s)
    assert returns.shape == (3, 5)
    for i in range(3):
        fault_i = jax.tree.map(lambda a: a[i], faults)
        np.testing.assert_allclose(
            returns[i], evaluate(env, linear_feedback, K, fault_i, x0s), rtol=1e-5
        )


def test_no_recompilation_for_new_faults_of_same_shape():
    env = make("spring_mass")
    x0s = initial_states(env, 4)
    K = jnp.ones((1, 2), jnp.float32)
    evaluate(env, linear_feedback, K, random_fault(2), x0s)
    size = evaluate._cache_size()
    evaluate(env, linear_feedback, 2 * K, random_fault(2), x0s + 0.1)
    assert evaluate._cache_size() == size


def test_initial_states_are_the_authors_draws():
    env = make("spring_mass", "paper")
    rs = np.random.RandomState(0)
    expected = [rs.uniform([-1, -0.1], [1, 0.1]).astype(np.float32) for _ in range(10)]
    np.testing.assert_array_equal(initial_states(env, 10), np.array(expected))
    clean = initial_states(make("spring_mass", "clean"), 1000, seed=3)
    assert clean.dtype == jnp.float32
    assert float(clean[:, 0].min()) >= -1 and float(clean[:, 1].max()) <= 0.1


def test_unknown_names_raise():
    with pytest.raises(ValueError, match="unknown system 'pendulm'"):
        make("pendulm")
    with pytest.raises(ValueError, match="unknown preset 'exact'"):
        make("pendulum", "exact")


def test_unstable_fault_is_bounded_and_flagged():
    env = make("spring_mass", "clean")
    unstable = Fault(
        F_A=jnp.asarray([[1.0, 0.0], [0.0, -20.0]], jnp.float32),
        F_B=jnp.zeros((2, 2), jnp.float32),
    )
    zero = lambda params, x: jnp.zeros(1, jnp.float32)  # noqa: E731
    traj = rollout(env, zero, None, unstable, jnp.asarray([0.5, 0.0], jnp.float32))
    assert bool(diverged(env, traj))
    assert np.isfinite(float(traj.reward.sum()))
    assert float(jnp.abs(traj.x_next).max()) == env.state_bound
    calm = rollout(env, zero, None, no_fault(2), jnp.asarray([0.5, 0.0], jnp.float32))
    assert not bool(diverged(env, calm))


def test_a_nan_state_is_flagged_as_diverged():
    env = make("spring_mass", "clean")
    nan = lambda params, x: jnp.full(1, jnp.nan, jnp.float32)  # noqa: E731
    x0 = jnp.asarray([0.5, 0.0], jnp.float32)
    traj = rollout(env, nan, None, no_fault(2), x0)
    assert bool(jnp.isnan(traj.x_next).all()) and bool(diverged(env, traj))
    total, hit = episode_return(env, nan, None, no_fault(2), x0)
    assert bool(jnp.isnan(total)) and bool(hit)


def test_a_nan_state_ends_an_alive_episode():
    """The cart-pole scores 1 a step while the pole is up: a NaN state (an
    action that left the numbers) is a fall, not a pole kept up for the rest of the
    episode, in the episode's return as in a forecast's."""
    env = make("cartpole", "clean")
    nan_after_one = lambda params, x: jnp.where(  # noqa: E731
        jnp.abs(x[0]) > 0, jnp.full(1, jnp.nan), jnp.zeros(1)
    ).astype(jnp.float32)
    x0 = jnp.asarray([0.0, 0.01, 0.0, 0.0], jnp.float32)
    total, hit = episode_return(env, nan_after_one, None, no_fault(4), x0)
    assert bool(hit) and float(total) == 2.0
    _, _, terminated = step(
        env,
        env.system.nominal_params,
        no_fault(4),
        EnvState(x=jnp.full(4, jnp.nan), f_prev=jnp.zeros(4)),
        jnp.zeros(1, jnp.float32),
    )
    assert bool(terminated)

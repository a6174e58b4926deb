"""The presets' process and sensor noise: off by default, seeded, and where it enters."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxtransfer import make, no_fault, tasks
from jaxtransfer.adapters.gymnasium import GymnasiumEnv
from jaxtransfer.experiments import SweepConfig, run_sweep
from jaxtransfer.rollout import noise_keys, rollout

NOISY = tasks.PRESETS["noisy"]
PROCESS_ONLY = dataclasses.replace(NOISY, name="process_only", sensor_noise=0.0)
SENSOR_ONLY = dataclasses.replace(NOISY, name="sensor_only", process_noise=0.0)
X0 = jnp.array([0.5, -0.05], jnp.float32)


def zero_policy(params, x):
    del params
    return jnp.zeros(1, x.dtype)


def feedback(K, x):
    return -K @ x


def spring_rollouts(preset, keys, policy=zero_policy, params=None):
    env = make("spring_mass", preset)
    run = lambda key: rollout(env, policy, params, no_fault(2), X0, key=key)  # noqa: E731
    return jax.vmap(run)(keys)


def test_paper_and_clean_presets_are_noise_free_and_ignore_keys():
    for name in ("paper", "clean"):
        env = make("spring_mass", name)
        assert not env.noisy and noise_keys(env, 0, "evaluation", 3) is None
        with_key = rollout(
            env, zero_policy, None, no_fault(2), X0, key=jax.random.key(1)
        )
        without = rollout(env, zero_policy, None, no_fault(2), X0)
        np.testing.assert_array_equal(with_key.x_next, without.x_next)


def test_process_noise_has_the_stated_std_per_state():
    """One step from the same state under 4000 keys: the deviation from the clean
    step is N(0, diag(0.01 * half range)^2), independent across the two states."""
    keys = jax.random.split(jax.random.key(0), 4000)
    first = spring_rollouts(PROCESS_ONLY, keys).x_next[:, 0]
    clean = rollout(make("spring_mass", "clean"), zero_policy, None, no_fault(2), X0)
    deviation = np.asarray(first, np.float64) - np.asarray(clean.x_next[0], np.float64)
    expected = 0.01 * np.array([1.0, 0.1])  # half the initial ranges (+-1, +-0.1)
    np.testing.assert_allclose(deviation.std(0), expected, rtol=0.05)
    assert np.all(np.abs(deviation.mean(0)) < 4 * expected / np.sqrt(len(keys)))
    assert abs(np.corrcoef(deviation.T)[0, 1]) < 0.1


def test_sensor_noise_enters_the_measurements_only():
    """With sensor noise alone and a policy that ignores the state, the plant, the
    rewards and the returns are the clean ones; the recorded states are the clean
    states plus noise of the stated std, and each step's recorded next state is the
    next step's measurement."""
    keys = jax.random.split(jax.random.key(0), 30)
    noisy = spring_rollouts(SENSOR_ONLY, keys)
    clean = rollout(make("spring_mass", "clean"), zero_policy, None, no_fault(2), X0)
    for reward in np.asarray(noisy.reward):
        np.testing.assert_array_equal(reward, clean.reward)
    np.testing.assert_array_equal(noisy.x_next[:, :-1], noisy.x[:, 1:])
    error = np.asarray(noisy.x, np.float64) - np.asarray(clean.x, np.float64)
    error = error.reshape(-1, 2)
    np.testing.assert_allclose(error.std(0), 0.01 * np.array([1.0, 0.1]), rtol=0.05)


def test_a_feedback_policy_acts_on_the_measurement():
    """Sensor noise alone changes a feedback loop's true trajectory (the policy sees
    the noisy state), reproducibly for the same key."""
    K = jnp.array([[1.0, 0.5]], jnp.float32)
    keys = jax.random.split(jax.random.key(3), 2)
    runs = spring_rollouts(SENSOR_ONLY, keys[jnp.array([0, 0, 1])], feedback, K)
    np.testing.assert_array_equal(runs.u[0], runs.u[1])
    assert not np.array_equal(runs.u[0], runs.u[2])
    clean = rollout(make("spring_mass", "clean"), feedback, K, no_fault(2), X0)
    assert not np.allclose(runs.u[0], clean.u)


def test_noise_keys_differ_by_stream_fault_and_episode():
    env = make("spring_mass", NOISY)
    keys = [
        noise_keys(env, 0, stream, 4, index)
        for stream in ("evaluation", "buffer", "forecast")
        for index in (0, 1)
    ]
    data = np.concatenate([jax.random.key_data(k) for k in keys]).reshape(24, -1)
    assert len({tuple(row) for row in data}) == 24
    again = noise_keys(env, 0, "buffer", 4, 1)
    np.testing.assert_array_equal(
        jax.random.key_data(again), jax.random.key_data(keys[3])
    )


def test_a_noisy_rollout_without_a_key_fails_with_one_line():
    env = make("spring_mass", NOISY)
    with pytest.raises(ValueError, match="preset has noise: pass key="):
        rollout(env, zero_policy, None, no_fault(2), X0)


def test_bad_noise_settings_fail_with_one_line():
    with pytest.raises(ValueError, match="process_noise must be a number >= 0"):
        dataclasses.replace(NOISY, process_noise=-0.1)
    system, settings = make("spring_mass").system, tasks.settings("spring_mass")
    renamed = dataclasses.replace(system, name="spring_noise_scale_check")
    with pytest.raises(ValueError, match="noise_scale must be 2 finite numbers >= 0"):
        tasks.register(renamed, dataclasses.replace(settings, noise_scale=(1.0,)))
    assert "spring_noise_scale_check" not in tasks.names()


def test_code_that_does_not_model_noise_refuses_the_noisy_preset():
    with pytest.raises(ValueError, match="the ppo controller does not model"):
        SweepConfig(system="spring_mass", controller="ppo", preset="noisy")
    with pytest.raises(ValueError, match="the gymnasium adapter does not model"):
        GymnasiumEnv("spring_mass", preset="noisy")


def test_noisy_lqr_sweep_is_seeded(tmp_path):
    """A noisy sweep reruns bit for bit, and its noise reaches the results: the
    source's returns and the identified models differ from the clean sweep's."""
    arrays = {}
    for folder, preset in (("a", "noisy"), ("b", "noisy"), ("clean", "clean")):
        config = SweepConfig(
            system="spring_mass",
            controller="lqr",
            family="rotation_scale_random",
            faults=4,
            chunk_size=4,
            preset=preset,
            strategy="plain,selected",
            buffer_episodes=1,
        )
        run_sweep(config, tmp_path / folder, progress_fn=None)
        arrays[folder] = np.load(tmp_path / folder / "spring_mass/lqr/arrays.npz")
    a, b, clean = arrays["a"], arrays["b"], arrays["clean"]
    for name in a.files:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    for name in ("returns_source", "identified_A_t", "forecast_source"):
        assert np.all(np.isfinite(a[name])), name
        assert not np.allclose(a[name], clean[name]), name

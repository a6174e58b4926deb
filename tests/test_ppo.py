"""PPO: GAE and the loss against independent references, a tiny learning run, seeds,
and the frozen / learned transform."""

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxtransfer import linearize, no_fault
from jaxtransfer.env import initial_states
from jaxtransfer.plotting import plot_learning_curves
from jaxtransfer.rl import (
    PolicyParams,
    PPOConfig,
    TrainResult,
    compute_gae,
    config_networks,
    gaussian_entropy,
    gaussian_log_prob,
    make_train,
    ppo_loss,
    sb3_config,
)
from jaxtransfer.rl.policies import Networks
from jaxtransfer.rl.ppo import EPISODE_WINDOW, EpisodeStats, _record_episodes
from jaxtransfer.rl.shuffle import permutation, stable_argsort_u32
from jaxtransfer.rollout import episode_returns
from jaxtransfer.tables.render import rl_cell
from jaxtransfer.transform import Transform, transform_from_fault

SEEDS = 3


def sb3_gae(rewards, values, next_values, termination, truncation, gamma, lam):
    """SB3's ``compute_returns_and_advantage`` loop, with SB3's time-limit fix: a
    truncated step gets ``r += gamma V(terminal obs)`` and is then treated as done."""
    T = len(rewards)
    done = np.maximum(termination, truncation)
    rewards = rewards + gamma * truncation * next_values
    advantages = np.zeros(T, np.float32)
    last = np.float32(0.0)
    for t in reversed(range(T)):
        if t == T - 1:
            non_terminal, next_value = 1.0 - done[t], next_values[t]
        else:
            non_terminal, next_value = 1.0 - done[t], values[t + 1]
        delta = rewards[t] + gamma * next_value * non_terminal - values[t]
        last = delta + gamma * lam * non_terminal * last
        advantages[t] = last
    return advantages, advantages + values


@pytest.mark.parametrize("gamma, lam", [(0.99, 0.95), (0.0, 0.95), (0.9, 1.0)])
def test_compute_gae_matches_sb3_loop(gamma, lam):
    rng = np.random.default_rng(0)
    T = 64
    rewards = rng.normal(size=T).astype(np.float32)
    values = rng.normal(size=T).astype(np.float32)
    termination = np.zeros(T, np.float32)
    truncation = np.zeros(T, np.float32)
    termination[[9, 30]] = 1.0
    truncation[[20, 47]] = 1.0
    done = np.maximum(termination, truncation)
    # Within an episode the successor is the next row's state; after an end, its own.
    next_values = np.append(values[1:], rng.normal()).astype(np.float32)
    next_values[done == 1] = rng.normal(size=int(done.sum()))
    adv, ret = compute_gae(
        jnp.asarray(truncation),
        jnp.asarray(termination),
        jnp.asarray(rewards),
        jnp.asarray(values),
        jnp.asarray(next_values),
        discount=gamma,
        lambda_=lam,
    )
    ref_adv, ref_ret = sb3_gae(
        rewards, values, next_values, termination, truncation, gamma, lam
    )
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-6, atol=1e-6)
    if gamma == 0.0:  # a contextual bandit: A = r - V exactly
        np.testing.assert_array_equal(adv, rewards - values)


def test_compute_gae_truncation_bootstraps_termination_does_not():
    # One step, gamma = 0.5, r = 1, V(x) = 0, V(x') = 2:
    # truncated: A = 1 + 0.5 * 2 - 0 = 2; terminated: A = 1.
    one = jnp.ones(1)
    zero = jnp.zeros(1)
    trunc, _ = compute_gae(one, zero, one, zero, 2 * one, discount=0.5, lambda_=0.95)
    term, _ = compute_gae(zero, one, one, zero, 2 * one, discount=0.5, lambda_=0.95)
    assert float(trunc[0]) == 2.0
    assert float(term[0]) == 1.0


def test_ppo_loss_hand_worked():
    # Two samples; advantages [1, -1] normalise to [1, -1]/sqrt(2) (torch std, ddof=1).
    # Ratios exp(log_prob - old) = [1.5, 0.5], clipped to [1.2, 0.8]:
    #   sample 1: min(1.5, 1.2)/sqrt2 = 1.2/sqrt2; sample 2: min(-0.5, -0.8)/sqrt2.
    #   policy loss = -(1.2 - 0.8)/(2 sqrt2) = -0.141421.
    # Values [0.5, 2] against returns [1, 1]: mean squared error (0.25 + 1)/2 = 0.625.
    # Loss = -0.141421 + 0.5 * 0.625 = 0.171079; both ratios are clipped.
    # approx_kl = mean((r - 1) - log r) = ((0.5 - ln 1.5) + (-0.5 - ln 0.5))/2.
    old = jnp.zeros(2)
    log_prob = jnp.log(jnp.array([1.5, 0.5]))
    loss, info = ppo_loss(
        log_prob,
        old,
        jnp.array([1.0, -1.0]),
        jnp.array([0.5, 2.0]),
        jnp.array([1.0, 1.0]),
        jnp.array(0.7),
        clip_range=0.2,
        vf_coef=0.5,
        ent_coef=0.0,
    )
    np.testing.assert_allclose(info.policy_loss, -0.4 / (2 * np.sqrt(2)), rtol=1e-6)
    np.testing.assert_allclose(info.value_loss, 0.625, rtol=1e-6)
    np.testing.assert_allclose(loss, 0.5 * 0.625 - 0.4 / (2 * np.sqrt(2)), rtol=1e-6)
    np.testing.assert_allclose(info.entropy_loss, -0.7, rtol=1e-6)
    np.testing.assert_allclose(info.clip_fraction, 1.0)
    kl = ((0.5 - np.log(1.5)) + (-0.5 - np.log(0.5))) / 2
    np.testing.assert_allclose(info.approx_kl, kl, rtol=1e-5)
    # Inside the clip range the gradient is -A_norm * ratio / B per sample.
    grad = jax.grad(
        lambda lp: ppo_loss(
            lp,
            old,
            jnp.array([1.0, -1.0]),
            jnp.zeros(2),
            jnp.zeros(2),
            0.0,
            clip_range=0.2,
            vf_coef=0.5,
            ent_coef=0.0,
        )[0]
    )(jnp.log(jnp.array([1.1, 0.9])))
    np.testing.assert_allclose(
        grad, [-1.1 / (2 * np.sqrt(2)), 0.9 / (2 * np.sqrt(2))], rtol=1e-5
    )


def test_gaussian_against_scipy():
    mean = jnp.array([[0.3, -1.0], [2.0, 0.5]])
    log_std = jnp.array([0.2, -0.7])
    action = jnp.array([[0.1, 0.4], [-1.0, 0.5]])
    scale = np.exp(np.asarray(log_std))
    expected = stats.norm.logpdf(action, mean, scale).sum(axis=-1)
    np.testing.assert_allclose(
        gaussian_log_prob(mean, log_std, action), expected, rtol=1e-6
    )
    np.testing.assert_allclose(
        gaussian_entropy(log_std), stats.norm.entropy(scale=scale).sum(), rtol=1e-6
    )


def test_mean_applies_transform():
    networks = config_networks(PPOConfig(system="spring_mass"))
    params = networks.init(jax.random.key(0))
    x = jnp.array([[0.3, -0.2], [1.0, 0.5]])
    plain = networks.mean(params, x)
    S, M = jnp.array([[2.0, -1.0]]), jnp.array([[-3.0]])
    moved = networks.mean(params.replace(transform=Transform(S=S, M=M)), x)
    np.testing.assert_allclose(moved, x @ S.T + plain @ M.T, rtol=1e-6)
    # SB3 init: small policy head, log_std 0, plain transform.
    assert float(jnp.abs(plain).max()) < 0.1
    np.testing.assert_array_equal(params.log_std, [0.0])


def test_permutation_is_jax_random_permutation():
    # Bit for bit, over sizes with 1, 2 and 3 sort rounds (and the argsort fallback).
    for size in (1, 2, 7, 64, 2048, 4000, 70_000):
        for seed in range(5):
            key = jax.random.key(seed)
            ours, theirs = permutation(key, size), jax.random.permutation(key, size)
            assert ours.dtype == theirs.dtype
            np.testing.assert_array_equal(ours, theirs)
    keys = jax.random.split(jax.random.key(9), 6)
    np.testing.assert_array_equal(
        jax.jit(jax.vmap(lambda k: permutation(k, 2048)))(keys),
        jax.vmap(lambda k: jax.random.permutation(k, 2048))(keys),
    )


@pytest.mark.parametrize("size", [3, 64, 2048])
@pytest.mark.parametrize("high", [2, 4096, 2**32])
def test_stable_argsort_u32_with_ties(size, high):
    # Few distinct values (many ties, in the low and in the high digit) and 32 bits.
    rng = np.random.default_rng(size)
    keys = rng.integers(0, high, (4, size), dtype=np.uint64).astype(np.uint32)
    if high == 4096:  # ties in the high digit only: equal high bits, any low bits
        keys = (keys << np.uint32(20)) | rng.integers(0, 3, keys.shape).astype(
            np.uint32
        )
    np.testing.assert_array_equal(
        jax.jit(stable_argsort_u32)(jnp.asarray(keys)),
        np.argsort(keys, axis=-1, kind="stable"),
    )


def test_record_episodes_several_envs_against_a_deque():
    # SB3's ep_info_buffer: a deque of the last 100 returns, environments in order.
    rng = np.random.default_rng(0)
    envs = 150  # more ends in one step than the window holds
    stats = EpisodeStats(
        returns=jnp.zeros(EPISODE_WINDOW),
        count=jnp.zeros((), jnp.int32),
        current=jnp.zeros(envs),
    )
    buffer = []
    for _ in range(6):
        done = rng.random(envs) < 0.5
        ret = rng.normal(size=envs).astype(np.float32)
        stats = _record_episodes(stats, jnp.asarray(done), jnp.asarray(ret))
        buffer = (buffer + list(ret[done]))[-EPISODE_WINDOW:]
        assert int(stats.count) >= len(buffer)
        window = min(int(stats.count), EPISODE_WINDOW)
        np.testing.assert_allclose(
            np.sort(np.asarray(stats.returns)[:window]), np.sort(buffer), rtol=0
        )
        np.testing.assert_array_equal(stats.current, np.where(done, 0.0, ret))


def test_num_envs_trains_several_environments_per_run():
    config = dataclasses.replace(TINY, n_steps=500, num_envs=4)
    assert config.rollout_size == 2000 and config.num_minibatches == 10
    assert config.num_updates == TINY.num_updates
    np.testing.assert_array_equal(config.timesteps, TINY.timesteps)
    networks = config_networks(config)
    keys = jax.random.split(jax.random.key(1), 2)
    init = jax.vmap(networks.init)(keys)
    result = jax.jit(jax.vmap(make_train(config), in_axes=(0, None, 0)))(
        keys, no_fault(1), init
    )
    # Each environment ends a 2001-step episode every 2001 of its own steps.
    np.testing.assert_array_equal(
        result.metrics.episodes[0], 4 * (config.n_steps * np.arange(1, 31) // 2001)
    )
    x0s = initial_states(config.env, config.env.eval_episodes, 0)
    returns = jax.vmap(
        lambda p: episode_returns(config.env, networks.mean, p, no_fault(1), x0s).mean()
    )(result.params)
    assert np.all(np.asarray(returns) > -1000), returns  # as the one-env TINY run


def test_config_validation():
    with pytest.raises(ValueError, match="n_steps .* multiple of batch_size"):
        PPOConfig(system="temperature", n_steps=1000, batch_size=300)
    with pytest.raises(ValueError, match="num_envs"):
        PPOConfig(system="temperature", num_envs=0)
    with pytest.raises(ValueError, match="n_steps \\* num_envs"):
        PPOConfig(system="temperature", n_steps=100, batch_size=200, num_envs=3)
    assert PPOConfig(system="temperature", n_steps=100, batch_size=200, num_envs=4)
    with pytest.raises(ValueError, match="system"):
        PPOConfig(system="rocket")
    with pytest.raises(ValueError, match="gamma"):
        PPOConfig(system="temperature", gamma=1.5)
    with pytest.raises(ValueError, match="hidden_sizes"):
        PPOConfig(system="temperature", hidden_sizes=())
    with pytest.raises(ValueError, match="budget_scale"):
        sb3_config("temperature", budget_scale=0.0)
    with pytest.raises(TypeError):
        PPOConfig(system="temperature", learning_rte=1e-3)
    spring = sb3_config("spring_mass")
    assert spring.num_updates == 49  # SB3 rounds 100k steps up to whole rollouts
    assert spring.num_minibatches == 32
    assert sb3_config("temperature", budget_scale=0.05).num_updates == 3
    assert not spring.time_limit_bootstraps
    assert sb3_config("spring_mass", "clean").time_limit_bootstraps


# A tiny budget on temperature (paper preset, gamma = 0): 30 rollouts of 2000 steps.
TINY = PPOConfig(
    system="temperature",
    total_timesteps=60_000,
    learning_rate=5e-3,
    n_steps=2000,
    batch_size=200,
    n_epochs=10,
    gamma=0.0,
)


class Tiny(NamedTuple):
    networks: Networks
    train: Callable
    evaluate: Callable
    keys: jax.Array
    init: PolicyParams
    result: TrainResult


@pytest.fixture(scope="module")
def tiny() -> Tiny:
    """``SEEDS`` vmapped runs of ``TINY`` on ``P_s``, and a jitted evaluator."""
    networks = config_networks(TINY)
    env = TINY.env
    x0s = initial_states(env, env.eval_episodes, 0)
    evaluate = jax.jit(
        jax.vmap(
            lambda p, fault: episode_returns(env, networks.mean, p, fault, x0s).mean(),
            in_axes=(0, None),
        )
    )
    train = jax.jit(jax.vmap(make_train(TINY), in_axes=(0, None, 0)))
    keys = jax.random.split(jax.random.key(1), SEEDS)
    init = jax.vmap(networks.init)(keys)
    return Tiny(networks, train, evaluate, keys, init, train(keys, no_fault(1), init))


def test_tiny_learning_run_on_temperature(tiny):
    untrained = np.asarray(tiny.evaluate(tiny.init, no_fault(1)))
    trained = np.asarray(tiny.evaluate(tiny.result.params, no_fault(1)))
    # The untrained mean is ~0 (head gain 0.01), so x decays at a = -0.1 alone: about
    # -2330 on the 10 evaluation states. Full saturation u = -sign(x) (the optimum
    # under |u| <= 1, which the authors' 200k-step budget reaches) scores -452. A
    # policy must close over 70% of that gap to clear -1000 (6 seeds of this config
    # scored -452 to -563; 20k steps do not make it reliably).
    assert np.all(untrained < -2000)
    assert np.all(trained > -1000), trained
    # SB3 Monitor bookkeeping: 2001-step episodes end in rollouts 2, 3, 4, 6, ...
    episodes = np.asarray(tiny.result.metrics.episodes[0])
    np.testing.assert_array_equal(episodes, (TINY.timesteps // 2001))
    ep_rew_mean = np.asarray(tiny.result.metrics.ep_rew_mean)
    assert np.all(np.isnan(ep_rew_mean[:, 0]))
    assert np.all(np.isfinite(ep_rew_mean[:, 1:]))


def test_seeds_distinct_and_reproducible(tiny):
    actor = jax.tree.leaves(tiny.result.params.actor)[0]
    for i in range(SEEDS):
        for j in range(i):
            assert not np.allclose(actor[i], actor[j])
    again = tiny.train(tiny.keys, no_fault(1), tiny.init)
    leaves = zip(jax.tree.leaves(tiny.result), jax.tree.leaves(again), strict=True)
    for a, b in leaves:
        np.testing.assert_array_equal(a, b)


def test_transform_frozen_for_pi_t_minus_and_learned_for_pi_t_plus(tiny):
    source = tiny.result
    fault = TINY.env.paper_fault
    A_s, B_s = linearize(TINY.env.system)
    known = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)  # S = 0.1, M = -2
    pi_t = source.params.replace(
        transform=jax.tree.map(lambda a: jnp.broadcast_to(a, (SEEDS, *a.shape)), known)
    )
    short = dataclasses.replace(TINY, total_timesteps=4000, learn_transform=True)
    train_learned = jax.jit(jax.vmap(make_train(short), in_axes=(0, None, 0)))
    minus = tiny.train(tiny.keys, fault, pi_t).params
    plus = train_learned(tiny.keys, fault, pi_t).params
    for name in ("S", "M"):
        start = np.asarray(getattr(pi_t.transform, name))
        np.testing.assert_array_equal(getattr(minus.transform, name), start)
        assert np.all(np.abs(np.asarray(getattr(plus.transform, name)) - start) > 1e-5)
    # The networks train under both.
    for tuned in (minus, plus):
        assert not np.allclose(tuned.log_std, pi_t.log_std)
    # The transform is the jump-start on P_t: pi_s reverses the faulted heater.
    jump = tiny.evaluate(pi_t, fault) - tiny.evaluate(source.params, fault)
    assert np.all(np.asarray(jump) > 0)


def test_rl_cell_and_plot(tmp_path):
    returns = np.array([[1.0, 3.0], [5.0, 7.0]])
    c = rl_cell(returns)
    assert c["seed_means"] == [2.0, 6.0]
    assert c["mean"] == 4.0 and c["seed_std"] == 2.0 and c["episode_std"] == [1.0, 1.0]
    U, S = 4, 3
    steps = 100 * np.arange(1, U + 1)
    curve = np.tile(np.linspace(-10.0, -1.0, U), (S, 1))
    curve[:, 0] = np.nan
    arrays = {
        f"temperature__{name}": curve
        for name in ("source", "pi_s_star", "known_pi_t_minus", "known_pi_t_plus")
    }
    arrays.update(
        temperature__timesteps=steps,
        temperature__known_pi_t=np.full(S, -2.0),
        temperature__pi_s_on_Pt=np.full(S, -9.0),
    )
    npz = tmp_path / "curves.npz"
    np.savez(npz, **arrays)
    png = tmp_path / "curves.png"
    plot_learning_curves(npz, png, "known")
    assert png.stat().st_size > 10_000
    with pytest.raises(ValueError, match="identified"):
        plot_learning_curves(npz, tmp_path / "x.png", "identified")
    with pytest.raises(ValueError, match="variant"):
        plot_learning_curves(npz, tmp_path / "x.png", "neither")

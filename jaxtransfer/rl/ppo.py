r"""Minimal PPO in the PureJaxRL shape, on Stable-Baselines3 1.6/1.7 defaults.

``make_train(config)`` returns ``train(key, fault, init_params)``, one pure function
jitted whole: an outer ``lax.scan`` over updates, each collecting ``n_steps``
transitions from ONE environment (episodes span rollouts, with auto-reset; or from
each of ``num_envs`` environments stepped together) and then running ``n_epochs``
passes of shuffled minibatches. As SB3 ran it for the authors:
actions are sampled from the Gaussian and clipped to ``[-1, 1]`` for the environment
(the log-probability is that of the unclipped sample); advantages are GAE(lambda)
normalised per minibatch; the loss is

.. math::  L = -\mathrm{mean}\,\min(\rho A, \mathrm{clip}(\rho, 1 \pm \epsilon) A)
           + c_v\,\mathrm{mean}(R - V)^2 - c_e\,\mathrm{mean}\,H,

with no value clipping; gradients are clipped to global norm ``max_grad_norm`` and
applied by Adam (``eps = 1e-5``, constant learning rate).

Episode ends: in the ``paper`` preset the authors' environments had no ``TimeLimit``
wrapper, so SB3 treated the fixed-length end as terminal (no bootstrap); in the
``clean`` preset it is a truncation that bootstraps from the value of the true final
state. Cart-pole failures are terminal in both.

One concept, the algorithm, in one module as PureJaxRL keeps it (~450 lines): its
containers, :func:`compute_gae`, :func:`ppo_loss`, the optimiser, and the
:func:`make_env_step` and :func:`make_sgd_step` factories that :func:`make_train`
composes; the settings are in :mod:`jaxtransfer.rl.config`, the minibatch shuffle in
:mod:`jaxtransfer.rl.shuffle`.
"""

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxtransfer.env import EnvState, reset, sample_initial_states, step
from jaxtransfer.faults import Fault
from jaxtransfer.rl.config import PPOConfig, config_networks
from jaxtransfer.rl.policies import (
    Networks,
    PolicyParams,
    gaussian_entropy,
    gaussian_log_prob,
)
from jaxtransfer.rl.shuffle import permutation
from jaxtransfer.transform import Transform

EPISODE_WINDOW = 100
"""Finished episodes averaged into ``ep_rew_mean`` (SB3's ``ep_info_buffer`` length)."""


class Transition(NamedTuple):
    """A rollout of ``T = n_steps`` transitions.

    Attributes:
        obs: ``(T, n)`` state before the step.
        action: ``(T, m)`` the unclipped Gaussian sample.
        log_prob: ``(T,)`` its log-probability under the rollout policy.
        reward: ``(T,)``.
        next_obs: ``(T, n)`` the true successor state (before any reset).
        termination: ``(T,)`` float, 1 where the episode ended without bootstrap.
        truncation: ``(T,)`` float, 1 where it was cut by the time limit and
            bootstraps.
    """

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    termination: jax.Array
    truncation: jax.Array


class LossInfo(NamedTuple):
    """SB3's logged loss terms (scalars)."""

    policy_loss: jax.Array
    value_loss: jax.Array
    entropy_loss: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array


class EpisodeStats(NamedTuple):
    """SB3 ``Monitor`` bookkeeping.

    Attributes:
        returns: ``(EPISODE_WINDOW,)`` ring buffer of finished episodes' returns.
        count: episodes finished so far (int32).
        current: undiscounted return of the running episode so far.
    """

    returns: jax.Array
    count: jax.Array
    current: jax.Array


class RunnerState(NamedTuple):
    """Carry of the update loop."""

    params: PolicyParams
    opt_state: optax.OptState
    env_state: EnvState
    episode_step: jax.Array
    stats: EpisodeStats
    key: jax.Array


class TrainMetrics(NamedTuple):
    """Per-update logs, each ``(num_updates,)``.

    Attributes:
        ep_rew_mean: mean return of the last (up to) 100 finished episodes after the
            rollout, as SB3 logs ``rollout/ep_rew_mean``; NaN before the first ends.
        episodes: finished episodes so far.
        policy_loss, value_loss, entropy_loss, approx_kl, clip_fraction: means over
            all minibatches of the update.
        eval_return: the deterministic evaluation of the updated policy (``make_train``'s
            ``evaluate``), NaN without one; its environment steps are not training
            steps and do not count toward the budget.
    """

    ep_rew_mean: jax.Array
    episodes: jax.Array
    policy_loss: jax.Array
    value_loss: jax.Array
    entropy_loss: jax.Array
    approx_kl: jax.Array
    clip_fraction: jax.Array
    eval_return: jax.Array


class TrainResult(NamedTuple):
    """Attributes: ``params``, the trained :class:`PolicyParams`; ``metrics``."""

    params: PolicyParams
    metrics: TrainMetrics


def compute_gae(
    truncation: jax.Array,
    termination: jax.Array,
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    *,
    discount: float,
    lambda_: float,
) -> tuple[jax.Array, jax.Array]:
    r"""Generalised advantage estimates over a rollout that may span episodes.

    .. math::  \delta_t = r_t + \gamma (1 - \mathrm{term}_t) V(x'_t) - V(x_t),

    .. math::  A_t = \delta_t + \gamma \lambda (1 - \mathrm{term}_t)
               (1 - \mathrm{trunc}_t) A_{t+1},

    with ``A_T = 0``: a truncated step still bootstraps from ``V(x'_t)``, the value of
    its true successor, but neither end carries the trace across episodes.

    Args:
        truncation: ``(T, ...)`` float, 1 where the episode was cut after step t.
        termination: ``(T, ...)`` float, 1 where it ended for good after step t.
        rewards: ``(T, ...)``. values: ``(T, ...)``, ``V(x_t)``.
        next_values: ``(T, ...)``, ``V(x'_t)`` of the successor state before reset.
        discount: ``gamma``. lambda_: the GAE ``lambda``.

    Returns:
        ``(advantages, returns)``, both ``(T, ...)``, with ``returns = advantages +
        values`` (the value targets).
    """
    not_terminal = 1.0 - termination
    deltas = rewards + discount * not_terminal * next_values - values
    carry_on = discount * lambda_ * not_terminal * (1.0 - truncation)

    def backward(advantage, inputs):
        delta, factor = inputs
        advantage = delta + factor * advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(deltas[0]), (deltas, carry_on), reverse=True
    )
    return advantages, advantages + values


def ppo_loss(
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    returns: jax.Array,
    entropy: jax.Array,
    *,
    clip_range: float,
    vf_coef: float,
    ent_coef: float,
) -> tuple[jax.Array, LossInfo]:
    """SB3's PPO loss on one minibatch of ``B >= 2`` samples.

    Advantages are normalised here, ``(A - mean) / (std + 1e-8)`` with torch's
    unbiased ``std``; the value loss is ``mean((returns - values)^2)`` (unclipped).

    Args:
        log_prob: ``(B,)`` under the current policy. old_log_prob: ``(B,)`` under the
            rollout policy. advantages: ``(B,)``. values: ``(B,)`` current ``V(x)``.
        returns: ``(B,)`` value targets. entropy: ``(B,)`` or scalar.
        clip_range: ``epsilon``. vf_coef: ``c_v``. ent_coef: ``c_e``.

    Returns:
        ``(loss, LossInfo)``.
    """
    advantages = (advantages - advantages.mean()) / (advantages.std(ddof=1) + 1e-8)
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    clipped = jnp.clip(ratio, 1.0 - clip_range, 1.0 + clip_range)
    policy_loss = -jnp.minimum(advantages * ratio, advantages * clipped).mean()
    value_loss = jnp.mean((returns - values) ** 2)
    entropy_loss = -jnp.mean(entropy)
    loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
    info = LossInfo(
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy_loss=entropy_loss,
        approx_kl=jnp.mean((ratio - 1.0) - log_ratio),
        clip_fraction=jnp.mean((jnp.abs(ratio - 1.0) > clip_range).astype(ratio.dtype)),
    )
    return loss, info


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Global-norm clip then Adam; ``S, M`` get zero updates unless ``learn_transform``.

    The frozen leaves are left out of the clipping norm, as they are not parameters of
    the authors' ``pi_t^-``.
    """
    tx = optax.chain(
        optax.clip_by_global_norm(config.max_grad_norm),
        optax.adam(config.learning_rate, eps=config.adam_eps),
    )
    if config.learn_transform:
        return tx

    def labels(params: PolicyParams) -> PolicyParams:
        train = lambda tree: jax.tree.map(lambda _: "train", tree)
        return PolicyParams(
            actor=train(params.actor),
            critic=train(params.critic),
            log_std="train",
            transform=Transform(S="frozen", M="frozen"),
        )

    return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, labels)


class RolloutCarry(NamedTuple):
    """Carry of the environment-step loop of one rollout.

    Attributes:
        params: the (fixed) policy collecting the rollout.
        env_state: the simulator state. episode_step: int32 steps into the episode.
        stats: the ``Monitor`` bookkeeping. key: the rollout's key.
    """

    params: PolicyParams
    env_state: EnvState
    episode_step: jax.Array
    stats: EpisodeStats
    key: jax.Array


def _record_episodes(
    stats: EpisodeStats, done: jax.Array, episode_return: jax.Array
) -> EpisodeStats:
    """``stats`` after the episodes where ``done`` (``(E,)``, or a scalar for one
    environment) ended with ``episode_return``, written into the window in
    environment order (of more than :data:`EPISODE_WINDOW` at once, the last)."""
    if done.ndim == 0:
        slot = stats.count % EPISODE_WINDOW
        return EpisodeStats(
            returns=stats.returns.at[slot].set(
                jnp.where(done, episode_return, stats.returns[slot])
            ),
            count=stats.count + done.astype(jnp.int32),
            current=jnp.where(done, 0.0, episode_return),
        )
    rank = jnp.cumsum(done.astype(jnp.int32))  # 1-based among this step's ends
    ended = rank[-1]
    kept = done & (rank > ended - EPISODE_WINDOW)
    slot = jnp.where(kept, (stats.count + rank - 1) % EPISODE_WINDOW, EPISODE_WINDOW)
    return EpisodeStats(
        returns=stats.returns.at[slot].set(episode_return, mode="drop"),
        count=stats.count + ended,
        current=jnp.where(done, 0.0, episode_return),
    )


def make_env_step(
    config: PPOConfig, networks: Networks, fault: Fault
) -> Callable[[RolloutCarry, None], tuple[RolloutCarry, Transition]]:
    """``env_step(carry, _) -> (carry, Transition)``: one step of rollout collection.

    The policy samples ``a ~ N(mu(x), exp(log_std)^2)``, the env steps on
    ``clip(a)`` under ``fault``, and a finished episode (failure or time limit) is
    recorded in the ``Monitor`` stats and reset from ``U(x0_low, x0_high)``. Meant
    for ``lax.scan(env_step, carry, length=n_steps)``. With ``config.num_envs = E >
    1`` the carry's states, ``episode_step`` and ``stats.current`` have a leading
    ``(E,)`` axis, as does every field of the :class:`Transition`, and all ``E``
    environments step together (one batched policy call per step).
    """
    env = config.env
    params_env = env.system.nominal_params
    bootstraps = config.time_limit_bootstraps
    batched = config.num_envs > 1
    physics = lambda state, u: step(env, params_env, fault, state, u)  # noqa: E731
    if batched:
        physics = jax.vmap(physics)
    shape = (config.num_envs,) if batched else ()

    def env_step(carry: RolloutCarry, _) -> tuple[RolloutCarry, Transition]:
        params, env_state, episode_step, stats, key = carry
        key, key_action, key_reset = jax.random.split(key, 3)
        obs = env_state.x
        mean = networks.mean(params, obs)
        noise = jax.random.normal(key_action, mean.shape, mean.dtype)
        std = jnp.broadcast_to(jnp.exp(params.log_std), mean.shape)
        action = mean + std * noise
        u = jnp.clip(action, -env.action_limit, env.action_limit)
        next_state, reward, failed = physics(env_state, u)
        episode_step = episode_step + 1
        time_up = episode_step >= env.episode_length
        done = failed | time_up
        if bootstraps:
            termination, truncation = failed, time_up & ~failed
        else:
            termination, truncation = done, jnp.zeros_like(done)
        stats = _record_episodes(stats, done, stats.current + reward)
        fresh = reset(env, sample_initial_states(env, key_reset, shape))
        where_done = lambda a, b: jnp.where(  # noqa: E731
            done.reshape(done.shape + (1,) * (a.ndim - done.ndim)), a, b
        )
        env_state = jax.tree.map(where_done, fresh, next_state)
        episode_step = jnp.where(done, 0, episode_step)
        transition = Transition(
            obs=obs,
            action=action,
            log_prob=gaussian_log_prob(mean, params.log_std, action),
            reward=reward,
            next_obs=next_state.x,
            termination=termination.astype(jnp.float32),
            truncation=truncation.astype(jnp.float32),
        )
        return RolloutCarry(params, env_state, episode_step, stats, key), transition

    return env_step


Minibatch = tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]
"""``(obs: (B, n), action: (B, m), old_log_prob: (B,), advantages: (B,), returns:
(B,))``."""


def make_sgd_step(
    config: PPOConfig, networks: Networks, tx: optax.GradientTransformation
) -> Callable[[tuple, Minibatch], tuple[tuple, LossInfo]]:
    """``sgd_step((params, opt_state), minibatch) -> ((params, opt_state), LossInfo)``.

    One gradient step of :func:`ppo_loss` on a :data:`Minibatch`, through ``tx``
    (:func:`make_optimizer`). Meant for ``lax.scan`` over minibatches.
    """

    def minibatch_loss(params: PolicyParams, batch: Minibatch):
        obs, action, old_log_prob, advantages, returns = batch
        log_prob = gaussian_log_prob(networks.mean(params, obs), params.log_std, action)
        return ppo_loss(
            log_prob,
            old_log_prob,
            advantages,
            networks.value(params, obs),
            returns,
            gaussian_entropy(params.log_std),
            clip_range=config.clip_range,
            vf_coef=config.vf_coef,
            ent_coef=config.ent_coef,
        )

    grad_fn = jax.value_and_grad(minibatch_loss, has_aux=True)

    def sgd_step(carry, batch: Minibatch):
        params, opt_state = carry
        (_, info), grads = grad_fn(params, batch)
        # optax's Adam bias correction computes float ** int32 (the step count),
        # which the test suite's strict dtype promotion would reject.
        with jax.numpy_dtype_promotion("standard"):
            updates, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), info

    return sgd_step


def make_train(
    config: PPOConfig,
    *,
    evaluate: Callable[[PolicyParams, Fault], jax.Array] | None = None,
    progress: Callable[[jax.Array], None] | None = None,
) -> Callable[[jax.Array, Fault, PolicyParams], TrainResult]:
    """``train(key, fault, init_params) -> TrainResult``, jitted whole.

    ``evaluate(params, fault) -> ()``, if given, evaluates the policy after every
    update (``TrainMetrics.eval_return``); ``progress(update)`` is called from inside
    the compiled loop after every update (``jax.debug.callback``; for logging only).

    ``train`` runs :attr:`PPOConfig.num_updates` rollout-and-update rounds on the
    system under ``fault`` (``Fault(F_A: (n, n), F_B: (n, n))``), from ``init_params``
    (a fresh :class:`PolicyParams` or one to fine-tune) with a fresh Adam state: each
    round scans :func:`make_env_step` for ``n_steps`` (on ``num_envs`` environments
    at once: :attr:`PPOConfig.rollout_size` transitions), computes GAE, and scans
    :func:`make_sgd_step` over ``n_epochs`` of shuffled minibatches (each epoch's
    order is :func:`permutation`, i.e. ``jax.random.permutation``). Training episodes
    start from ``U(x0_low, x0_high)`` drawn from ``key``. Everything but ``config`` is
    an argument, so ``jax.vmap(train, in_axes=(0, None, 0))`` runs seeds (and
    ``in_axes=(None, 0, None)`` faults) in one program.
    """
    env = config.env
    networks = config_networks(config)
    tx = make_optimizer(config)
    n_steps, batch_size = config.n_steps, config.batch_size
    size, num_envs = config.rollout_size, config.num_envs
    shape = (num_envs,) if num_envs > 1 else ()
    sgd_step = make_sgd_step(config, networks, tx)

    def train(key: jax.Array, fault: Fault, init_params: PolicyParams) -> TrainResult:
        env_step = make_env_step(config, networks, fault)

        def update(runner: RunnerState, index):
            key, key_rollout, key_epochs = jax.random.split(runner.key, 3)
            carry = RolloutCarry(
                runner.params,
                runner.env_state,
                runner.episode_step,
                runner.stats,
                key_rollout,
            )
            carry, traj = jax.lax.scan(env_step, carry, length=n_steps)
            params = runner.params
            advantages, returns = compute_gae(
                traj.truncation,
                traj.termination,
                traj.reward,
                networks.value(params, traj.obs),
                networks.value(params, traj.next_obs),
                discount=config.gamma,
                lambda_=config.gae_lambda,
            )
            batch = (traj.obs, traj.action, traj.log_prob, advantages, returns)
            if num_envs > 1:  # (n_steps, E, ...) -> (n_steps * E, ...), step-major
                batch = jax.tree.map(lambda a: a.reshape(size, *a.shape[2:]), batch)
            # Every epoch's order up front: one batched sort instead of n_epochs.
            orders = jax.vmap(lambda k: permutation(k, size))(
                jax.random.split(key_epochs, config.n_epochs)
            )

            def epoch(carry, order):
                minibatches = jax.tree.map(
                    lambda a: a[order].reshape(-1, batch_size, *a.shape[1:]), batch
                )
                return jax.lax.scan(sgd_step, carry, minibatches)

            (params, opt_state), infos = jax.lax.scan(
                epoch, (params, runner.opt_state), orders
            )
            stats = carry.stats
            filled = jnp.arange(EPISODE_WINDOW) < stats.count
            window = jnp.clip(stats.count, 1, EPISODE_WINDOW).astype(jnp.float32)
            ep_rew_mean = jnp.where(
                stats.count > 0,
                jnp.sum(jnp.where(filled, stats.returns, 0.0)) / window,
                jnp.nan,
            )
            metrics = TrainMetrics(
                ep_rew_mean=ep_rew_mean,
                episodes=stats.count,
                **{name: jnp.mean(value) for name, value in infos._asdict().items()},
                eval_return=jnp.float32(jnp.nan)
                if evaluate is None
                else evaluate(params, fault),
            )
            if progress is not None:
                jax.debug.callback(progress, index)
            runner = RunnerState(
                params, opt_state, carry.env_state, carry.episode_step, stats, key
            )
            return runner, metrics

        key_start, key_loop = jax.random.split(key)
        runner = RunnerState(
            params=init_params,
            opt_state=tx.init(init_params),
            env_state=reset(env, sample_initial_states(env, key_start, shape)),
            episode_step=jnp.zeros(shape, jnp.int32),
            stats=EpisodeStats(
                returns=jnp.zeros((EPISODE_WINDOW,), jnp.float32),
                count=jnp.zeros((), jnp.int32),
                current=jnp.zeros(shape, jnp.float32),
            ),
            key=key_loop,
        )
        runner, metrics = jax.lax.scan(update, runner, jnp.arange(config.num_updates))
        return TrainResult(params=runner.params, metrics=metrics)

    return jax.jit(train)

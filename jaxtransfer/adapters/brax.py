"""Our systems as ``brax.envs.Env`` environments, and brax's PPO trainer on them.

Needs the ``brax`` extra (``pip install "jaxtransfer[brax]"``); ``import jaxtransfer``
never imports this module.

brax 0.14.2's trainers (PPO, SAC, APG) call ``jax.device_put_replicated``, which jax
removed in 0.10.0; :func:`ensure_brax_compatible` installs :func:`replicate` under that
name, explicitly (importing this module changes nothing in ``jax``).
:func:`train_brax_ppo` calls it, then ``brax.training.agents.ppo.train``:

>>> from jaxtransfer.adapters.brax import BraxEnv
>>> env = BraxEnv("temperature", "clean")
>>> env.observation_size, env.action_size, env.episode_length
(1, 1, 2001)

Episode ends: :class:`BraxEnv` sets ``done`` only on a true termination (cart-pole
failures); brax's ``EpisodeWrapper`` cuts episodes at ``episode_length`` and marks
that as ``truncation``. Pass ``episode_length=env.episode_length`` to brax's trainers
(:func:`train_brax_ppo` does).
"""

import math
import warnings
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

with warnings.catch_warnings():
    # brax imports jaxopt, which warns on import that it is no longer maintained.
    warnings.filterwarnings("ignore", "JAXopt", DeprecationWarning)
    from brax.envs.base import Env, State, Wrapper
    from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo_train

from jaxtransfer import _checks
from jaxtransfer import env as sim
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.rl.config import PPOConfig
from jaxtransfer.systems.base import Params
from jaxtransfer.tasks import make

BRAX_PMAP_AXIS = "i"
"""The ``axis_name`` of the ``jax.pmap`` in brax's PPO, SAC and APG trainers."""


def replicate(tree, devices: Sequence[jax.Device], axis_name: str = BRAX_PMAP_AXIS):
    """What ``jax.device_put_replicated(tree, devices)`` did before jax 0.10.

    Every leaf is stacked ``len(devices)`` times along a new leading axis and placed
    with a ``NamedSharding`` that gives one slice to each device, which ``jax.pmap``
    takes as a replicated argument. The mesh axis is named like the consuming pmap's
    ``axis_name``: jax 0.10's pmap returns arrays sharded over a mesh of that name,
    and an input sharded over any other name makes the second call of brax's
    ``training_epoch`` compile again (6 of the 13.7 s of a 16k-step temperature run).

    Args:
        tree: a pytree of arrays (or scalars), each ``(...)``.
        devices: the devices to replicate onto.
        axis_name: the mesh axis name; brax's trainers use ``"i"``.

    Returns:
        The pytree with every leaf ``(len(devices), ...)``.

    Raises:
        ValueError: if ``devices`` is empty.
    """
    devices = list(devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    mesh = jax.sharding.Mesh(
        np.array(devices), (axis_name,), axis_types=(jax.sharding.AxisType.Auto,)
    )
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))

    def stack(leaf):
        leaf = jnp.asarray(leaf)
        return jnp.broadcast_to(leaf[None], (len(devices), *leaf.shape))

    return jax.device_put(jax.tree.map(stack, tree), sharding)


def ensure_brax_compatible() -> bool:
    """Make brax's trainers run on this jax: install :func:`replicate` if needed.

    Sets ``jax.device_put_replicated = replicate`` when jax lacks it (jax >= 0.10);
    idempotent, and a no-op on older jax.

    Returns:
        Whether the replacement is (now) installed.
    """
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = replicate
    return jax.device_put_replicated is replicate


class BraxEnv(Env):
    """System ``system`` under ``fault`` as a brax environment (one env; brax vmaps).

    Observations are the state ``x: (n,)``; actions ``(m,)`` are clipped to
    ``[-action_limit, action_limit]``; ``reset`` draws ``x0 ~ U(x0_low, x0_high)``
    from its key. ``state.pipeline_state`` is our :class:`jaxtransfer.env.EnvState`.
    ``reward`` and ``done`` are float32 scalars; ``done`` is 1 only on termination.

    Args:
        system: a registered system (``jaxtransfer.tasks.names()``).
        preset: a preset name (``jaxtransfer.tasks.PRESETS``).
        fault: ``Fault(F_A: (n, n), F_B: (n, n))``; ``None`` is the identity
            (the source system).
        params: physical parameters; ``None`` is the system's nominal ones.

    Raises:
        ValueError: for an unknown ``system``/``preset``, or a ``fault`` of the wrong
            shape or with NaN/inf.
    """

    def __init__(
        self,
        system: str,
        preset: str = "paper",
        fault: Fault | None = None,
        params: Params | None = None,
    ):
        self.env = sim.noise_free(make(system, preset), "the brax adapter")
        n = self.env.system.state_dim
        self.fault = no_fault(n) if fault is None else fault
        for name in ("F_A", "F_B"):
            value = _checks.array(f"fault.{name}", getattr(self.fault, name), ndim=2)
            if value.shape != (n, n):
                raise ValueError(
                    f"fault.{name} must be ({n}, {n}), got shape {value.shape}"
                )
        self.params = self.env.system.nominal_params if params is None else params

    @property
    def episode_length(self) -> int:
        """Steps per episode of the preset; give it to brax's ``episode_length``."""
        return self.env.episode_length

    @property
    def observation_size(self) -> int:
        return self.env.system.state_dim

    @property
    def action_size(self) -> int:
        return self.env.system.action_dim

    @property
    def backend(self) -> str:
        return "jaxtransfer"

    def reset(self, rng: jax.Array) -> State:
        """A fresh episode from ``x0 ~ U(x0_low, x0_high)`` drawn with ``rng``."""
        x0 = sim.sample_initial_states(self.env, rng)
        start = sim.reset(self.env, x0)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=start, obs=start.x, reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        """``jaxtransfer.env.step`` under the env's fault on the clipped ``action``."""
        limit = self.env.action_limit
        u = jnp.clip(action, -limit, limit)
        next_state, reward, terminated = sim.step(
            self.env, self.params, self.fault, state.pipeline_state, u
        )
        return state.replace(
            pipeline_state=next_state,
            obs=next_state.x,
            reward=reward,
            done=terminated.astype(jnp.float32),
        )


class FreshResetWrapper(Wrapper):
    """Auto-reset to a NEW random initial state, not brax's first one.

    brax's ``AutoResetWrapper`` restarts every finished episode from the state its env
    was first reset to, so each of ``num_envs`` envs replays one initial state for the
    whole run. This wrapper keeps a key per env in ``info["reset_key"]`` and draws a
    fresh reset wherever ``done``, as SB3 and our PPO do. It wraps a batched
    (``VmapWrapper``-ed) env: ``done: (B,)``.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["reset_key"] = rng
        return state

    def step(self, state: State, action: jax.Array) -> State:
        if "steps" in state.info:
            steps = jnp.where(state.done, 0.0, state.info["steps"])
            state.info.update(steps=steps)
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        keys = jax.vmap(jax.random.split)(state.info["reset_key"])
        fresh = self.env.reset(keys[:, 0])
        state.info["reset_key"] = keys[:, 1]

        def where_done(new, old):
            done = jnp.reshape(state.done, state.done.shape + (1,) * (old.ndim - 1))
            return jnp.where(done, new, old)

        return state.replace(
            pipeline_state=jax.tree.map(
                where_done, fresh.pipeline_state, state.pipeline_state
            ),
            obs=jax.tree.map(where_done, fresh.obs, state.obs),
        )


def wrap_for_training(
    env: Env,
    episode_length: int = 1000,
    action_repeat: int = 1,
    randomization_fn=None,
) -> Wrapper:
    """brax's ``envs.training.wrap`` with :class:`FreshResetWrapper` as the auto-reset.

    Pass as ``wrap_env_fn`` to brax's trainers (:func:`train_brax_ppo` does).

    Raises:
        ValueError: if ``randomization_fn`` is given: it randomises a brax
            ``System``, which our envs do not have; build one :class:`BraxEnv` per
            fault instead.
    """
    if randomization_fn is not None:
        raise ValueError(
            "randomization_fn is not supported for jaxtransfer envs (no brax System); "
            "build one BraxEnv per fault"
        )
    env = VmapWrapper(env)
    env = EpisodeWrapper(env, episode_length, action_repeat)
    return FreshResetWrapper(env)


def ppo_kwargs(
    config: PPOConfig, num_envs: int | None = None, unroll_length: int | None = None
) -> dict:
    """brax PPO keywords that match our (SB3's) :class:`PPOConfig` as closely as
    brax allows.

    One update collects ``N = config.rollout_size`` (``n_steps * num_envs``)
    transitions as ``N / L`` unrolls of ``L = unroll_length`` steps, split over
    ``num_envs`` envs, and makes ``n_epochs`` passes of ``N / batch_size`` minibatches
    of ``batch_size / L`` unrolls each: with ``num_envs = config.num_envs`` (the
    default) brax steps the same environments for the same steps per update as ours.
    Networks: separate tanh MLPs of ``hidden_sizes``, orthogonal init (gain
    ``sqrt(2)``, ``0.01`` on the policy head), a Gaussian (not tanh-squashed) policy
    with a state-independent log std starting at ``log_std_init``. brax halves the
    value loss (``0.5 c_v mean(...)``), so its coefficient is ``2 vf_coef``.

    What still differs from SB3: GAE runs within each unroll and bootstraps from its
    last value (identical when ``gamma = 0``); minibatches are shuffled by unroll,
    not by transition; the value head has gain ``sqrt(2)``; truncated steps are
    masked out of the loss instead of bootstrapped; advantages are normalised with
    the biased std.

    Args:
        config: our PPO settings (``total_timesteps`` becomes ``num_timesteps``).
        num_envs: parallel envs; must divide ``N / L``. ``None``: ``config.num_envs``.
        unroll_length: ``L``; must divide ``N`` and ``batch_size``. ``None``: the
            largest such ``L <= 10`` (brax's default is 10) that also divides
            ``config.n_steps`` (so that each env's unrolls are whole).

    Raises:
        ValueError: if ``unroll_length`` does not divide ``N`` and ``batch_size``,
            or ``num_envs`` does not divide ``N / L``.
    """
    size = config.rollout_size
    if num_envs is None:
        num_envs = config.num_envs
    common = math.gcd(size, config.batch_size)
    if unroll_length is None:
        per_env = (
            math.gcd(common, config.n_steps) if num_envs == config.num_envs else common
        )
        unroll_length = max(d for d in range(1, 11) if per_env % d == 0)
    if unroll_length < 1 or common % unroll_length:
        raise ValueError(
            f"unroll_length must divide n_steps * num_envs ({size}) and batch_size "
            f"({config.batch_size}), got {unroll_length}"
        )
    unrolls = size // unroll_length
    if num_envs < 1 or unrolls % num_envs:
        raise ValueError(
            f"num_envs must divide n_steps * num_envs / unroll_length = {unrolls}, "
            f"got {num_envs}"
        )
    orthogonal = jax.nn.initializers.orthogonal

    def network_factory(observation_size, action_size, preprocess_observations_fn):
        return ppo_networks.make_ppo_networks(
            observation_size,
            action_size,
            preprocess_observations_fn=preprocess_observations_fn,
            policy_hidden_layer_sizes=config.hidden_sizes,
            value_hidden_layer_sizes=config.hidden_sizes,
            activation=jnp.tanh,
            distribution_type="normal",
            noise_std_type="log",
            init_noise_std=float(np.exp(config.log_std_init)),
            policy_network_kernel_init_fn=orthogonal,
            policy_network_kernel_init_kwargs={"scale": np.sqrt(2.0)},
            value_network_kernel_init_fn=orthogonal,
            value_network_kernel_init_kwargs={"scale": np.sqrt(2.0)},
            mean_kernel_init_fn=orthogonal,
            mean_kernel_init_kwargs={"scale": 0.01},
        )

    return {
        "num_timesteps": config.num_updates * size,
        "num_envs": num_envs,
        "unroll_length": unroll_length,
        "batch_size": config.batch_size // unroll_length,
        "num_minibatches": config.num_minibatches,
        "num_updates_per_batch": config.n_epochs,
        "learning_rate": config.learning_rate,
        "discounting": config.gamma,
        "gae_lambda": config.gae_lambda,
        "clipping_epsilon": config.clip_range,
        "entropy_cost": config.ent_coef,
        "vf_loss_coefficient": 2.0 * config.vf_coef,
        "max_grad_norm": config.max_grad_norm,
        "normalize_advantage": True,
        "network_factory": network_factory,
    }


def train_brax_ppo(
    system: str,
    preset: str = "paper",
    fault: Fault | None = None,
    *,
    params: Params | None = None,
    **brax_kwargs,
):
    """``brax.training.agents.ppo.train`` on :class:`BraxEnv` ``(system, preset,
    fault)``.

    Calls :func:`ensure_brax_compatible` first. Defaults ``episode_length`` to the
    preset's and ``wrap_env_fn`` to :func:`wrap_for_training` (fresh resets); every
    other keyword goes to brax unchanged (``num_timesteps`` is required; see
    :func:`ppo_kwargs` for settings that match our PPO).

    Returns:
        brax's ``(make_policy, params, metrics)``.
    """
    ensure_brax_compatible()
    env = BraxEnv(system, preset, fault, params)
    brax_kwargs.setdefault("episode_length", env.episode_length)
    brax_kwargs.setdefault("wrap_env_fn", wrap_for_training)
    return ppo_train.train(environment=env, **brax_kwargs)

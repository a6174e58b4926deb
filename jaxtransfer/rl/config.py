"""PPO's settings: :class:`PPOConfig`, one frozen dataclass documented field by field.

The defaults are Stable-Baselines3 1.6/1.7's, which the authors ran;
:func:`sb3_config` fills in a system's budget from its task settings.
"""

import dataclasses
import math

import numpy as np

from jaxtransfer import tasks
from jaxtransfer.env import Env, noise_free
from jaxtransfer.rl.policies import Networks, make_networks


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings; every field is static (a size or a constant of the compiled code).

    The defaults are SB3 1.6/1.7's; :func:`sb3_config` fills in the system's budget
    (``tasks.settings(system).ppo``, the authors' for the paper's systems).
    """

    system: str
    """Registry name of the system (``jaxtransfer.tasks.names()``)."""
    preset: str = "paper"
    """The environment preset's name (it also sets the episode-end rule)."""
    total_timesteps: int = 200_000
    """Environment steps to train for, rounded up to whole rollouts (as SB3 does)."""
    learning_rate: float = 3e-4
    """Constant Adam step size."""
    n_steps: int = 2048
    """Steps of each environment per rollout, between updates (SB3's ``n_steps``)."""
    batch_size: int = 64
    """Minibatch size; must divide :attr:`rollout_size`."""
    n_epochs: int = 10
    """Passes over each rollout, reshuffled every pass."""
    gamma: float = 0.99
    """Discount factor; 0 makes PPO a contextual bandit."""
    gae_lambda: float = 0.95
    """GAE(lambda) trace parameter."""
    clip_range: float = 0.2
    """PPO ratio clip ``epsilon``."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient ``c_e``."""
    vf_coef: float = 0.5
    """Value-loss coefficient ``c_v`` (on SB3's ``mean((R - V)^2)``, no 1/2)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    adam_eps: float = 1e-5
    """Adam epsilon (SB3's; torch's default would be 1e-8)."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Widths of the hidden layers of both the actor and the critic."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the Gaussian (fresh policies only)."""
    learn_transform: bool = False
    """Train ``S, M`` with the networks (``pi_t^+``); frozen otherwise (``pi_s``,
    ``pi_s*``, ``pi_t^-``)."""
    num_envs: int = 1
    """Environments stepped together (vectorised, as SB3's ``VecEnv``, brax's and
    PureJaxRL's ``num_envs``): a rollout is ``n_steps`` steps of each, ``n_steps *
    num_envs`` transitions. 1 is the authors' single environment, and leaves the
    training exactly as it was before this option existed."""
    bootstrap_time_limit: bool | None = None
    """Whether the fixed-length episode end bootstraps (truncation) or not (terminal);
    ``None``: the preset's ``ppo_bootstrap_time_limit`` (``False`` for ``paper``, the
    authors' SB3 runs; ``True`` for ``clean``)."""

    def __post_init__(self):
        noise_free(tasks.make(self.system, self.preset), "PPO")  # names both
        for name in (
            "total_timesteps",
            "n_steps",
            "batch_size",
            "n_epochs",
            "num_envs",
        ):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.batch_size < 2:
            raise ValueError(
                f"batch_size must be >= 2 (advantages are normalised per minibatch), "
                f"got {self.batch_size}"
            )
        if (self.n_steps * self.num_envs) % self.batch_size:
            raise ValueError(
                f"n_steps * num_envs ({self.n_steps} * {self.num_envs}) must be a "
                f"multiple of batch_size ({self.batch_size})"
            )
        for name in ("gamma", "gae_lambda"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        for name in ("learning_rate", "clip_range", "max_grad_norm", "adam_eps"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("ent_coef", "vf_coef"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        if not math.isfinite(self.log_std_init):
            raise ValueError(f"log_std_init must be finite, got {self.log_std_init!r}")
        sizes = tuple(self.hidden_sizes)
        if not sizes or any(
            not isinstance(s, int | np.integer) or s < 1 for s in sizes
        ):
            raise ValueError(
                f"hidden_sizes must be a non-empty tuple of positive integers, got "
                f"{self.hidden_sizes!r}"
            )
        object.__setattr__(self, "hidden_sizes", sizes)

    @property
    def env(self) -> Env:
        """The environment ``tasks.make(system, preset)``."""
        return tasks.make(self.system, self.preset)

    @property
    def rollout_size(self) -> int:
        """Transitions per rollout: ``n_steps * num_envs``."""
        return self.n_steps * self.num_envs

    @property
    def num_updates(self) -> int:
        """Rollouts (and updates): ``ceil(total_timesteps / rollout_size)``."""
        return -(-self.total_timesteps // self.rollout_size)

    @property
    def num_minibatches(self) -> int:
        """Minibatches per epoch: ``rollout_size // batch_size``."""
        return self.rollout_size // self.batch_size

    @property
    def timesteps(self) -> np.ndarray:
        """``(num_updates,)`` environment steps at which each metric is logged."""
        return self.rollout_size * np.arange(1, self.num_updates + 1)

    @property
    def time_limit_bootstraps(self) -> bool:
        """:attr:`bootstrap_time_limit` resolved by the preset."""
        if self.bootstrap_time_limit is None:
            return self.env.preset.ppo_bootstrap_time_limit
        return self.bootstrap_time_limit


def sb3_config(
    system: str, preset: str = "paper", *, budget_scale: float = 1.0, **overrides
) -> PPOConfig:
    """:class:`PPOConfig` with ``system``'s budget (``tasks.settings(system).ppo``).

    Args:
        system: registry name. preset: a preset name.
        budget_scale: multiplies ``total_timesteps`` (at least one rollout is kept);
            rollout and minibatch sizes are unchanged.
        **overrides: any other :class:`PPOConfig` field.

    Raises:
        ValueError: for an unknown system or a non-positive ``budget_scale``.
    """
    if not (math.isfinite(budget_scale) and budget_scale > 0):
        raise ValueError(
            f"budget_scale must be a positive number, got {budget_scale!r}"
        )
    budget = dataclasses.asdict(tasks.settings(system).ppo)
    budget["total_timesteps"] = max(1, round(budget["total_timesteps"] * budget_scale))
    return PPOConfig(system=system, preset=preset, **{**budget, **overrides})


def config_networks(config: PPOConfig) -> Networks:
    """The :class:`~jaxtransfer.rl.policies.Networks` that ``config`` trains."""
    system = config.env.system
    return make_networks(
        system.state_dim, system.action_dim, config.hidden_sizes, config.log_std_init
    )

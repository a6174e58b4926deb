"""A controller's ``per_fault`` on the paper's one fault: what the paper's tables print.

The classical controllers (LQR, MPC) have no training randomness: one context, one
fault. PPO runs ``seeds`` training seeds as one ``vmap``: ``pi_s`` per seed, each
seed's context, then ``per_fault`` on the paper's fault over the seeds' contexts.
Seed ``i`` of stream ``s`` (0: initialisation, 1: source training, 2: fine-tuning) has
the key ``fold_in(fold_in(key(seed), s), i)``, which does not depend on how many
seeds run.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import tasks
from jaxtransfer.env import noise_free
from jaxtransfer.experiments import ppo
from jaxtransfer.experiments.base import controller
from jaxtransfer.experiments.config import SweepConfig
from jaxtransfer.experiments.runner import chunk_evaluator, sweep_faults


def paper_config(system: str, controller_name: str, preset: str, seed: int, **fields):
    """The :class:`SweepConfig` of the paper's one fault (``family="paper"``).

    Identification reuses the first evaluation states where the preset says the
    authors' tables did (``identify_from_eval_states``); sweeps hold them out.
    """
    env = noise_free(tasks.make(system, preset), "the paper's tables")
    held_out = not env.preset.identify_from_eval_states
    fields = {"held_out_buffer": held_out, **fields}
    if "strategy" in controller(controller_name).options:
        fields.setdefault("strategy", "none")  # the tables print none of them
    return SweepConfig(
        system=system,
        controller=controller_name,
        family="paper",
        faults=1,
        seed=seed,
        preset=preset,
        chunk_size=1,
        **fields,
    )


def classical(
    system: str, controller_name: str, preset: str, seed: int, **fields
) -> dict:
    """``per_fault``'s arrays (no fault axis) on ``system``'s paper fault, with the
    :class:`SweepConfig` ``fields`` given.

    Raises:
        ValueError: for a system without a paper fault.
    """
    config = paper_config(system, controller_name, preset, seed, **fields)
    env = tasks.make(system, preset)
    context = controller(controller_name).context(env, config, None)
    faults = sweep_faults(config)
    result = chunk_evaluator(env, config)(context, faults, np.zeros(1, np.int32))
    return {k: np.asarray(v)[0] for k, v in result.items()}


@functools.partial(jax.jit, static_argnums=(0, 1))
def _over_seeds(env, config, context, fault):
    """``per_fault`` on one fault for fault index = seed: every seed once."""
    indices = jnp.arange(config.source_seeds)
    return jax.vmap(lambda i: ppo.per_fault(env, config, context, fault, i))(indices)


def reinforcement(
    system: str,
    preset: str,
    seed: int,
    seeds: int,
    budget_scale: float,
    *,
    source_episodes: int = 1,
    target_episodes: int = 5,
) -> dict:
    """PPO's ``per_fault`` on the paper fault over ``seeds`` training seeds (source
    and fine-tunes at ``budget_scale``), fine-tuning from both transforms: ``(seeds,
    ...)`` arrays, plus ``source_curve: (seeds, U)`` (``pi_s`` training on ``P_s``),
    ``timesteps: (U,)`` and the source fits.

    Raises:
        ValueError: for ``seeds < 1`` or a system without a paper fault.
    """
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds!r}")
    config = paper_config(
        system,
        "ppo",
        preset,
        seed,
        source_budget_scale=budget_scale,
        finetune_budget_scale=budget_scale,
        source_seeds=seeds,
        source_episodes=source_episodes,
        buffer_episodes=target_episodes,
        finetune_identified=True,
    )
    env = tasks.make(system, preset)
    params, info = ppo.source_policies(env, config, None)
    context = ppo.make_context(env, config, params)
    fault = jax.tree.map(lambda a: a[0], sweep_faults(config))
    result = {
        k: np.asarray(v) for k, v in _over_seeds(env, config, context, fault).items()
    }
    source = context["source"]
    return result | {
        "source_curve": info["curve"],
        "timesteps": np.asarray(ppo.ppo_config(env, budget_scale).timesteps),
        "source_A_hat": np.asarray(source.A_hat),
        "source_B_hat": np.asarray(source.B_hat),
        **{f"source_fit_{k}": np.asarray(v) for k, v in source.fit._asdict().items()},
    }

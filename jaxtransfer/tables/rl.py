"""Table II: PPO source policies transformed and fine-tuned after the fault.

Per system, over ``seeds`` training seeds run as one ``vmap`` per variant:

- ``pi_s``: PPO on the source ``P_s`` from a fresh policy (``S = 0``, ``M = I``).
- ``pi_s_on_Pt``: ``pi_s`` evaluated on the faulted target ``P_t``.
- ``pi_s_star``: ``pi_s`` fine-tuned on ``P_t`` (``S, M`` stay ``0, I``).
- ``pi_t``: ``pi_s`` with ``S, M`` of the transform, no training.
- ``pi_t_minus``: ``pi_t`` fine-tuned on ``P_t`` with ``S, M`` frozen.
- ``pi_t_plus``: ``pi_t`` fine-tuned with ``S, M`` trained by the same Adam.

Every fine-tune starts from the source parameters with a fresh optimiser and the
source's budget; all three use the same per-seed key (the authors ran every run with
``seed=0``). Two tables share ``pi_s``, ``pi_s_on_Pt`` and ``pi_s_star``:

- ``known``: the transform of the analytic linearisation ``(A_s, B_s)`` and the true
  ``paper_fault``;
- ``identified``: ``(A_s, B_s)`` and ``(A_t, B_t)`` least-squares fits to episodes of
  ``pi_s`` run deterministically on ``P_s`` (1 episode) and ``P_t`` (5), the fault
  estimated by :func:`~jaxtransfer.identify.estimate_fault`, then the transform.

Evaluation is deterministic (the clipped Gaussian mean) over the preset's 10
evaluation initial states. A cell reports the mean over seeds of each seed's
10-episode mean, its spread across seeds, and the per-seed values.
"""

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer.env import Env, initial_states
from jaxtransfer.identify import estimate_fault, fit_linear_batched
from jaxtransfer.rl.policies import Networks, PolicyParams
from jaxtransfer.rl.ppo import config_networks, make_train, sb3_config
from jaxtransfer.rollout import episode_returns, rollout
from jaxtransfer.systems import NAMES, linearize, no_fault
from jaxtransfer.tables import paper_values
from jaxtransfer.tables.common import cell, git_commit, write_atomic
from jaxtransfer.transform import Transform, transform_from_fault

ROWS = ("pi_s_on_Pt", "pi_s_star", "pi_t", "pi_t_minus", "pi_t_plus")
VARIANTS = ("known", "identified")
TITLES = {
    "known": "Table II(a): RL, known F_A, F_B",
    "identified": "Table II(b): RL, F_A, F_B identified from data",
}
PAPER = {"known": paper_values.RL_KNOWN, "identified": paper_values.RL_IDENTIFIED}
CURVES_FILE = "rl_learning_curves.npz"


def rl_cell(returns) -> dict:
    """A cell from ``returns: (seeds, episodes)`` of deterministic evaluations.

    ``mean``/``std``/``returns`` are :func:`~jaxtransfer.tables.common.cell` of the
    per-seed means (so ``std`` is the spread across seeds, ddof 0, also given as
    ``seed_std``); ``episode_std`` is each seed's std over its episodes (what the
    paper's one-seed ``±`` measures) and ``episode_returns`` the raw values.
    """
    returns = np.asarray(returns, np.float64)
    seed_means = returns.mean(axis=1)
    return {
        **cell(seed_means),
        "seed_means": [float(v) for v in seed_means],
        "seed_std": float(seed_means.std()),
        "episode_std": [float(v) for v in returns.std(axis=1)],
        "episode_returns": returns.tolist(),
    }


def _seed_keys(root: jax.Array, stream: int, seeds: int) -> jax.Array:
    """``(seeds,)`` keys ``fold_in(fold_in(root, stream), i)``: seed ``i``'s key does
    not depend on how many seeds run."""
    base = jax.random.fold_in(root, stream)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(seeds))


def _batched(tree, size: int):
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (size, *a.shape)), tree)


def identify_transform(
    env: Env,
    networks: Networks,
    source_params: PolicyParams,
    *,
    seed: int = 0,
    source_episodes: int = 1,
    target_episodes: int = 5,
) -> tuple[Transform, dict]:
    """The transform from data: fits on deterministic episodes of each seed's ``pi_s``.

    Args:
        env: the environment (target fault ``env.system.paper_fault``).
        networks: the policy's networks. source_params: ``(seeds, ...)`` batched
            :class:`PolicyParams` of ``pi_s``.
        seed: seed of the episodes' initial states (:func:`initial_states`).
        source_episodes: episodes on ``P_s`` for ``(A_s, B_s)``.
        target_episodes: episodes on ``P_t`` for ``(A_t, B_t)``.

    Returns:
        ``(Transform(S: (seeds, m, n), M: (seeds, m, m)), details)``, details holding
        the fits' diagnostics and the estimated fault, as lists.

    Raises:
        ValueError: for a non-positive episode count.
    """
    for name, value in (
        ("source_episodes", source_episodes),
        ("target_episodes", target_episodes),
    ):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")

    def fit(fault, episodes):
        x0s = initial_states(env, episodes, seed)

        def buffers(params):
            traj = jax.vmap(lambda x0: rollout(env, networks.mean, params, fault, x0))(
                x0s
            )
            flat = lambda a: a.reshape(-1, *a.shape[2:])
            return jax.tree.map(flat, traj)

        traj = jax.jit(jax.vmap(buffers))(source_params)
        return fit_linear_batched(traj.x, traj.u, traj.x_next, traj.valid, env.dt)

    A_s, B_s, fit_s = fit(no_fault(env.system.state_dim), source_episodes)
    A_t, B_t, fit_t = fit(env.system.paper_fault, target_episodes)
    fault = estimate_fault(A_s, B_s, A_t, B_t)
    transform = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    as_list = lambda tree: jax.tree.map(
        lambda a: np.asarray(a).tolist(), tree._asdict()
    )
    details = {
        "source_episodes": source_episodes,
        "target_episodes": target_episodes,
        "A_s": np.asarray(A_s).tolist(),
        "B_s": np.asarray(B_s).tolist(),
        "A_t": np.asarray(A_t).tolist(),
        "B_t": np.asarray(B_t).tolist(),
        "F_A": np.asarray(fault.F_A).tolist(),
        "F_B": np.asarray(fault.F_B).tolist(),
        "fit_source": as_list(fit_s),
        "fit_target": as_list(fit_t),
    }
    return transform, details


def rl_system(
    system: str,
    preset: str = "paper",
    seed: int = 0,
    seeds: int = 5,
    budget_scale: float = 1.0,
    *,
    source_episodes: int = 1,
    target_episodes: int = 5,
) -> dict:
    """Both tables' rows for one system, with learning curves and details.

    Returns:
        ``{"known": {row: cell}, "identified": {row: cell}, "curves": {name: array},
        "details": {...}}``; curves are ``ep_rew_mean`` per update, ``(seeds, U)``,
        plus ``timesteps: (U,)`` and the evaluations marked on the plot.
    """
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds!r}")
    start = time.perf_counter()
    config = sb3_config(system, preset, budget_scale=budget_scale)
    env = config.env
    networks = config_networks(config)
    train_frozen = jax.jit(jax.vmap(make_train(config), in_axes=(0, None, 0)))
    train_learned = jax.jit(
        jax.vmap(
            make_train(dataclasses.replace(config, learn_transform=True)),
            in_axes=(0, None, 0),
        )
    )
    x0s = initial_states(env, env.eval_episodes, seed)
    evaluate = jax.jit(
        jax.vmap(
            lambda params, fault: episode_returns(
                env, networks.mean, params, fault, x0s
            ),
            in_axes=(0, None),
        )
    )
    source_fault, target_fault = no_fault(env.system.state_dim), env.system.paper_fault
    root = jax.random.key(seed)
    tune_keys = _seed_keys(root, 2, seeds)

    source = train_frozen(
        _seed_keys(root, 1, seeds),
        source_fault,
        jax.vmap(networks.init)(_seed_keys(root, 0, seeds)),
    )
    star = train_frozen(tune_keys, target_fault, source.params)
    shared = {
        "pi_s_on_Pt": evaluate(source.params, target_fault),
        "pi_s_star": evaluate(star.params, target_fault),
    }
    A_s, B_s = linearize(env.system)
    transforms = {
        "known": _batched(
            transform_from_fault(A_s, B_s, target_fault.F_A, target_fault.F_B), seeds
        )
    }
    transforms["identified"], identification = identify_transform(
        env,
        networks,
        source.params,
        seed=seed,
        source_episodes=source_episodes,
        target_episodes=target_episodes,
    )
    out = {
        "curves": {
            "timesteps": config.timesteps,
            "source": np.asarray(source.metrics.ep_rew_mean),
            "pi_s_star": np.asarray(star.metrics.ep_rew_mean),
            "pi_s_on_Pt": np.asarray(shared["pi_s_on_Pt"]).mean(axis=1),
        }
    }
    details = {
        "config": dataclasses.asdict(config),
        "steps_per_run": int(config.num_updates * config.n_steps),
        "pi_s_on_Ps": rl_cell(evaluate(source.params, source_fault)),
        "identification": identification,
    }
    for variant, transform in transforms.items():
        pi_t = source.params.replace(transform=transform)
        minus = train_frozen(tune_keys, target_fault, pi_t)
        plus = train_learned(tune_keys, target_fault, pi_t)
        returns = {
            **shared,
            "pi_t": evaluate(pi_t, target_fault),
            "pi_t_minus": evaluate(minus.params, target_fault),
            "pi_t_plus": evaluate(plus.params, target_fault),
        }
        out[variant] = {row: rl_cell(returns[row]) for row in ROWS}
        out["curves"].update(
            {
                f"{variant}_pi_t": np.asarray(returns["pi_t"]).mean(axis=1),
                f"{variant}_pi_t_minus": np.asarray(minus.metrics.ep_rew_mean),
                f"{variant}_pi_t_plus": np.asarray(plus.metrics.ep_rew_mean),
            }
        )
        details[f"transform_{variant}"] = {
            "S": np.asarray(transform.S).tolist(),
            "M": np.asarray(transform.M).tolist(),
        }
        details[f"transform_{variant}_after_pi_t_plus"] = {
            "S": np.asarray(plus.params.transform.S).tolist(),
            "M": np.asarray(plus.params.transform.M).tolist(),
        }
    details["wall_time_s"] = round(time.perf_counter() - start, 2)
    out["details"] = details
    return out


def rl_tables(
    preset: str = "paper",
    seed: int = 0,
    systems: Sequence[str] = NAMES,
    seeds: int = 5,
    budget_scale: float = 1.0,
    *,
    source_episodes: int = 1,
    target_episodes: int = 5,
    curves_path: Path | str | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[dict, dict]:
    """Tables II(a) (known fault) and II(b) (identified), sharing the trained ``pi_s``.

    Args:
        preset: ``"paper"`` or ``"clean"``. seed: root of the training keys and seed of
            the evaluation / identification initial states.
        systems: registry names. seeds: training seeds (one ``vmap`` per variant).
        budget_scale: multiplies every run's step budget (e.g. 0.05 for a quick run).
        source_episodes, target_episodes: identification episodes on ``P_s``, ``P_t``.
        curves_path: where to save the learning curves (``.npz``), if given.
        progress: called with a line per finished system.

    Returns:
        ``(known, identified)``, each ``{"table", "preset", "seed", "seeds",
        "budget_scale", "systems": {system: {row: cell}}, "details": {system: ...}}``.
    """
    results = {}
    for system in systems:
        results[system] = rl_system(
            system,
            preset,
            seed,
            seeds,
            budget_scale,
            source_episodes=source_episodes,
            target_episodes=target_episodes,
        )
        if progress is not None:
            progress(f"[rl] {system}: {results[system]['details']['wall_time_s']} s")
    if curves_path is not None:
        arrays = {
            f"{system}__{name}": value
            for system, result in results.items()
            for name, value in result["curves"].items()
        }
        Path(curves_path).parent.mkdir(parents=True, exist_ok=True)
        np.savez(curves_path, systems=np.asarray(list(results)), **arrays)
    tables = tuple(
        {
            "table": f"rl_{variant}",
            "preset": preset,
            "seed": seed,
            "seeds": seeds,
            "budget_scale": budget_scale,
            "systems": {system: result[variant] for system, result in results.items()},
            "details": {
                system: result["details"] for system, result in results.items()
            },
        }
        for variant in VARIANTS
    )
    return tables


def rl_markdown(result: dict, paper: dict, title: str) -> str:
    """Markdown of one RL table: per cell, ours beside the paper's value."""
    systems = [s for s in NAMES if s in result["systems"]]
    lines = [
        f"# {title}",
        "",
        f"Preset `{result['preset']}`, seed {result['seed']}, "
        f"{result['seeds']} training seeds, budget scale {result['budget_scale']}, "
        "commit "
        f"{result.get('commit', 'unknown')}. Each cell: ours, mean over seeds of the "
        "10-episode mean ± std across seeds [mean within-seed episode std] / paper "
        "(one seed, mean ± std over episodes).",
        "",
        "| row | " + " | ".join(systems) + " |",
        "|---|" + "---|" * len(systems),
    ]
    for row in ROWS:
        cells = []
        for system in systems:
            ours = result["systems"][system][row]
            p_mean, p_std = paper[system][row]
            episode_std = float(np.mean(ours["episode_std"]))
            cells.append(
                f"{ours['mean']:.2f} ± {ours['seed_std']:.2f} [{episode_std:.2f}] / "
                f"{p_mean} ± {p_std}"
            )
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Per-seed means:")
    lines.append("")
    for system in systems:
        for row in ROWS:
            values = ", ".join(
                f"{v:.2f}" for v in result["systems"][system][row]["seed_means"]
            )
            lines.append(f"- {system} {row}: {values}")
    lines += ["", f"Command: `{result.get('command', '')}`", ""]
    return "\n".join(lines)


FIGURES = {
    "known": "learning_curves.png",
    "identified": "learning_curves_identified.png",
}


def write_rl_tables(
    out_dir: Path | str,
    preset: str = "paper",
    seed: int = 0,
    systems: Sequence[str] = NAMES,
    seeds: int = 5,
    budget_scale: float = 1.0,
    *,
    command: str = "",
    plot: bool = True,
    progress: Callable[[str], None] | None = print,
) -> tuple[dict, dict]:
    """Run :func:`rl_tables` and write ``rl_{known,identified}.{json,md}``, the curves
    ``rl_learning_curves.npz`` and (with ``plot``) the figures ``learning_curves.png``
    (known fault) and ``learning_curves_identified.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    start = time.perf_counter()
    tables = rl_tables(
        preset,
        seed,
        tuple(systems),
        seeds,
        budget_scale,
        curves_path=out_dir / CURVES_FILE,
        progress=progress,
    )
    wall = round(time.perf_counter() - start, 2)
    for variant, result in zip(VARIANTS, tables, strict=True):
        result.update(commit=git_commit(), command=command, wall_time_s=wall)
        name = f"rl_{variant}"
        write_atomic(out_dir / f"{name}.json", json.dumps(result, indent=1) + "\n")
        write_atomic(
            out_dir / f"{name}.md", rl_markdown(result, PAPER[variant], TITLES[variant])
        )
    if plot:
        from jaxtransfer.plotting import plot_learning_curves

        for variant in VARIANTS:
            plot_learning_curves(
                out_dir / CURVES_FILE,
                out_dir / FIGURES[variant],
                variant,
            )
    return tables

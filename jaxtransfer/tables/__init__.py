"""The paper's tables: each is a controller's ``per_fault`` on the paper's fault.

Table I(a) and I(b) are one evaluation per cell; Tables II(a) and II(b) run the PPO
experiment over several training seeds (:mod:`jaxtransfer.experiments.paper`). This
package only maps experiment outputs to the paper's rows, holds the printed values
(:mod:`~jaxtransfer.tables.paper_values`) and renders them
(:mod:`~jaxtransfer.tables.render`); ``reproduce`` writes
``<out>/<table>.{json,md}``.
"""

import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxtransfer import _io, tasks
from jaxtransfer.experiments import CONTROLLERS, paper
from jaxtransfer.tables import paper_values
from jaxtransfer.tables.render import cell, rl_cell, write_table


class Table(NamedTuple):
    """One of the paper's tables.

    Attributes:
        controller: the experiment whose outputs fill it.
        title: its heading.
        paper: the printed ``{system: {row: (mean, std)}}``.
        rows: ``{row: policy}``: which ``returns_<policy>`` is each row; a classical
            table's policy may be ``(policy, {field: value})``, the
            :class:`~jaxtransfer.experiments.SweepConfig` fields it is run with.
    """

    controller: str
    title: str
    paper: dict
    rows: dict


CLASSICAL = {
    "lqr": Table(
        "lqr",
        "Table I(a): LQR",
        paper_values.LQR,
        {
            "pi_s_on_Pt": "source",
            "pi_lqr_on_Pt": "oracle",
            "pi_t_on_Pt": "transfer_known",
        },
    ),
    # Table I(b) twice: with the authors' planner (mpc.pytorch's finite differences on
    # a model whose stored derivative every call overwrites: the paper's numbers) and
    # with the exact planner (exact Jacobians of the lagged-trapezoid model, the bare
    # row names); the printed values stand beside both.
    "mpc": Table(
        "mpc",
        "Table I(b): MPC",
        {
            system: {
                **{f"{row} (authors' planner)": value for row, value in rows.items()},
                **rows,
            }
            for system, rows in paper_values.MPC.items()
        },
        {
            "pi_s_on_Pt (authors' planner)": ("source", {"mpc_planner": "authors"}),
            "pi_mpc_on_Pt (authors' planner)": ("oracle", {"mpc_planner": "authors"}),
            "pi_t_on_Pt (authors' planner)": (
                "transfer_known",
                {"mpc_planner": "authors"},
            ),
            "pi_s_on_Pt": "source",
            "pi_mpc_on_Pt": "oracle",
            "pi_t_on_Pt": "transfer_known",
        },
    ),
}
RL = {
    "known": Table(
        "ppo",
        "Table II(a): RL, known F_A, F_B",
        paper_values.RL_KNOWN,
        {
            "pi_s_on_Pt": "source",
            "pi_s_star": "pi_s_star",
            "pi_t": "transfer_known",
            "pi_t_minus": "pi_t_minus",
            "pi_t_plus": "pi_t_plus",
        },
    ),
    "identified": Table(
        "ppo",
        "Table II(b): RL, F_A, F_B identified from data",
        paper_values.RL_IDENTIFIED,
        {
            "pi_s_on_Pt": "source",
            "pi_s_star": "pi_s_star",
            "pi_t": "transfer_identified",
            "pi_t_minus": "pi_t_minus_identified",
            "pi_t_plus": "pi_t_plus_identified",
        },
    ),
}
TABLES = (*CLASSICAL, "rl")
"""Every table ``jaxtransfer reproduce --tables`` accepts."""
CURVES_FILE = "rl_learning_curves.npz"
FIGURES = {
    "known": "learning_curves.png",
    "identified": "learning_curves_identified.png",
}


def classical_table(
    name: str,
    preset: str = "paper",
    seed: int = 0,
    systems: Sequence[str] = (),
    rows: Sequence[str] = (),
) -> dict:
    """Table ``name`` (``"lqr"`` or ``"mpc"``): ``{"systems": {system: {row: cell}},
    "settings": {system: {run: settings}}, ...}`` for ``rows`` (all by default) of
    ``systems`` (every registered system with a paper fault by default); ``run`` names
    the SweepConfig fields a group of rows ran with (``"default"`` for none)."""
    table = CLASSICAL[name]
    systems = tuple(systems) or _with_paper_fault()
    chosen = {row: table.rows[row] for row in (rows or table.rows)}
    experiment = CONTROLLERS[table.controller]
    result = {"table": name, "preset": preset, "seed": seed, "systems": {}}
    settings = {}
    for system in systems:
        runs, cells, used = {}, {}, {}
        for row, spec in chosen.items():
            policy, fields = (spec, {}) if isinstance(spec, str) else spec
            key = tuple(sorted(fields.items()))
            if key not in runs:
                runs[key] = paper.classical(
                    system, table.controller, preset, seed, **fields
                )
                label = ", ".join(f"{k}={v}" for k, v in key) or "default"
                config = paper.paper_config(
                    system, table.controller, preset, seed, **fields
                )
                used[label] = config
            cells[row] = cell(runs[key][f"returns_{policy}"])
        result["systems"][system] = cells
        if experiment.settings is not None:
            env = tasks.make(system, preset)
            settings[system] = {
                label: experiment.settings(env, config)
                for label, config in used.items()
            }
    if settings:
        result["settings"] = settings
    return result


def _with_paper_fault() -> tuple[str, ...]:
    return tuple(s for s in tasks.names() if tasks.settings(s).paper_fault is not None)


def rl_tables(
    preset: str = "paper",
    seed: int = 0,
    systems: Sequence[str] = (),
    seeds: int = 5,
    budget_scale: float = 1.0,
    *,
    source_episodes: int = 1,
    target_episodes: int = 5,
    progress: Callable[[str], None] | None = None,
) -> tuple[dict, dict, dict]:
    """Tables II(a) (known fault) and II(b) (identified), sharing the trained ``pi_s``.

    Returns:
        ``(known, identified, curves)``: two tables ``{"table", "preset", "seed",
        "seeds", "budget_scale", "systems": {system: {row: cell}}, "details": {system:
        ...}}`` and ``{"<system>__<name>": array}`` learning curves (``ep_rew_mean``
        per update, ``(seeds, U)``, with ``timesteps: (U,)`` and the evaluations
        marked on the figure).
    """
    systems = tuple(systems) or _with_paper_fault()
    tables = {
        variant: {
            "table": f"rl_{variant}",
            "preset": preset,
            "seed": seed,
            "seeds": seeds,
            "budget_scale": budget_scale,
            "systems": {},
            "details": {},
        }
        for variant in RL
    }
    curves = {}
    for system in systems:
        start = time.perf_counter()
        arrays = paper.reinforcement(
            system,
            preset,
            seed,
            seeds,
            budget_scale,
            source_episodes=source_episodes,
            target_episodes=target_episodes,
        )
        details = _rl_details(system, preset, seed, budget_scale, arrays)
        details["source_episodes"], details["target_episodes"] = (
            source_episodes,
            target_episodes,
        )
        details["wall_time_s"] = round(time.perf_counter() - start, 2)
        for variant, table in RL.items():
            tables[variant]["systems"][system] = {
                row: rl_cell(arrays[f"returns_{policy}"])
                for row, policy in table.rows.items()
            }
            tables[variant]["details"][system] = details
        curves |= _rl_curves(system, arrays)
        if progress is not None:
            progress(f"[rl] {system}: {details['wall_time_s']} s")
    return tables["known"], tables["identified"], curves


def _rl_details(system, preset, seed, budget_scale, arrays) -> dict:
    as_list = lambda key: np.asarray(arrays[key]).tolist()  # noqa: E731
    env = tasks.make(system, preset)
    config = paper.paper_config(
        system,
        "ppo",
        preset,
        seed,
        source_budget_scale=budget_scale,
        finetune_budget_scale=budget_scale,
    )
    settings = CONTROLLERS["ppo"].settings(env, config)["source"]
    steps = settings.pop("steps_per_run")
    details = {
        "config": settings,
        "steps_per_run": steps,
        "pi_s_on_Ps": rl_cell(arrays["returns_source_nominal"]),
        "identification": {
            "A_s": as_list("source_A_hat"),
            "B_s": as_list("source_B_hat"),
            "A_t": as_list("identified_A_t"),
            "B_t": as_list("identified_B_t"),
            "F_A": as_list("identified_F_A"),
            "F_B": as_list("identified_F_B"),
            "fit_source": {
                k: as_list(f"source_fit_{k}") for k in ("rank", "condition", "residual")
            },
            "fit_target": {
                "rank": as_list("identified_rank"),
                "condition": as_list("identified_condition"),
                "residual": as_list("identified_residual"),
            },
        },
    }
    for variant in RL:
        suffix = "" if variant == "known" else "_identified"
        details[f"transform_{variant}"] = {
            "S": as_list(f"transform_{variant}_S"),
            "M": as_list(f"transform_{variant}_M"),
        }
        details[f"transform_{variant}_after_pi_t_plus"] = {
            "S": as_list(f"transform_after_pi_t_plus{suffix}_S"),
            "M": as_list(f"transform_after_pi_t_plus{suffix}_M"),
        }
    return details


def _rl_curves(system: str, arrays: dict) -> dict:
    curves = {
        "timesteps": arrays["timesteps"],
        "source": arrays["source_curve"],
        "pi_s_star": arrays["train_curve_pi_s_star"],
        "pi_s_on_Pt": arrays["returns_source"].mean(axis=1),
    }
    for variant in RL:
        suffix = "" if variant == "known" else "_identified"
        curves |= {
            f"{variant}_pi_t": arrays[f"returns_transfer_{variant}"].mean(axis=1),
            f"{variant}_pi_t_minus": arrays[f"train_curve_pi_t_minus{suffix}"],
            f"{variant}_pi_t_plus": arrays[f"train_curve_pi_t_plus{suffix}"],
        }
    return {f"{system}__{name}": value for name, value in curves.items()}


def reproduce(
    tables: Sequence[str],
    out: Path | str,
    *,
    preset: str = "paper",
    seed: int = 0,
    systems: Sequence[str] = (),
    seeds: int = 5,
    budget_scale: float = 0.25,
    command: str = "",
    plot: bool = True,
    progress: Callable[[str], None] | None = print,
) -> list[Path]:
    """Compute ``tables`` and write ``<out>/<table>.{json,md}``; for ``rl`` also
    ``rl_learning_curves.npz`` and (with ``plot``) the learning-curve figures.

    Returns:
        The Markdown files written.

    Raises:
        ValueError: for an unknown table, or a system without a paper fault.
    """
    out = Path(out)
    unknown = [name for name in tables if name not in TABLES]
    if unknown:
        raise ValueError(f"unknown table {unknown[0]!r}; choose from {TABLES}")
    systems = tuple(systems) or _with_paper_fault()
    for system in systems:
        if tasks.settings(system).paper_fault is None:
            raise ValueError(f"system {system!r} has no paper fault to reproduce")
    written = []
    made_at = {"commit": _io.git_commit(), "machine": _io.machine()}
    for name in tables:
        start = time.perf_counter()
        if progress is not None:
            progress(f"[{name}] {', '.join(systems)} ({preset} preset) ...")
        if name == "rl":
            known, identified, curves = rl_tables(
                preset, seed, systems, seeds, budget_scale, progress=progress
            )
            _io.save_npz_atomic(
                out / CURVES_FILE, systems=np.asarray(list(systems)), **curves
            )
            results = {"known": known, "identified": identified}
        else:
            results = {None: classical_table(name, preset, seed, systems)}
        wall = round(time.perf_counter() - start, 2)
        for variant, result in results.items():
            table = CLASSICAL[name] if variant is None else RL[variant]
            stem = name if variant is None else f"rl_{variant}"
            result.update(made_at, command=command, wall_time_s=wall)
            write_table(result, table.paper, out, stem, table.title)
            written.append(out / f"{stem}.md")
        if name == "rl" and plot:
            from jaxtransfer.plotting import plot_learning_curves

            for variant, figure in FIGURES.items():
                plot_learning_curves(out / CURVES_FILE, out / figure, variant)
        if progress is not None:
            progress(f"[{name}] wrote {out} in {wall} s")
    return written

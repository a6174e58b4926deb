"""Cells and the one Markdown renderer of the paper's tables.

A classical cell (:func:`cell`) summarises one evaluation's episode returns; an RL cell
(:func:`rl_cell`) the per-seed means of several training seeds. :func:`markdown` writes
either kind beside the paper's printed value, and says where the paper has none.
"""

import json
from pathlib import Path

import numpy as np

from jaxtransfer import _io


def cell(returns) -> dict:
    """``{"mean", "std", "returns"}`` of episode returns (std with ddof=0, as numpy's)."""
    returns = np.asarray(returns, np.float64).ravel()
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "returns": [float(r) for r in returns],
    }


def rl_cell(returns) -> dict:
    """A cell from ``returns: (seeds, episodes)`` of deterministic evaluations.

    ``mean``/``std``/``returns`` are :func:`cell` of the per-seed means (so ``std`` is
    the spread across seeds, ddof 0, also given as ``seed_std``); ``episode_std`` is
    each seed's std over its episodes (what the paper's one-seed ``±`` measures) and
    ``episode_returns`` the raw values.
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


def within(ours: float, paper: float, rel: float, abs_: float) -> bool:
    """Whether ``ours`` is within ``rel`` (relative) or ``abs_`` (absolute) of ``paper``."""
    return abs(ours - paper) <= max(rel * abs(paper), abs_)


def _ours(cell_: dict) -> str:
    if "seed_means" in cell_:
        episode_std = float(np.mean(cell_["episode_std"]))
        return f"{cell_['mean']:.2f} ± {cell_['seed_std']:.2f} [{episode_std:.2f}]"
    return f"{cell_['mean']:.2f} ± {cell_['std']:.2f}"


def _on(machine: dict | None) -> str:
    """Where a table was made: the PPO cells depend on the CPU's float arithmetic
    (docs/paper.md), so the header names it."""
    if not machine:
        return ""
    return f", on {machine['processor'] or 'an unnamed CPU'} with jax {machine['jax']}"


def markdown(result: dict, paper: dict, title: str) -> str:
    """The Markdown of one table: per row and system, ours beside the paper's value.

    Args:
        result: ``{"preset", "seed", "commit", "command", "systems": {system: {row:
            cell}}}``, plus ``"seeds"`` and ``"budget_scale"`` for RL tables and
            optionally ``"machine"`` (``jaxtransfer._io.machine()``).
        paper: ``{system: {row: (mean, std)}}`` as printed; a system missing from it
            shows "–" for the paper's value.
        title: the heading.
    """
    systems = list(result["systems"])
    rows = list(next(iter(result["systems"].values())))
    rl = "seeds" in result
    if rl:
        what = (
            f"{result['seeds']} training seeds, budget scale {result['budget_scale']}. "
            "Each cell: ours, mean over seeds of the 10-episode mean ± std across "
            "seeds [mean within-seed episode std] / paper (one seed, mean ± std over "
            "episodes)."
        )
    else:
        what = "Each cell: ours (mean ± std over episodes) / paper."
    lines = [
        f"# {title}",
        "",
        f"Preset `{result['preset']}`, seed {result['seed']}, commit "
        f"{result.get('commit', 'unknown')}{_on(result.get('machine'))}. {what}",
        "",
    ]
    missing = [s for s in systems if s not in paper]
    if missing:
        lines += [f"No paper values for {', '.join(missing)}.", ""]
    lines += [
        "| row | " + " | ".join(systems) + " |",
        "|---|" + "---|" * len(systems),
    ]
    for row in rows:
        cells = []
        for system in systems:
            printed = paper.get(system, {}).get(row)
            theirs = "–" if printed is None else f"{printed[0]} ± {printed[1]}"
            cells.append(f"{_ours(result['systems'][system][row])} / {theirs}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    if rl:
        lines += ["", "Per-seed means:", ""]
        for system in systems:
            for row in rows:
                values = ", ".join(
                    f"{v:.2f}" for v in result["systems"][system][row]["seed_means"]
                )
                lines.append(f"- {system} {row}: {values}")
    lines += ["", f"Command: `{result.get('command', '')}`", ""]
    return "\n".join(lines)


def write_table(result: dict, paper: dict, out_dir: Path, name: str, title: str):
    """Write ``{name}.json`` (the result) and ``{name}.md`` (:func:`markdown`)."""
    out_dir = Path(out_dir)
    _io.write_atomic(out_dir / f"{name}.json", json.dumps(result, indent=1) + "\n")
    _io.write_atomic(out_dir / f"{name}.md", markdown(result, paper, title))

"""Shared pieces of the table reproductions: cell summaries and the JSON/Markdown writers."""

import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from jaxtransfer.systems import NAMES


def cell(returns) -> dict:
    """``{"mean", "std", "returns"}`` of episode returns (std with ddof=0, as numpy's)."""
    returns = np.asarray(returns, np.float64).ravel()
    return {
        "mean": float(returns.mean()),
        "std": float(returns.std()),
        "returns": [float(r) for r in returns],
    }


def git_commit() -> str:
    """The current commit of the source tree, or ``"unknown"`` outside a checkout."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            check=True,
        )
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def within(ours: float, paper: float, rel: float, abs_: float) -> bool:
    """Whether ``ours`` is within ``rel`` (relative) or ``abs_`` (absolute) of ``paper``."""
    return abs(ours - paper) <= max(rel * abs(paper), abs_)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
    os.replace(tmp, path)


def write_table(
    result: dict, paper: dict, out_dir: Path, name: str, title: str
) -> None:
    """Write ``{name}.json`` (the result) and ``{name}.md`` (ours beside the paper's).

    ``result["systems"][system][row]`` is a :func:`cell`; ``paper[system][row]`` is the
    printed ``(mean, std)``.
    """
    write_atomic(out_dir / f"{name}.json", json.dumps(result, indent=1) + "\n")
    systems = [s for s in NAMES if s in result["systems"]]
    rows = list(next(iter(paper.values())))
    lines = [
        f"# {title}",
        "",
        f"Preset `{result['preset']}`, seed {result['seed']}, commit {result['commit']}. "
        "Each cell: ours (mean ± std over episodes) / paper.",
        "",
        "| row | " + " | ".join(systems) + " |",
        "|---|" + "---|" * len(systems),
    ]
    for row in rows:
        cells = []
        for system in systems:
            ours = result["systems"][system][row]
            p_mean, p_std = paper[system][row]
            cells.append(f"{ours['mean']:.2f} ± {ours['std']:.2f} / {p_mean} ± {p_std}")
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    lines += ["", f"Command: `{result['command']}`", ""]
    write_atomic(out_dir / f"{name}.md", "\n".join(lines))

"""Figures of a sweep, regenerated from its saved ``arrays.npz`` alone (no recomputation)."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtransfer.metrics import normalised_jumpstart, time_to_threshold  # noqa: E402

VARIANTS = {
    "transfer_known": "π_t, known F",
    "transfer_identified": "π_t, identified F",
}


def _sweeps(folder: Path) -> dict[tuple[str, str], dict]:
    """``{(system, controller): arrays}`` of every ``<system>/<controller>/arrays.npz``."""
    found = {}
    for path in sorted(folder.glob("*/*/arrays.npz")):
        with np.load(path) as data:
            found[path.parent.parent.name, path.parent.name] = {
                k: data[k] for k in data.files
            }
    return found


def _normalised(arrays: dict, variant: str) -> np.ndarray:
    J = lambda name: arrays[f"returns_{name}"].mean(-1)  # noqa: E731
    values = np.asarray(normalised_jumpstart(J(variant), J("source"), J("oracle")))
    return np.where(arrays["oracle_valid"].astype(bool), values, np.nan)


def plot_sweep(folder: str | Path) -> list[Path]:
    """Write ``jumpstart_distributions.png``, ``jumpstart_vs_magnitude.png`` and, for
    RL sweeps, ``time_to_threshold.png``.

    Normalised jumpstart ``(J_t - J_s)/(J_oracle - J_s)`` per system and controller
    (1 = as good as the oracle, 0 = no gain, < 0 = negative transfer), clipped to
    ``[-1, 1.5]`` for display; faults with an invalid oracle are left out.

    Raises:
        FileNotFoundError: when ``folder`` holds no sweep.
    """
    folder = Path(folder)
    sweeps = _sweeps(folder)
    if not sweeps:
        raise FileNotFoundError(f"no <system>/<controller>/arrays.npz under {folder}")
    keys = list(sweeps)
    bins = np.linspace(-1, 1.5, 51)

    fig, axes = plt.subplots(
        1, len(keys), figsize=(3.2 * len(keys), 2.6), squeeze=False
    )
    for ax, key in zip(axes[0], keys, strict=True):
        for variant, label in VARIANTS.items():
            values = np.clip(_normalised(sweeps[key], variant), bins[0], bins[-1])
            ax.hist(values[np.isfinite(values)], bins=bins, alpha=0.6, label=label)
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"{key[0]} / {key[1]} ({len(values)} faults)", fontsize=9)
        ax.set_xlabel("normalised jumpstart")
    axes[0, 0].set_ylabel("faults")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    distributions = folder / "jumpstart_distributions.png"
    fig.savefig(distributions, dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(
        1, len(keys), figsize=(3.2 * len(keys), 2.6), squeeze=False
    )
    for ax, key in zip(axes[0], keys, strict=True):
        arrays = sweeps[key]
        for variant, label in VARIANTS.items():
            values = np.clip(_normalised(arrays, variant), bins[0], bins[-1])
            ax.scatter(arrays["fault_magnitude"], values, s=3, alpha=0.5, label=label)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(f"{key[0]} / {key[1]}", fontsize=9)
        ax.set_xlabel("||F_A - I|| + ||F_B - I||")
    axes[0, 0].set_ylabel("normalised jumpstart")
    axes[0, 0].legend(fontsize=7, markerscale=3)
    fig.tight_layout()
    magnitude = folder / "jumpstart_vs_magnitude.png"
    fig.savefig(magnitude, dpi=120)
    plt.close(fig)
    written = [distributions, magnitude]
    rl = [key for key in keys if "curve_steps" in sweeps[key]]
    if rl:
        written.append(
            _plot_time_to_threshold(folder, {key: sweeps[key] for key in rl})
        )
    return written


FINE_TUNES = {"pi_s_star": "π_s*", "pi_t_minus": "π_t^-", "pi_t_plus": "π_t^+"}


def _plot_time_to_threshold(folder: Path, sweeps: dict) -> Path:
    """Fraction of faults whose fine-tuning curve has reached the threshold, by step."""
    fig, axes = plt.subplots(
        1, len(sweeps), figsize=(3.2 * len(sweeps), 2.6), squeeze=False
    )
    for ax, (key, arrays) in zip(axes[0], sweeps.items(), strict=True):
        steps = arrays["curve_steps"]
        J_s = arrays["returns_source"].mean(-1)
        J_o = arrays["returns_oracle"].mean(-1)
        ok = arrays["oracle_valid"].astype(bool)
        for variant, label in FINE_TUNES.items():
            step, reached = time_to_threshold(
                arrays[f"curve_{variant}"], steps, J_s, J_o
            )
            step, reached = np.asarray(step), np.asarray(reached) & ok
            share = [(reached & (step <= s)).sum() / max(ok.sum(), 1) for s in steps]
            ax.step(steps, share, where="post", label=label)
        ax.set_title(f"{key[0]} / {key[1]} ({len(J_s)} faults)", fontsize=9)
        ax.set_xlabel("fine-tuning steps")
        ax.set_ylim(0, 1)
    axes[0, 0].set_ylabel("reached 90 % of the gap")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    path = folder / "time_to_threshold.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def summary_table(folder: str | Path) -> str:
    """A Markdown table of every ``summary.json`` under ``folder``."""
    lines = [
        "| system | controller | faults | positive transfer (known / identified) | "
        "median normalised jumpstart (known / identified) | identified beats CE | flags |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(Path(folder).glob("*/*/summary.json")):
        s = json.loads(path.read_text())
        known, ident = s["transfer_known"], s["transfer_identified"]
        med = lambda v: v["normalised_jumpstart"].get("q50", float("nan"))  # noqa: E731
        flags = ", ".join(f"{k} {v}" for k, v in s["flags"].items() if v) or "none"
        lines.append(
            f"| {path.parent.parent.name} | {path.parent.name} | {s['faults']} | "
            f"{known['positive_transfer_rate']:.3f} / {ident['positive_transfer_rate']:.3f} | "
            f"{med(known):.3f} / {med(ident):.3f} | "
            f"{ident.get('beats_certainty_equivalent_rate', float('nan')):.3f} | {flags} |"
        )
    return "\n".join(lines) + "\n"

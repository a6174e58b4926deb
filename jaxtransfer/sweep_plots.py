"""Figures of a sweep, regenerated from its saved ``arrays.npz`` alone (no recomputation)."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxtransfer.metrics import normalised_jumpstart  # noqa: E402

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
    """Write ``jumpstart_distributions.png`` and ``jumpstart_vs_magnitude.png``.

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
    return [distributions, magnitude]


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
            f"{ident['beats_certainty_equivalent_rate']:.3f} | {flags} |"
        )
    return "\n".join(lines) + "\n"

"""Figures from saved arrays only: nothing here trains or simulates."""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jaxtransfer.systems import NAMES

_TITLES = {
    "temperature": "Temperature",
    "spring_mass": "Spring",
    "pendulum": "Pendulum",
    "cartpole": "Cartpole",
}
_FINE_TUNES = (
    ("pi_s_star", r"$\pi_s^*$ on $P_t$", "tab:orange"),
    ("{variant}_pi_t_minus", r"$\pi_t^-$ on $P_t$", "tab:green"),
    ("{variant}_pi_t_plus", r"$\pi_t^+$ on $P_t$", "tab:red"),
)


def _mean_band(ax, steps, curves, label, color):
    """Mean over seeds and a min-max band; ``curves: (seeds, U)`` (NaN before the
    first finished episode)."""
    curves = np.asarray(curves, np.float64)
    seen = ~np.all(np.isnan(curves), axis=0)
    steps, curves = steps[seen], curves[:, seen]
    ax.plot(steps, np.nanmean(curves, axis=0), color=color, label=label)
    ax.fill_between(
        steps,
        np.nanmin(curves, axis=0),
        np.nanmax(curves, axis=0),
        color=color,
        alpha=0.2,
    )


def plot_learning_curves(npz_path, png_path, variant: str = "known") -> None:
    """The paper's learning-curve figure from :func:`~jaxtransfer.tables.rl.rl_tables`'
    saved curves.

    One panel per system: ``ep_rew_mean`` of ``pi_s`` training on ``P_s``, a vertical
    line at the fault (the source's last step), then ``pi_s*``, ``pi_t^-`` and
    ``pi_t^+`` fine-tuning on ``P_t`` shifted right by the source's budget; lines are
    means over seeds, bands min-max over seeds. ``pi_t``'s deterministic evaluation
    (and ``pi_s``'s on ``P_t``) is marked at the fault, mean and std over seeds.

    Args:
        npz_path: the ``.npz`` of curves. png_path: the figure to write.
        variant: ``"known"`` or ``"identified"``: which transform's fine-tunes to show.

    Raises:
        ValueError: for an unknown ``variant`` or a file without that variant's curves.
    """
    if variant not in ("known", "identified"):
        raise ValueError(f"variant must be 'known' or 'identified', got {variant!r}")
    with np.load(npz_path) as data:
        arrays = {key: data[key] for key in data.files}
    systems = [s for s in NAMES if f"{s}__timesteps" in arrays]
    if not systems or f"{systems[0]}__{variant}_pi_t" not in arrays:
        raise ValueError(f"{npz_path} holds no {variant!r} learning curves")
    fig = Figure(figsize=(4.0 * len(systems), 3.2), layout="constrained")
    axes = fig.subplots(1, len(systems), squeeze=False)[0]
    for ax, system in zip(axes, systems, strict=True):
        get = lambda name, s=system: arrays[f"{s}__{name}"]
        steps = get("timesteps").astype(np.float64)
        fault_step = steps[-1]
        _mean_band(ax, steps, get("source"), r"$\pi_s$ on $P_s$", "tab:blue")
        ax.axvline(
            fault_step, color="black", linestyle="--", linewidth=1, label="fault"
        )
        for name, label, color in _FINE_TUNES:
            curves = get(name.format(variant=variant))
            _mean_band(ax, fault_step + steps, curves, label, color)
        for name, label, marker in (
            (f"{variant}_pi_t", r"$\pi_t$ on $P_t$", "*"),
            ("pi_s_on_Pt", r"$\pi_s$ on $P_t$", "x"),
        ):
            values = get(name)
            ax.errorbar(
                [fault_step],
                [values.mean()],
                yerr=[values.std()],
                color="black",
                marker=marker,
                markersize=9,
                linestyle="none",
                capsize=3,
                label=label,
            )
        ax.set_title(_TITLES.get(system, system))
        ax.set_xlabel("Learning time steps")
    axes[0].set_ylabel("Mean episodic reward")
    axes[0].legend(fontsize=7, loc="lower left")
    Path(png_path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=150)

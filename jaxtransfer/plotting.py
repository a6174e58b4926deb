"""Every figure, from saved arrays only: nothing here trains or simulates.

Figures are drawn on :class:`matplotlib.figure.Figure` objects (no ``pyplot``, no
backend chosen at import), so plotting works headless and leaves a user's matplotlib
state alone.
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jaxtransfer import metrics, tasks


def _title(system: str) -> str:
    """A registered system's display title, else its name."""
    if system in tasks.names():
        return tasks.settings(system).title or system
    return system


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
    names = arrays.get(
        "systems",
        [k[: -len("__timesteps")] for k in arrays if k.endswith("__timesteps")],
    )
    systems = [str(s) for s in names if f"{s}__timesteps" in arrays]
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
        ax.set_title(_title(system))
        ax.set_xlabel("Learning time steps")
    axes[0].set_ylabel("Mean episodic reward")
    axes[0].legend(fontsize=7, loc="lower left")
    Path(png_path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=150)


TRANSFERS = {
    "transfer_known": "π_t, known F",
    "transfer_identified": "π_t, identified F",
}
FINE_TUNES = {"pi_s_star": "π_s*", "pi_t_minus": "π_t^-", "pi_t_plus": "π_t^+"}
OUTCOMES = (("positive", "tab:green"), ("tie", "tab:gray"), ("harmful", "tab:red"))


def load_sweeps(paths) -> dict[tuple[str, str], dict]:
    """``{(system, controller): arrays}`` of ``<system>/<controller>/arrays.npz`` files."""
    found = {}
    for path in paths:
        path = Path(path)
        with np.load(path) as data:
            found[path.parent.parent.name, path.parent.name] = {
                k: data[k] for k in data.files
            }
    return found


def _means(arrays: dict, name: str) -> np.ndarray:
    return arrays[f"returns_{name}"].mean(-1)


def _normalised(arrays: dict, variant: str) -> np.ndarray:
    return metrics.normalised_jumpstart(
        _means(arrays, variant),
        _means(arrays, "source"),
        _means(arrays, "oracle"),
        arrays["oracle_valid"],
    )


def _panels(count: int) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=(3.4 * count, 2.8), layout="constrained")
    return fig, fig.subplots(1, count, squeeze=False)[0]


def plot_sweep(folder: str | Path, paths) -> list[Path]:
    """Write the sweep figures into ``folder`` from the sweeps' ``paths``
    (``<system>/<controller>/arrays.npz``):

    - ``transfer_outcomes.png``: per deployed policy, the positive / tie / harmful
      shares against ``pi_s`` with 95 % bootstrap intervals (faults where both
      diverged left out);
    - ``jumpstart_distributions.png`` and ``jumpstart_vs_magnitude.png``: the
      normalised jumpstart ``(J_t - J_s)/(J_oracle - J_s)`` where it is defined (the
      oracle valid and better than ``pi_s`` by the tolerance), clipped to ``[-1, 1.5]``
      for display;
    - for RL sweeps ``time_to_threshold.png``: the fraction of faults whose
      evaluation curve has reached the threshold, by fine-tuning step, with intervals;
    - for sweeps with the strategies, ``forecast_calibration.png`` (each candidate's
      forecast jumpstart against its realised one, and its interval's coverage) and
      ``selected_choices.png`` (what the gate deployed, by fault magnitude).

    Raises:
        FileNotFoundError: when ``paths`` is empty.
    """
    folder = Path(folder)
    sweeps = load_sweeps(paths)
    if not sweeps:
        raise FileNotFoundError(f"no <system>/<controller>/arrays.npz under {folder}")
    keys = list(sweeps)
    written = [_plot_outcomes(folder, sweeps)]
    bins = np.linspace(-1, 1.5, 51)

    fig, axes = _panels(len(keys))
    for ax, key in zip(axes, keys, strict=True):
        for variant, label in TRANSFERS.items():
            values = _normalised(sweeps[key], variant)
            defined = np.isfinite(values)
            ax.hist(
                np.clip(values[defined], bins[0], bins[-1]),
                bins=bins,
                alpha=0.6,
                label=f"{label} ({defined.sum()} defined)",
            )
        ax.axvline(0, color="k", lw=0.8)
        ax.set_title(f"{key[0]} / {key[1]} ({len(values)} faults)", fontsize=9)
        ax.set_xlabel("normalised jumpstart")
    axes[0].set_ylabel("faults")
    axes[0].legend(fontsize=7)
    written.append(folder / "jumpstart_distributions.png")
    fig.savefig(written[-1], dpi=120)

    fig, axes = _panels(len(keys))
    for ax, key in zip(axes, keys, strict=True):
        arrays = sweeps[key]
        for variant, label in TRANSFERS.items():
            values = np.clip(_normalised(arrays, variant), bins[0], bins[-1])
            ax.scatter(arrays["fault_magnitude"], values, s=3, alpha=0.5, label=label)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(f"{key[0]} / {key[1]}", fontsize=9)
        ax.set_xlabel("||F_A - I|| + ||F_B - I||")
    axes[0].set_ylabel("normalised jumpstart")
    axes[0].legend(fontsize=7, markerscale=3)
    written.append(folder / "jumpstart_vs_magnitude.png")
    fig.savefig(written[-1], dpi=120)
    rl = {
        key: arrays
        for key, arrays in sweeps.items()
        if "eval_curve_pi_s_star" in arrays
    }
    if rl:
        written.append(_plot_time_to_threshold(folder, rl))
    gated = {k: a for k, a in sweeps.items() if "selected_choice" in a}
    if gated:
        written += [_plot_forecasts(folder, gated), _plot_choices(folder, gated)]
    return written


def _plot_outcomes(folder: Path, sweeps: dict) -> Path:
    """Positive / tie / harmful shares per deployed policy, with intervals."""
    fig, axes = _panels(len(sweeps))
    for ax, ((system, controller), arrays) in zip(axes, sweeps.items(), strict=True):
        deployed = [
            k[8:]
            for k in arrays
            if k.startswith("returns_")
            and k[8:] not in ("source", "oracle", "source_nominal")
        ]
        centres = np.arange(len(deployed))
        shares = [
            metrics.outcome_rates(
                metrics.outcomes(
                    _means(arrays, name),
                    _means(arrays, "source"),
                    arrays[f"diverged_{name}"],
                    arrays["diverged_source"],
                )
            )
            for name in deployed
        ]
        for offset, (outcome, color) in zip((-0.27, 0.0, 0.27), OUTCOMES, strict=True):
            rates, lows, highs = [], [], []
            for share in shares:
                entry = share[outcome]
                rates.append(entry["rate"] or 0.0)
                low, high = entry["ci"] or (0.0, 0.0)
                lows.append(rates[-1] - low)
                highs.append(high - rates[-1])
            ax.bar(
                centres + offset,
                rates,
                width=0.27,
                color=color,
                yerr=[lows, highs],
                capsize=2,
                label=outcome,
            )
        ax.set_xticks(centres, deployed, rotation=30, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_title(f"{system} / {controller}", fontsize=9)
    axes[0].set_ylabel("share of faults vs π_s")
    axes[0].legend(fontsize=7)
    path = folder / "transfer_outcomes.png"
    fig.savefig(path, dpi=120)
    return path


def _plot_time_to_threshold(folder: Path, sweeps: dict) -> Path:
    """Fraction of faults whose evaluation curve has reached the threshold, by step
    (faults with a defined gap), with 95 % bootstrap bands."""
    fig, axes = _panels(len(sweeps))
    for ax, (key, arrays) in zip(axes, sweeps.items(), strict=True):
        steps = arrays["curve_steps"]
        J_s, J_o = _means(arrays, "source"), _means(arrays, "oracle")
        defined = metrics.gap_defined(J_s, J_o, arrays["oracle_valid"])
        for variant, label in FINE_TUNES.items():
            step, reached = metrics.time_to_threshold(
                arrays[f"eval_curve_{variant}"][defined],
                steps,
                J_s[defined],
                J_o[defined],
            )
            curve = metrics.reached_by(step, reached, steps)
            if not curve.get("faults"):
                continue
            (line,) = ax.step(steps, curve["fraction"], where="post", label=label)
            ax.fill_between(
                steps,
                curve["ci_low"],
                curve["ci_high"],
                step="post",
                color=line.get_color(),
                alpha=0.2,
            )
        ax.axhline(0.5, color="k", lw=0.5, ls=":")
        ax.set_title(f"{key[0]} / {key[1]} ({int(defined.sum())} faults)", fontsize=9)
        ax.set_xlabel("fine-tuning steps")
        ax.set_ylim(0, 1)
    axes[0].set_ylabel("reached 90 % of the gap")
    axes[0].legend(fontsize=7)
    path = folder / "time_to_threshold.png"
    fig.savefig(path, dpi=120)
    return path


def _symlog(values: np.ndarray, scale: float) -> np.ndarray:
    """``sign(v) log10(1 + |v| / scale)``: jumpstarts of many magnitudes on one axis."""
    return np.sign(values) * np.log10(1.0 + np.abs(values) / scale)


def _plot_forecasts(folder: Path, sweeps: dict) -> Path:
    """Forecast vs realised jumpstart per candidate (symmetric log axes, faults where
    neither ``pi_s`` nor the candidate diverged), with each interval's coverage."""
    from jaxtransfer.experiments import safety

    fig, axes = _panels(len(sweeps))
    for ax, (key, arrays) in zip(axes, sweeps.items(), strict=True):
        J_s = _means(arrays, "source")
        scale = float(np.median(metrics.tolerance(J_s)))
        for c in safety.candidates_in(arrays):
            name = safety.ARRAY_NAMES.get(c, c)
            realised = _means(arrays, name)
            bounded = ~arrays[f"diverged_{name}"] & ~arrays["diverged_source"]
            low, high = arrays[f"forecast_{c}_low"], arrays[f"forecast_{c}_high"]
            covered = np.mean((realised >= low) & (realised <= high))
            predicted = arrays[f"forecast_{c}"] - arrays["forecast_source"]
            ax.scatter(
                _symlog(predicted[bounded], scale),
                _symlog((realised - J_s)[bounded], scale),
                s=2,
                alpha=0.4,
                label=f"{c} (covered {covered:.1%})",
            )
        lim = ax.get_xlim()
        ax.plot(lim, lim, color="k", lw=0.6)
        ax.set_title(f"{key[0]} / {key[1]}", fontsize=9)
        ax.set_xlabel(f"forecast jumpstart (symlog, scale {scale:.2g})")
    axes[0].set_ylabel("realised jumpstart (symlog)")
    axes[0].legend(fontsize=6, markerscale=4)
    path = folder / "forecast_calibration.png"
    fig.savefig(path, dpi=120)
    return path


def _plot_choices(folder: Path, sweeps: dict) -> Path:
    """The share of faults on which ``selected`` deployed each candidate (or kept
    ``pi_s``), in bins of fault magnitude."""
    from jaxtransfer.experiments import safety

    fig, axes = _panels(len(sweeps))
    for ax, (key, arrays) in zip(axes, sweeps.items(), strict=True):
        names = ["keep π_s", *safety.candidates_in(arrays)]
        magnitude = arrays["fault_magnitude"]
        edges = np.quantile(magnitude, np.linspace(0, 1, 9))
        bins = np.clip(np.searchsorted(edges, magnitude, side="right") - 1, 0, 7)
        filled = np.unique(bins)  # few or tied magnitudes leave some octiles empty
        centres = 0.5 * (edges[1:] + edges[:-1])[filled]
        choice = arrays["selected_choice"]
        shares = np.array(
            [
                [np.mean(choice[bins == b] == i) for b in filled]
                for i in range(-1, len(names) - 1)
            ]
        )
        ax.stackplot(centres, shares, labels=names, alpha=0.8)
        ax.set_ylim(0, 1)
        ax.set_title(f"{key[0]} / {key[1]}", fontsize=9)
        ax.set_xlabel("||F_A - I|| + ||F_B - I|| (octile centres)")
    axes[0].set_ylabel("share of faults")
    axes[0].legend(fontsize=6, loc="lower left")
    path = folder / "selected_choices.png"
    fig.savefig(path, dpi=120)
    return path

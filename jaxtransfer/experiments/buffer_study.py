"""How much data identification needs: the LQR sweep with its strategies at several
buffer sizes (the paper's third open question).

Each buffer runs :func:`~jaxtransfer.experiments.run_sweep` into ``out/<buffer>/``;
the table and ``harmful_vs_buffer.png`` compare, per system and buffer, the harmful
rates of the plain transform, CE and ``selected``, what ``selected`` keeps of the best
gain, the forecasts' worst Spearman correlation, and the error of the two fault fits
(the unstructured least squares behind ``plain`` and the structured fit of ``F_A``,
``F_B`` behind ``nonlinear`` and the forecasts):

    python -m jaxtransfer.experiments.buffer_study --out results/sweeps/buffer_study

``--sweep-options`` passes further ``jaxtransfer sweep`` options to every sweep (a
preset with noise, the gate tuned for it):

    python -m jaxtransfer.experiments.buffer_study --sweep-options "--preset noisy
        --fit-rcond gcv --states-per-fault true --gate-margin 2.75 --forecast-width
        4.55" --out results/sweeps/buffer_study_noisy
"""

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from jaxtransfer import _io, metrics, tasks
from jaxtransfer.experiments import SweepConfig, run_sweep, safety
from jaxtransfer.systems.base import linearize

BUFFERS = {
    "10_steps": (1, 10),
    "30_steps": (1, 30),
    "100_steps": (1, 100),
    "1_episode": (1, 0),
    "5_episodes": (5, 0),
}
"""``{label: (buffer_episodes, buffer_steps)}``, smallest first."""


def fit_errors(arrays: dict, B_s: np.ndarray) -> dict[str, float]:
    """Median relative errors of the two fault fits: ``||F_A_hat - F_A|| / ||F_A||``
    and ``||(F_B_hat - F_B) B_s|| / ||F_B B_s||`` (``B_t``'s error: only the range of
    ``B_s`` is identifiable), for the unstructured (``identified``) and the
    structured fit."""
    F_A, B_t = arrays["F_A"], arrays["F_B"] @ B_s
    out = {}
    for name in ("identified", "structured"):
        A_err = np.linalg.norm(arrays[f"{name}_F_A"] - F_A, axis=(-2, -1))
        B_err = np.linalg.norm(arrays[f"{name}_F_B"] @ B_s - B_t, axis=(-2, -1))
        out[f"{name}_F_A"] = float(
            np.median(A_err / np.linalg.norm(F_A, axis=(-2, -1)))
        )
        out[f"{name}_B_t"] = float(
            np.median(B_err / np.linalg.norm(B_t, axis=(-2, -1)))
        )
    return out


def harmful(arrays: dict, name: str) -> dict:
    """The harmful rate of policy ``name`` against ``pi_s`` (with its interval)."""
    J, J_s = arrays[f"returns_{name}"].mean(-1), arrays["returns_source"].mean(-1)
    outcome = metrics.outcomes(
        J, J_s, arrays[f"diverged_{name}"], arrays["diverged_source"]
    )
    return metrics.outcome_rates(outcome)["harmful"]


def row(arrays: dict, B_s: np.ndarray) -> dict:
    """One system and buffer: harmful rates, the gate's report and fit errors."""
    report = safety.report(arrays)
    spearman = [f["spearman_jumpstart"] for f in report["forecasts"].values()]
    return {
        "harmful": {
            "plain": harmful(arrays, "transfer_identified"),
            "ce": harmful(arrays, "certainty_equivalent"),
            "selected": harmful(arrays, "selected"),
        },
        "captured_gain": report["captured_gain"],
        "keeps_pi_s_where_a_candidate_is_better": report[
            "keeps_pi_s_where_a_candidate_is_better"
        ],
        "worst_spearman": min((s for s in spearman if s is not None), default=None),
        "fit_errors": fit_errors(arrays, B_s),
    }


def _cell(entry: dict) -> str:
    if entry["rate"] is None:
        return "–"
    low, high = entry["ci"]
    return f"{100 * entry['rate']:.1f} [{100 * low:.1f}, {100 * high:.1f}]"


def table(results: dict) -> str:
    """Markdown: one row per system and buffer."""
    lines = [
        "| system | buffer | harmful % plain | CE | selected | captured gain | "
        "keeps π_s % | worst Spearman | F_A error LS / structured | B_t error LS / "
        "structured |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for system, buffers in results.items():
        for label, r in buffers.items():
            e, h = r["fit_errors"], r["harmful"]
            gain = r["captured_gain"]["mean"]
            rho = r["worst_spearman"]
            lines.append(
                f"| {system} | {label.replace('_', ' ')} | {_cell(h['plain'])} | "
                f"{_cell(h['ce'])} | {_cell(h['selected'])} | "
                f"{'–' if gain is None else f'{gain:.3f}'} | "
                f"{_cell(r['keeps_pi_s_where_a_candidate_is_better'])} | "
                f"{'–' if rho is None else f'{rho:.3f}'} | "
                f"{e['identified_F_A']:.2g} / {e['structured_F_A']:.2g} | "
                f"{e['identified_B_t']:.2g} / {e['structured_B_t']:.2g} |"
            )
    return "\n".join(lines)


def plot(results: dict, path: Path) -> None:
    """Harmful rate (with intervals) against buffer size, per system."""
    fig = Figure(figsize=(3.4 * len(results), 2.8), layout="constrained")
    axes = fig.subplots(1, len(results), squeeze=False)[0]
    for ax, (system, buffers) in zip(axes, results.items(), strict=True):
        x = np.arange(len(buffers))
        for policy in ("plain", "ce", "selected"):
            entries = [r["harmful"][policy] for r in buffers.values()]
            rates = np.array([100 * (e["rate"] or 0.0) for e in entries])
            ci = np.array([[100 * c for c in (e["ci"] or (0, 0))] for e in entries])
            ax.errorbar(
                x, rates, yerr=[rates - ci[:, 0], ci[:, 1] - rates], capsize=2,
                marker="o", ms=3, label=policy,
            )  # fmt: skip
        ax.axhline(100 * safety.HARM_TARGET, color="k", lw=0.6, ls=":")
        ax.set_xticks(
            x, [b.replace("_", " ") for b in buffers], rotation=30, ha="right"
        )
        ax.set_title(system, fontsize=9)
    axes[0].set_ylabel("harmful % of faults")
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=120)


OWN = ("--system", "--controller", "--family", "--faults", "--seed", "--buffer-episodes",
       "--buffer-steps", "--out", "--workers")  # fmt: skip
"""``jaxtransfer sweep`` options the study sets itself (``--sweep-options`` may not)."""


def sweep_configs(args: argparse.Namespace) -> list[SweepConfig]:
    """One LQR :class:`SweepConfig` per system of the study's ``args``, with its
    ``--sweep-options`` parsed as ``jaxtransfer sweep`` parses them (its buffer set
    per buffer size later)."""
    from jaxtransfer import cli, sweep_command

    options = shlex.split(args.sweep_options)
    own = [o for o in options if o.split("=")[0] in OWN]
    if own:
        raise ValueError(f"--sweep-options may not set {', '.join(own)}")
    argv = ["sweep", "--system", args.system, "--controller", "lqr", "--family",
            args.family, "--faults", str(args.faults), "--seed", str(args.seed),
            *options]  # fmt: skip
    return sweep_command.sweep_configs(cli._parser().parse_args(argv))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--system", default="spring_mass,pendulum")
    parser.add_argument("--family", default="rotation_scale_random")
    parser.add_argument("--faults", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--sweep-options",
        default="",
        help="further `jaxtransfer sweep` options for every sweep, as one string "
        "(e.g. '--preset noisy --fit-rcond gcv'; not " + ", ".join(OWN) + ")",
    )
    parser.add_argument("--out", type=Path, default=Path("results/sweeps/buffer_study"))
    args = parser.parse_args(argv)
    try:
        configs = sweep_configs(args)
    except ValueError as error:
        parser.error(str(error))
    systems = [c.system for c in configs]
    results = {system: {} for system in systems}
    for base in configs:
        system = base.system
        _, B_s = linearize(tasks.make(system, base.preset).system)
        for label, (episodes, steps) in BUFFERS.items():
            config = dataclasses.replace(
                base, buffer_episodes=episodes, buffer_steps=steps
            )
            run_sweep(config, args.out / label)
            with np.load(args.out / label / system / "lqr" / "arrays.npz") as data:
                arrays = {k: data[k] for k in data.files}
            results[system][label] = row(arrays, np.asarray(B_s))
    args.out.mkdir(parents=True, exist_ok=True)
    command = shlex.join(
        ["python", "-m", "jaxtransfer.experiments.buffer_study"]
        + (sys.argv[1:] if argv is None else argv)
    )
    settings = {k: getattr(args, k) for k in ("family", "faults", "seed")}
    settings |= {"system": systems, "buffers": BUFFERS, "preset": base.preset}
    record = {"command": command, "commit": _io.git_commit(), "settings": settings}
    _io.write_atomic(
        args.out / "summary.json", json.dumps(record | {"results": results}, indent=1)
    )
    plot(results, args.out / "harmful_vs_buffer.png")
    _io.write_atomic(
        args.out / "README.md",
        f"# How much data: harmful rate vs buffer size\n\nCommand: `{command}` "
        f"(family {args.family}, {args.faults} faults, seed {args.seed}, "
        f"{base.preset} preset, LQR, every strategy); commit {record['commit']}; "
        f"{_io.machine()['cpu_count']}-core CPU.\n\nHarmful: `J < J(π_s) - τ` against "
        "π_s, divergence an outcome, 95 % bootstrap intervals. Fit errors are "
        "medians over faults of the relative Frobenius error.\n\n"
        f"{table(results)}\n\n![](harmful_vs_buffer.png)\n",
    )
    print(table(results))


if __name__ == "__main__":
    main()

"""Re-gate committed sweeps offline and print what the gate would have done
(:func:`~jaxtransfer.experiments.safety.report` at another margin, gate or rank rule):

    python -m jaxtransfer.experiments.regate --margin 1.0 --predictive \\
        results/sweeps/safe_adaptation/*/*/lqr/arrays.npz

``--by-candidate`` adds which candidates the gate deployed, where that was harmful,
and how far their forecasts were off (``safety.by_candidate``). ``--width`` adds each
candidate's forecast coverage at another interval width (``safety.coverage_at``),
which the gate's choice does not depend on. Each ``arrays.npz``
must come from a sweep that ran the strategies. Nothing is simulated: the gate is
recomputed from the saved forecasts, as the sweep computed it.
"""

import argparse
from pathlib import Path

import numpy as np

from jaxtransfer.experiments.safety import by_candidate, coverage_at, regate, report


def _number(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def _rate(entry: dict) -> str:
    low, high = entry["ci"]
    return f"{entry['rate']:.4f} [{low:.4f}, {high:.4f}]"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", type=Path, nargs="+", help="sweeps' arrays.npz")
    parser.add_argument("--margin", type=float, required=True, help="the gate margin")
    parser.add_argument(
        "--predictive",
        action="store_true",
        help="the gate's spread over the evaluation episodes too (--gate-predictive)",
    )
    parser.add_argument(
        "--min-rank",
        type=int,
        default=0,
        help="keep pi_s where the structured fit's rank is below this (0: never)",
    )
    parser.add_argument(
        "--by-candidate",
        action="store_true",
        help="also print, per file and candidate, the faults the gate deploys it on, "
        "those where that is harmful, and its forecast jumpstart's median error",
    )
    parser.add_argument(
        "--width",
        type=float,
        help="also print, per file and candidate, the share of faults whose realised "
        "mean return lies in the forecast interval mean -+ width sigma",
    )
    args = parser.parse_args(argv)
    if not args.margin >= 0:
        parser.error(f"--margin must be >= 0, got {args.margin}")
    if args.min_rank < 0:
        parser.error(f"--min-rank must be >= 0, got {args.min_rank}")
    if args.width is not None and not args.width > 0:
        parser.error(f"--width must be > 0, got {args.width}")
    missing = [str(f) for f in args.files if not f.is_file()]
    if missing:
        parser.error(f"no such file: {', '.join(missing)}")
    print(
        "| sweep | harmful | positive | captured gain | keeps π_s where a candidate "
        "is better |\n|---|---|---|---|---|"
    )
    rows, coverage = [], []
    for path in args.files:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        out = report(arrays, args.margin, args.min_rank, args.predictive)
        if not out:
            parser.error(f"{path} has no strategies' forecasts (--strategy none?)")
        rates, gain = out["selected_vs_source"], out["captured_gain"]["mean"]
        sweep = f"{path.parent.parent.parent} / {path.parent.parent.name}"
        print(
            f"| {sweep} | {_rate(rates['harmful'])} | {_rate(rates['positive'])} "
            f"| {_number(gain)} "
            f"| {_rate(out['keeps_pi_s_where_a_candidate_is_better'])} |"
        )
        if args.by_candidate:
            episodes = arrays["returns_source"].shape[-1] if args.predictive else 0
            choice = regate(arrays, args.margin, args.min_rank, episodes)
            rows += [
                f"| {sweep} | {name} | {c['deployed']} | {c['harmful']} "
                f"| {_number(c['forecast_error'])} "
                f"| {_number(c['forecast_error_deployed'])} |"
                for name, c in by_candidate(arrays, choice).items()
            ]
        if args.width is not None:
            coverage += [
                f"| {sweep} | {name} | {share:.4f} |"
                for name, share in coverage_at(arrays, args.width).items()
            ]
    if rows:
        print(
            "\n| sweep | candidate | deployed on | harmful there | forecast jumpstart "
            "less realised: median | where deployed |\n|---|---|---|---|---|---|"
        )
        print("\n".join(rows))
    if coverage:
        print(
            f"\n| sweep | candidate | coverage at width {args.width:g} |\n|---|---|---|"
        )
        print("\n".join(coverage))


if __name__ == "__main__":
    main()

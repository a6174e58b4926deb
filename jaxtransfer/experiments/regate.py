"""Re-gate committed sweeps offline and print what the gate would have done
(:func:`~jaxtransfer.experiments.safety.report` at another margin, gate or rank rule):

    python -m jaxtransfer.experiments.regate --margin 1.0 --predictive \\
        results/sweeps/safe_adaptation/*/*/lqr/arrays.npz

Each ``arrays.npz`` must come from a sweep that ran the strategies. Nothing is
simulated: the gate is recomputed from the saved forecasts, as the sweep computed it.
"""

import argparse
from pathlib import Path

import numpy as np

from jaxtransfer.experiments.safety import report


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
    args = parser.parse_args(argv)
    if not args.margin >= 0:
        parser.error(f"--margin must be >= 0, got {args.margin}")
    if args.min_rank < 0:
        parser.error(f"--min-rank must be >= 0, got {args.min_rank}")
    missing = [str(f) for f in args.files if not f.is_file()]
    if missing:
        parser.error(f"no such file: {', '.join(missing)}")
    print(
        "| sweep | harmful | positive | captured gain | keeps π_s where a candidate "
        "is better |\n|---|---|---|---|---|"
    )
    for path in args.files:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
        out = report(arrays, args.margin, args.min_rank, args.predictive)
        if not out:
            parser.error(f"{path} has no strategies' forecasts (--strategy none?)")
        rates, gain = out["selected_vs_source"], out["captured_gain"]["mean"]
        print(
            f"| {path.parent.parent.parent} / {path.parent.parent.name} "
            f"| {_rate(rates['harmful'])} | {_rate(rates['positive'])} "
            f"| {'–' if gain is None else f'{gain:.3f}'} "
            f"| {_rate(out['keeps_pi_s_where_a_candidate_is_better'])} |"
        )


if __name__ == "__main__":
    main()

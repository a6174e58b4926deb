"""Choose the gate's margin and interval width on a tuning sweep's arrays
(:func:`~jaxtransfer.experiments.safety.tune`) and write ``<folder>/tuning.json``
(``--predictive``: for ``--gate-predictive``, ``tuning_predictive.json``;
``--confidence C``: the margin whose harm's upper bound at ``C`` meets the target,
``tuning_confidence<C>.json``):

    python -m jaxtransfer.experiments.tune_gate results/sweeps/gate_tuning
    python -m jaxtransfer.experiments.tune_gate --controller mpc FOLDER
    python -m jaxtransfer.experiments.tune_gate --confidence 0.9 FOLDER

``folder`` holds sweeps with ``--strategy all`` made on a seed the evaluation faults
were not drawn with (every ``**/<controller>/arrays.npz`` of a finished sweep below it
is used, LQR's by default; a sweep has finished once it has written its folder's
``README.md``, so the finished cells of a sweep still running are left out).
"""

import argparse
import json
from pathlib import Path

from jaxtransfer.experiments import CONTROLLERS
from jaxtransfer.experiments.safety import tune


def finished(path: Path) -> bool:
    """Whether the sweep of ``<sweep>/<system>/<controller>/arrays.npz`` has ended
    (it writes ``<sweep>/README.md`` last)."""
    return (path.parents[2] / "README.md").exists()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="the tuning sweeps' parent folder")
    parser.add_argument(
        "--predictive",
        action="store_true",
        help="tune the gate of --gate-predictive (its spread over the evaluation "
        "episodes too); writes tuning_predictive.json",
    )
    parser.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="lqr",
        help="the controller whose sweeps are read (default lqr)",
    )
    parser.add_argument(
        "--confidence",
        type=float,
        help="choose the margin by the harm's exact upper bound at this confidence "
        "(in (0, 1)) instead of its rate; writes tuning[_predictive]_confidence<C>.json",
    )
    args = parser.parse_args(argv)
    if args.confidence is not None and not 0.0 < args.confidence < 1.0:
        parser.error(f"--confidence must be in (0, 1), got {args.confidence}")
    folder = args.folder
    found = sorted(folder.glob(f"**/{args.controller}/arrays.npz"))
    paths = [p for p in found if finished(p)]
    if not paths:
        unfinished = f" of a finished sweep ({len(found)} unfinished)" if found else ""
        parser.error(f"no **/{args.controller}/arrays.npz{unfinished} under {folder}")
    result = tune(paths, args.predictive, args.confidence)
    name = "tuning_predictive" if args.predictive else "tuning"
    if args.confidence is not None:
        name += f"_confidence{args.confidence:g}"
    (folder / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    missed = "" if result["harm_target_met"] else " (no margin meets the harm target)"
    print(
        f"margin {result['margin']}{missed}, width {result['width']} (mean coverage "
        f"{result['coverage']:.3f})"
    )


if __name__ == "__main__":
    main()

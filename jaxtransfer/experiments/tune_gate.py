"""Choose the gate's margin and interval width on a tuning sweep's arrays
(:func:`~jaxtransfer.experiments.safety.tune`) and write ``<folder>/tuning.json``
(``--predictive``: for ``--gate-predictive``, ``tuning_predictive.json``):

    python -m jaxtransfer.experiments.tune_gate results/sweeps/gate_tuning
    python -m jaxtransfer.experiments.tune_gate --controller mpc FOLDER

``folder`` holds sweeps with ``--strategy all`` made on a seed the evaluation faults
were not drawn with (every ``**/<controller>/arrays.npz`` below it is used; LQR by
default).
"""

import argparse
import json
from pathlib import Path

from jaxtransfer.experiments import CONTROLLERS
from jaxtransfer.experiments.safety import tune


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
    args = parser.parse_args(argv)
    folder = args.folder
    paths = sorted(folder.glob(f"**/{args.controller}/arrays.npz"))
    if not paths:
        parser.error(f"no **/{args.controller}/arrays.npz under {folder}")
    result = tune(paths, args.predictive)
    name = "tuning_predictive.json" if args.predictive else "tuning.json"
    (folder / name).write_text(json.dumps(result, indent=1) + "\n")
    missed = "" if result["harm_target_met"] else " (no margin meets the harm target)"
    print(
        f"margin {result['margin']}{missed}, width {result['width']} (mean coverage "
        f"{result['coverage']:.3f})"
    )


if __name__ == "__main__":
    main()

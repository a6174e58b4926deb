"""How sensor noise spoils the structured fault fit, and what a larger singular-value
cut-off recovers (issue 12: the fit under noise).

Under a noisy preset the buffer's states are measured with noise, so the regressors
``f(x)``, ``g(x) u`` of the structured fit (:func:`jaxtransfer.identify.fit_fault_core`)
are noisy, and pi_s's closed-loop buffer decays toward the origin, where the noise is
comparable with them. This collects pi_s's (LQR) buffers on the sweep's faults, with
the sweep's keys and states, and fits each one at several relative cut-offs ``rcond``
(the default, :data:`~jaxtransfer.identify.RCOND`, is float32's precision), and with
the cut-off that generalised cross-validation chooses per fit
(:func:`~jaxtransfer.identify.gcv_keep`). It reports,
per system, preset and buffer, the median relative errors over faults that
``buffer_study`` reports, ``||F_A_hat - F_A|| / ||F_A||`` and ``||(F_B_hat - F_B) B_s||
/ ||F_B B_s||`` (not defined where an actuator is lost, ``B_t = 0``: those faults are
counted), with 95 % bootstrap intervals, and the median rank kept:

    python benchmarks/structured_fit_noise.py --faults 256 \\
        --out results/benchmarks/structured_fit_noise.json
"""

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np

from jaxtransfer import metrics, tasks
from jaxtransfer._io import git_commit, machine
from jaxtransfer.control import linear_feedback
from jaxtransfer.experiments import SweepConfig, lqr
from jaxtransfer.experiments.adaptation import episodes
from jaxtransfer.experiments.runner import sweep_faults
from jaxtransfer.experiments.strategies import structured_estimate
from jaxtransfer.identify import GCV, RCOND
from jaxtransfer.rollout import noise_keys
from jaxtransfer.systems.base import linearize

CUT_OFFS = (RCOND, 1e-4, 1e-3, 1e-2, GCV)
"""The relative singular-value cut-offs compared, and the data-chosen one."""


def _label(rcond) -> str:
    return rcond if isinstance(rcond, str) else f"{rcond:g}"


def fit_errors(system: str, preset: str, family: str, faults: int, buffer: int):
    """``{rcond: {"F_A": ..., "B_t": ...}}``: median relative errors (with intervals)
    of the fits of pi_s's ``buffer``-episode buffers on ``faults`` faults."""
    config = SweepConfig(
        system=system,
        controller="lqr",
        family=family,
        faults=faults,
        preset=preset,
        buffer_episodes=buffer,
        strategy="none",
    )
    env = tasks.make(system, preset)
    context = lqr.context(env, config, None)
    batch = sweep_faults(config)
    starts = context["x0s_buffer"][:buffer]

    def per_fault(fault, index):
        keys = noise_keys(env, config.seed, "buffer", buffer, index)
        runs = episodes(env, linear_feedback, context["K_s"], fault, starts, keys=keys)
        return [structured_estimate(env, runs, rcond=rcond) for rcond in CUT_OFFS]

    _, B_s = linearize(env.system)
    B_s = np.asarray(B_s, np.float64)
    F_A, B_t = np.asarray(batch.F_A, np.float64), np.asarray(batch.F_B) @ B_s
    B_t_norm = np.linalg.norm(B_t, axis=(-2, -1))
    estimates = jax.jit(jax.vmap(per_fault))(batch, np.arange(faults))
    out = {}
    for rcond, (estimate, fit) in zip(CUT_OFFS, estimates, strict=True):
        A_err = np.linalg.norm(np.asarray(estimate.F_A) - F_A, axis=(-2, -1))
        B_err = np.linalg.norm(np.asarray(estimate.F_B) @ B_s - B_t, axis=(-2, -1))
        out[_label(rcond)] = {
            "F_A": metrics.median(A_err / np.linalg.norm(F_A, axis=(-2, -1))),
            "B_t": metrics.median(B_err[B_t_norm > 0] / B_t_norm[B_t_norm > 0]),
            "rank": float(np.median(np.asarray(fit.rank))),
        }
    out["excluded_from_B_t"] = {"B_t = 0 (actuator lost)": int((B_t_norm == 0).sum())}
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--systems", nargs="+", default=["spring_mass", "pendulum", "cartpole"]
    )
    parser.add_argument("--presets", nargs="+", default=["clean", "noisy"])
    parser.add_argument("--buffers", nargs="+", type=int, default=[1, 5])
    parser.add_argument("--family", default="diagonal")
    parser.add_argument("--faults", type=int, default=256)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    result = {
        "command": "python benchmarks/structured_fit_noise.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "commit": git_commit(),
        "machine": machine(),
        "seed": 0,
        "family": args.family,
        "faults": args.faults,
        "errors": {},
    }
    for system in args.systems:
        for preset in args.presets:
            for buffer in args.buffers:
                cell = f"{system}/{preset}/{buffer}_episode{'s' * (buffer > 1)}"
                errors = fit_errors(system, preset, args.family, args.faults, buffer)
                result["errors"][cell] = errors
                print(
                    cell,
                    *(
                        f"{_label(rcond)}: F_A {errors[_label(rcond)]['F_A']['median']:.3g}"
                        f" B_t {errors[_label(rcond)]['B_t']['median']:.3g}"
                        f" rank {errors[_label(rcond)]['rank']:g}"
                        for rcond in CUT_OFFS
                    ),
                    sep="  ",
                    flush=True,
                )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()

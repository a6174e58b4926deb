"""What computing each vector-field evaluation once buys the evaluation rollouts.

``jaxtransfer.rollout.STAGES_ONCE_FROM`` decides, by the state dimension, whether a
rollout's step computes each evaluation of the vector field (RK4's four stages, the
lagged trapezoid's one) once into buffers (``stages_once`` of
``jaxtransfer.env.step_components``) or lets XLA:CPU repeat it in every loop of the
step. This times the library's evaluation rollout (``soa_rollout.library_returns``:
``vmap`` over faults of ``episode_returns``, clipped LQR feedback), ``--faults``
diagonal faults x ``--episodes`` episodes, both ways on every system and preset:

- ``repeated``: ``STAGES_ONCE_FROM`` set above every state dimension;
- ``once``: set to 1.

Medians of ``--repeats`` warm calls, the two timed alternately, with the loops'
fusion counts of each compiled program. The returns are compared (``soa_rollout``'s
``agreement``) on the timed inputs, on a gentle gain and dense faults (``R = 1``, rarely
saturated: no chattering to amplify round-off), and against the ``repeated`` program
with the initial states moved by one float32 ulp: the disagreement that chaos alone
leaves. A benchmark, not a library path: it assigns the module constant before tracing.

    python benchmarks/stages_once.py --out results/benchmarks/stages_once.json
"""

import argparse
import importlib
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, provenance  # noqa: E402
from soa_rollout import (  # noqa: E402
    agreement,
    dense_faults,
    initial_states,
    library_diverged,
    library_returns,
    loop_shapes,
    sample_faults,
    source_gain,
    timed_pair,
)

import jaxtransfer  # noqa: E402

rollout = importlib.import_module(
    "jaxtransfer.rollout"
)  # the package exports a function
SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole", "spacecraft")
VARIANTS = {"repeated": 10**9, "once": 1}


def benchmark(name: str, preset: str, args) -> dict:
    """Both variants on one system x preset: compile, warm median, agreement."""
    env = jaxtransfer.make(name, preset)
    K = source_gain(env)
    F_A, F_B = sample_faults("diagonal", env, args.faults, args.seed)
    x0s = initial_states(env, args.episodes, args.seed)
    inputs = (K, F_A, F_B, x0s)
    steps = args.faults * args.episodes * env.episode_length
    compiled, flags, entry = {}, {}, {}
    default = rollout.STAGES_ONCE_FROM
    try:  # compiled here: jit traces (and reads the constant) at the first call
        for label, threshold in VARIANTS.items():
            rollout.STAGES_ONCE_FROM = threshold
            start = time.perf_counter()
            compiled[label] = (
                jax.jit(lambda *a: library_returns(env, *a)).lower(*inputs).compile()
            )
            entry[label] = {
                "compile_s": round(time.perf_counter() - start, 3),
                "loops": loop_shapes(compiled[label].as_text()),
            }
            flags[label] = (
                jax.jit(lambda *a: library_diverged(env, *a)).lower(*inputs).compile()
            )
    finally:
        rollout.STAGES_ONCE_FROM = default
    timings = timed_pair(compiled, inputs, args.repeats)  # alternately, medians
    for label, (_, warm, _, _, _, _) in timings.items():
        entry[label] |= {
            "warm_s": round(warm, 4),
            "msteps_per_s": round(steps / warm / 1e6, 1),
        }
    load_start, load_end = timings["repeated"][3], timings["repeated"][4]

    def both(label, a):
        return np.asarray(compiled[label](*a)), np.asarray(flags[label](*a))

    dense = dense_faults(env.system.state_dim, args.faults, args.seed)
    gentle = (source_gain(env, R=1.0), *dense, x0s)
    nudged = (K, F_A, F_B, np.nextafter(x0s, np.float32(np.inf)))
    return entry | {
        "once_over_repeated": round(timings["repeated"][1] / timings["once"][1], 2),
        "check": {
            "timed_inputs": agreement(both("once", inputs), both("repeated", inputs)),
            "gentle_gain_dense_faults": agreement(
                both("once", gentle), both("repeated", gentle)
            ),
            "repeated_vs_itself_x0_plus_1ulp": agreement(
                both("repeated", nudged), both("repeated", inputs)
            ),
        },
        "env_steps": steps,
        "load_start": load_start,
        "load_end": load_end,
        "loaded": max(load_start, load_end) > LOADED,
        "library_default": "once" if env.system.state_dim >= default else "repeated",
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--presets", default="paper,clean")
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/stages_once.json")
    )
    args = parser.parse_args()
    systems, presets = args.systems.split(","), args.presets.split(",")
    if unknown := set(systems) - set(SYSTEMS):
        parser.error(f"--systems: unknown {sorted(unknown)}; use {list(SYSTEMS)}")
    if unknown := set(presets) - {"paper", "clean"}:
        parser.error(f"--presets: unknown {sorted(unknown)}; use paper, clean")
    for flag in ("faults", "episodes", "repeats"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag} must be at least 1")
    result = provenance() | {
        "faults": args.faults,
        "episodes": args.episodes,
        "repeats": args.repeats,
        "seed": args.seed,
        "stages_once_from": rollout.STAGES_ONCE_FROM,
        "results": {},
    }
    for name in systems:
        for preset in presets:
            entry = benchmark(name, preset, args)
            result["results"][f"{name}/{preset}"] = entry
            print(
                name,
                preset,
                {k: entry[k]["msteps_per_s"] for k in VARIANTS},
                entry["once_over_repeated"],
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(finish(result), indent=1) + "\n")


if __name__ == "__main__":
    main()

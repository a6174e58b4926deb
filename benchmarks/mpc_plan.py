"""One batched MPC plan, this checkout against another, interleaved.

Each side is a fresh process that imports ``jaxtransfer`` from its own checkout and,
per system, jits ``vmap(plan)`` over ``--batch`` evaluation start states (the clean
preset's planner on the nominal model, from a zero plan), then reports the XLA
compile, the median of ``--repeats`` warm calls and the plans' actions. The rounds
alternate the two sides, so both meet the same load; the ratio is baseline over this
checkout, per system, of the medians over rounds. The actions are compared (largest
and median difference per plan), since a change of layout moves float32 round-off.

    git worktree add /tmp/baseline f1c5838  # the iLQR before it laid the batch last
    python benchmarks/mpc_plan.py --baseline /tmp/baseline \\
        --out results/benchmarks/mpc_plan.json
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, finish, load, provenance  # noqa: E402

DEFAULT_BATCH = {
    "temperature": 5000,
    "spring_mass": 5000,
    "pendulum": 5000,
    "cartpole": 1000,
    "spacecraft": 1000,
}
SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def child(system: str, batch: int, repeats: int, out: str) -> None:
    """Time one system's batched plan in this process; write JSON and actions."""
    import jax

    from jaxtransfer import tasks
    from jaxtransfer._io import git_commit
    from jaxtransfer.control import mpc
    from jaxtransfer.env import initial_states, reset
    from jaxtransfer.faults import no_fault

    env = tasks.make(system, "clean")
    config = mpc.mpc_config(env)
    model = mpc.mpc_model(env, no_fault(env.system.state_dim))
    states = jax.vmap(lambda x: reset(env, x))(initial_states(env, batch, seed=0))
    plans = jax.jit(jax.vmap(lambda s: mpc.plan(env, model, s, config).u))
    start = time.perf_counter()
    compiled = plans.lower(states).compile()
    compile_s = time.perf_counter() - start
    u = jax.block_until_ready(compiled(states))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        u = jax.block_until_ready(compiled(states))
        times.append(time.perf_counter() - start)
    np.save(out + ".npy", np.asarray(u))
    result = {
        "commit": git_commit(),
        "compile_s": round(compile_s, 3),
        "warm_s": round(statistics.median(times), 4),
    }
    Path(out + ".json").write_text(json.dumps(result))


def run_side(checkout: Path, system: str, batch: int, repeats: int, out: str):
    env = os.environ | {
        "PYTHONPATH": str(checkout),
        "OPENBLAS_NUM_THREADS": "1",
        "XLA_FLAGS": SINGLE_THREAD,
    }
    command = [sys.executable, __file__, "--child", system, str(batch)]
    command += [str(repeats), out]
    load_start = load()
    subprocess.run(command, env=env, check=True, cwd=checkout)
    figures = json.loads(Path(out + ".json").read_text())
    return figures | {"load_start": load_start, "load_end": load()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, help="a checkout (required)")
    parser.add_argument("--systems", nargs="+", default=list(DEFAULT_BATCH))
    parser.add_argument("--batch", type=int, help="plans per call (default by system)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        system, batch, repeats, out = args.child
        return child(system, int(batch), int(repeats), out)
    if (
        args.baseline is None
        or not (args.baseline / "jaxtransfer/__init__.py").is_file()
    ):
        parser.error(f"--baseline {args.baseline} is not a jaxtransfer checkout")
    unknown = sorted(set(args.systems) - set(DEFAULT_BATCH))
    if unknown:
        parser.error(f"unknown systems {unknown}; choose from {sorted(DEFAULT_BATCH)}")
    sides = {"this": ROOT, "baseline": args.baseline.resolve()}
    result = provenance() | {"baseline": str(sides["baseline"]), "systems": {}}
    with tempfile.TemporaryDirectory() as scratch:
        for system in args.systems:
            batch = args.batch or DEFAULT_BATCH[system]
            rounds = {name: [] for name in sides}
            for r in range(args.rounds):
                for name, checkout in sides.items():
                    out = f"{scratch}/{system}_{name}_{r}"
                    rounds[name].append(
                        run_side(checkout, system, batch, args.repeats, out)
                    )
                    print(f"[{system}] round {r + 1} {name}: {rounds[name][-1]}")
            ours = np.load(f"{scratch}/{system}_this_0.npy")
            theirs = np.load(f"{scratch}/{system}_baseline_0.npy")
            per_plan = np.abs(ours - theirs).reshape(batch, -1).max(-1)
            warm = {n: statistics.median(f["warm_s"] for f in rounds[n]) for n in sides}
            result["systems"][system] = {
                "batch": batch,
                "rounds": rounds,
                "warm_s_median": warm,
                "ms_per_plan_this": round(1e3 * warm["this"] / batch, 3),
                "baseline_over_this": round(warm["baseline"] / warm["this"], 2),
                "action_difference": {
                    "largest": float(per_plan.max()),
                    "median": float(np.median(per_plan)),
                },
            }
    result = finish(result)
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()

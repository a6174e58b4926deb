"""Where one batched MPC plan spends its time: XLA:CPU's thunks, from a profiler trace.

Per system, jits ``vmap(plan)`` over ``--batch`` diagonal faults of the preset (as
``mpc_numpy.py``'s ``pi_mpc`` plans: the model of each fault, its evaluation start
state), times ``--repeats`` warm calls, then traces one more call with
``jax.profiler`` and sums the duration of every executed thunk by name. The top
thunks are reported with their milliseconds and their share of the traced call. A
``while.N`` thunk is a scan (the Riccati pass, the forward trials, the model
rollout); a fusion inside it is also listed on its own, so shares overlap. The names
are the compiled module's (``--hlo`` writes it beside the JSON, to read a fusion's
body).

    python benchmarks/mpc_profile.py --systems spring_mass cartpole \\
        --out results/benchmarks/mpc_profile.json
"""

import argparse
import collections
import gzip
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, load, provenance  # noqa: E402

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole", "spacecraft")


def thunk_times(trace_dir: str) -> collections.Counter:
    """Microseconds per thunk name, summed over a trace's complete events."""
    path = sorted(Path(trace_dir).rglob("*.json.gz"))[-1]
    with gzip.open(path) as f:
        events = json.load(f)["traceEvents"]
    total = collections.Counter()
    for event in events:
        name = event.get("name", "")
        if event.get("ph") == "X" and "Execute" not in name and "$" not in name:
            total[name] += event["dur"]
    return total


def profile(system, preset, batch, repeats, top, hlo_path) -> dict:
    import jax
    import mpc_throughput

    env, config, faults, x0s = mpc_throughput.mpc_inputs(system, preset, batch, 0)
    one_plan = mpc_throughput.plan_actions(env, config)
    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(one_plan)).lower(faults, x0s).compile()
    compile_s = time.perf_counter() - start
    if hlo_path is not None:
        hlo_path.write_text(compiled.as_text())
    jax.block_until_ready(compiled(faults, x0s))
    load_start, runs = load(), []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(faults, x0s))
        runs.append(time.perf_counter() - start)
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
        start = time.perf_counter()
        jax.block_until_ready(compiled(faults, x0s))
        traced_s = time.perf_counter() - start
        jax.profiler.stop_trace()
        counts = thunk_times(trace_dir)
    return {
        "horizon": config.horizon,
        "batch": batch,
        "compile_s": round(compile_s, 3),
        "warm_s_median": round(statistics.median(runs), 4),
        "traced_s": round(traced_s, 4),
        "load": [load_start, load()],
        "top_thunks": [
            {
                "name": name,
                "ms": round(us / 1e3, 2),
                "share": round(us / 1e6 / traced_s, 3),
            }
            for name, us in counts.most_common(top)
        ],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--systems", nargs="+", default=list(SYSTEMS[:4]), choices=SYSTEMS
    )
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument("--batch", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--hlo", action="store_true", help="write each compiled module")
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/mpc_profile.json")
    )
    args = parser.parse_args()
    for name in ("batch", "repeats", "top"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    result = provenance() | {"preset": args.preset, "systems": {}}
    for system in args.systems:
        hlo = args.out.with_name(f"{args.out.stem}_{system}.hlo") if args.hlo else None
        row = profile(system, args.preset, args.batch, args.repeats, args.top, hlo)
        result["systems"][system] = row
        top = ", ".join(f"{t['name']} {t['share']:.0%}" for t in row["top_thunks"][:3])
        print(f"{system}: {row['warm_s_median']} s a call; {top}", flush=True)
    result = finish(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

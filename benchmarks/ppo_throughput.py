"""Training throughput of our PPO: environment steps per second, compile time apart.

Compiles ``jax.jit(jax.vmap(train))`` once (timed as ``compile_s``), then times
``--repeats`` calls with ``jax.block_until_ready`` and reports the median. SB3 on the
same settings is ``ppo_sb3.py``'s baseline.

    python benchmarks/ppo_throughput.py --system temperature --seeds 1 5 \
        --budget-scale 0.25 --out results/benchmarks/ppo_throughput.json
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax

from jaxtransfer import no_fault
from jaxtransfer._io import write_atomic
from jaxtransfer.rl import config_networks, make_train, sb3_config
from jaxtransfer.systems import NAMES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, provenance  # noqa: E402


def time_ours(config, seeds: int, repeats: int) -> dict:
    """Compile and run times of ``seeds`` vmapped training runs of ``config``."""
    networks = config_networks(config)
    keys = jax.random.split(jax.random.key(0), seeds)
    init = jax.vmap(networks.init)(keys)
    fault = no_fault(config.env.system.state_dim)
    train = jax.jit(jax.vmap(make_train(config), in_axes=(0, None, 0)))
    start = time.perf_counter()
    compiled = train.lower(keys, fault, init).compile()
    compile_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(keys, fault, init))
        runs.append(time.perf_counter() - start)
    steps = config.num_updates * config.n_steps * seeds
    run_s = statistics.median(runs)
    return {
        "seeds": seeds,
        "env_steps": steps,
        "grad_steps_per_seed": config.num_updates
        * config.n_epochs
        * config.num_minibatches,
        "compile_s": round(compile_s, 3),
        "run_s_median": round(run_s, 3),
        "run_s_all": [round(r, 3) for r in runs],
        "env_steps_per_s": round(steps / run_s, 1),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", default="temperature", choices=NAMES)
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--budget-scale", type=float, default=0.25)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/ppo_throughput.json")
    )
    args = parser.parse_args(argv)
    record = provenance(None if argv is None else [__file__, *argv])
    config = sb3_config(args.system, args.preset, budget_scale=args.budget_scale)
    result = record | {
        "benchmark": "ppo_throughput",
        "system": args.system,
        "preset": args.preset,
        "budget_scale": args.budget_scale,
        "config": {k: v for k, v in vars(config).items() if not k.startswith("_")},
        "ours": [time_ours(config, seeds, args.repeats) for seeds in args.seeds],
    }
    write_atomic(args.out, json.dumps(finish(result), indent=1) + "\n")
    print(json.dumps(result["ours"], indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Where a cold sweep spends its time before the first result: context, tracing,
XLA compile, run.

Issue 11's targets 2-3 (cold <= 15 s, warm <= 5 s) are bounded by what a process pays
before it computes anything. Per system and ``--strategy`` (``none``: the plain
sweep; ``all``: the default, with issue 12's strategies) of the LQR sweep
(``system/<strategy>``) and, with ``--controllers mpc``, of the MPC sweep
(``system/mpc`` without strategies, ``system/mpc/<strategy>``), a fresh process with
the persistent compilation cache off builds one chunk of ``--faults`` faults
(``diagonal``; ``actuators`` for systems with actuator states, the spacecraft) the
way ``run_sweep`` does and times apart:

- ``import_s``: importing jax and jaxtransfer;
- ``context_s``: the controller's context (K_s, start states, the source model: eager
  operations and one jitted fit, compiled here);
- ``lower_s``: tracing ``jit(vmap(per_fault))`` to StableHLO, paid by every process,
  cached or not (the persistent cache is keyed by the lowered module);
- ``compile_s``: XLA's compile of it, what the persistent cache saves;
- ``first_run_s`` and ``warm_s``: the chunk's first and second call.

It also records the StableHLO and optimised HLO sizes and the compiled program's
``while`` loops (one per scanned rollout or iteration) and the child's peak RSS
(``peak_rss_mb``); ``s`` is the child's wall time from start to exit.

    python benchmarks/compile_profile.py --out results/benchmarks/compile_profile.json
    python benchmarks/compile_profile.py --controllers mpc --systems spacecraft \
        --faults 2 --strategies none \
        --out results/benchmarks/compile_profile_mpc_spacecraft.json

``--config`` sets other :class:`~jaxtransfer.experiments.SweepConfig` fields of every
chunk (run_all.sh profiles each strategy alone with a one-episode buffer and five
forecast states, ``compile_profile_forecast5.json``).
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    chunk_config,
    figure,
    finish,
    load,
    provenance,
    self_peak_rss_mb,
)

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole")


def child(
    system: str, controller_name: str, strategy: str, faults: int, overrides: dict
) -> dict:
    """The timings of one chunk program, in this (fresh) process; ``overrides``:
    :class:`~jaxtransfer.experiments.SweepConfig` fields of the chunk."""
    start = time.perf_counter()
    import jax
    import numpy as np

    jax.config.update("jax_enable_compilation_cache", False)
    from jaxtransfer import tasks
    from jaxtransfer.experiments import chunk_evaluator, controller
    from jaxtransfer.experiments.runner import sweep_faults

    out = {"import_s": time.perf_counter() - start}

    config = chunk_config(system, controller_name, strategy, faults, **overrides)
    env = tasks.make(config.system, config.preset)
    start = time.perf_counter()
    context = jax.block_until_ready(
        controller(controller_name).context(env, config, None)
    )
    out["context_s"] = time.perf_counter() - start
    batch = (sweep_faults(config), np.arange(faults, dtype=np.int32))
    start = time.perf_counter()
    lowered = chunk_evaluator(env, config).lower(context, *batch)
    out["lower_s"] = time.perf_counter() - start
    out["stablehlo_mb"] = len(lowered.as_text()) / 1e6
    start = time.perf_counter()
    compiled = lowered.compile()
    out["compile_s"] = time.perf_counter() - start
    text = compiled.as_text()
    out["hlo_mb"] = len(text) / 1e6
    out["while_loops"] = text.count(" while(")
    for name in ("first_run_s", "warm_s"):
        start = time.perf_counter()
        jax.block_until_ready(compiled(context, *batch))
        out[name] = time.perf_counter() - start
    out["peak_rss_mb"] = self_peak_rss_mb()
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


def profile(
    system: str,
    controller_name: str,
    strategy: str,
    faults: int,
    timeout: float,
    overrides: dict,
) -> dict:
    """:func:`child` in a fresh process, with its wall time, load and peak RSS."""
    command = [
        sys.executable,
        __file__,
        "--child",
        system,
        controller_name,
        strategy,
        str(faults),
        json.dumps(overrides),
    ]
    load_start, start = load(), time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    timings = json.loads(proc.stdout.strip().splitlines()[-1])
    return figure(wall, load_start, load(), **timings)


def profile_name(controller_name: str, strategy: str) -> str:
    """A profile's name after its system: the strategy for LQR; ``mpc`` without
    strategies, else ``mpc/<strategy>``."""
    if controller_name == "lqr":
        return strategy
    return controller_name if strategy == "none" else f"{controller_name}/{strategy}"


def _check_config(parser: argparse.ArgumentParser, args) -> None:
    """Refuse a ``--config`` that no chunk could take, before any child starts."""
    from jaxtransfer.experiments.config import field_defaults

    if not isinstance(args.config, dict):
        parser.error(f"--config must be a JSON object of fields, got {args.config!r}")
    unknown = sorted(set(args.config) - set(field_defaults()))
    if unknown:
        parser.error(f"--config: {unknown} are not SweepConfig fields")
    for controller_name in args.controllers:
        for system in args.systems:
            for strategy in args.strategies:
                try:
                    chunk_config(
                        system, controller_name, strategy, args.faults, **args.config
                    )
                except (TypeError, ValueError) as error:
                    parser.error(f"--config: {error}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS))
    parser.add_argument(
        "--controllers", nargs="+", choices=["lqr", "mpc"], default=["lqr"]
    )
    parser.add_argument(
        "--strategies", nargs="+", default=["none", "all"], help="of every controller"
    )
    parser.add_argument("--faults", type=int, default=256, help="faults of the chunk")
    parser.add_argument("--timeout", type=float, default=1800.0, help="s per process")
    parser.add_argument(
        "--config",
        type=json.loads,
        default={},
        help="SweepConfig fields of every chunk, as JSON, e.g. '{\"buffer_episodes\": 1}'",
    )
    parser.add_argument("--out", type=Path)
    parser.add_argument("--child", nargs=5, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        system, controller_name, strategy, faults, overrides = args.child
        timings = child(
            system, controller_name, strategy, int(faults), json.loads(overrides)
        )
        print(json.dumps(timings))
        return
    _check_config(parser, args)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    result = provenance() | {
        "faults": args.faults,
        "config": args.config,
        "profiles": {},
    }
    cells = [
        (controller_name, strategy)
        for controller_name in args.controllers
        for strategy in args.strategies
    ]
    for controller_name, strategy in cells:
        for system in args.systems:
            try:
                row = profile(
                    system,
                    controller_name,
                    strategy,
                    args.faults,
                    args.timeout,
                    args.config,
                )
            except (RuntimeError, subprocess.TimeoutExpired) as error:
                row = {"error": str(error).strip().splitlines()[-1]}
            name = profile_name(controller_name, strategy)
            result["profiles"][f"{system}/{name}"] = row
            print(f"{system}/{name}: {row}", file=sys.stderr, flush=True)
    finish(result)
    text = json.dumps(result, indent=1) + "\n"
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()

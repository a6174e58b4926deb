"""The ``jaxtransfer`` command line.

``jaxtransfer reproduce`` writes the paper's tables to ``results/<preset>/``;
``jaxtransfer sweep`` evaluates the transform over many faults; ``jaxtransfer plot``
redraws a sweep's figures from its saved arrays.
"""

import argparse
import contextlib
import sys
import time
from pathlib import Path

from jaxtransfer.faults import FAMILIES
from jaxtransfer.faults import sample as sample_faults
from jaxtransfer.sweep import CONTROLLERS
from jaxtransfer.systems import NAMES, PRESETS, make


def _choices(kind: str, allowed, value: str) -> list[str]:
    names = list(allowed) if value == "all" else [v for v in value.split(",") if v]
    unknown = [v for v in names if v not in allowed]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown {kind} {','.join(unknown) or value!r}; choose from "
            f"{', '.join(allowed)} or 'all'"
        )
    return names


def _parser() -> argparse.ArgumentParser:
    from jaxtransfer.tables import TABLES

    parser = argparse.ArgumentParser(
        prog="jaxtransfer",
        description="Model-based policy adaptation after parametric faults.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    reproduce = commands.add_parser(
        "reproduce",
        help="reproduce the paper's tables",
        description="Reproduce the paper's tables; writes <out>/<table>.json and .md "
        "(ours beside the paper's value).",
    )
    reproduce.add_argument(
        "--tables",
        default="all",
        type=lambda v: _choices("table", tuple(TABLES), v),
        help=f"comma-separated tables from {', '.join(TABLES)}, or 'all' (default)",
    )
    reproduce.add_argument(
        "--systems",
        default="all",
        type=lambda v: _choices("system", NAMES, v),
        help=f"comma-separated systems from {', '.join(NAMES)}, or 'all' (default)",
    )
    reproduce.add_argument(
        "--preset",
        default="paper",
        choices=PRESETS,
        help="'paper': the authors' code settings (default); 'clean': textbook settings",
    )
    reproduce.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the evaluation initial states (default 0)",
    )
    reproduce.add_argument(
        "--seeds",
        type=_positive,
        default=5,
        help="training seeds of the RL tables, run in one vmapped call (default 5)",
    )
    reproduce.add_argument(
        "--budget-scale",
        type=_fraction,
        default=0.25,
        help="fraction of the authors' PPO step budgets for the RL tables (default "
        "0.25, a few minutes; 1.0 is the paper's budget, ~16 min on 2 CPU cores)",
    )
    reproduce.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default results/<preset>)",
    )
    sweep = commands.add_parser(
        "sweep",
        help="jumpstart over many faults",
        description="Evaluate pi_s, the transformed pi_t (known and identified F), the "
        "oracle and the certainty-equivalent controller over many faults. Each chunk "
        "is written as it finishes; rerunning the same command resumes.",
    )
    sweep.add_argument(
        "--system",
        default="all",
        type=lambda v: _choices("system", NAMES, v),
        help=f"comma-separated systems from {', '.join(NAMES)}, or 'all' (default)",
    )
    sweep.add_argument(
        "--controller",
        default="lqr",
        type=lambda v: _choices("controller", CONTROLLERS, v),
        help=f"comma-separated from {', '.join(CONTROLLERS)}, or 'all' (default lqr)",
    )
    sweep.add_argument(
        "--family",
        default="diagonal",
        help=f"fault family: one of {', '.join(FAMILIES)}, or a .npz file with F_A and "
        "F_B of shape (N, n, n) (default diagonal; rotation families need 2 states)",
    )
    sweep.add_argument(
        "--faults", type=_positive, default=1024, help="number of faults (default 1024)"
    )
    sweep.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of faults and initial states (default 0)",
    )
    sweep.add_argument(
        "--preset",
        default="clean",
        choices=PRESETS,
        help="system preset (default clean)",
    )
    sweep.add_argument(
        "--chunk-size",
        type=_positive,
        default=512,
        help="faults per compiled call and per file (default 512)",
    )
    sweep.add_argument(
        "--devices",
        type=_positive,
        default=1,
        help="local devices to shard the fault axis over (default 1; on CPU the "
        "command creates that many host devices; known issue: with 2 CPU host devices "
        "chunks of 256+ faults stalled on a 2-core machine, small chunks work)",
    )
    sweep.add_argument(
        "--buffer-episodes",
        type=_positive,
        default=5,
        help="episodes of pi_s on the target for identification (default 5)",
    )
    sweep.add_argument(
        "--distributed",
        action="store_true",
        help="multi-host: call jax.distributed.initialize() (auto-detected on SLURM, "
        "Open MPI and Kubernetes, else from the three options below); each process "
        "computes its share of the chunks into the shared --out and process 0 writes "
        "the results",
    )
    sweep.add_argument(
        "--coordinator", help="with --distributed: host:port of process 0"
    )
    sweep.add_argument(
        "--num-processes",
        type=_positive,
        help="with --distributed: number of processes",
    )
    sweep.add_argument(
        "--process-id", type=int, help="with --distributed: this process"
    )
    sweep.add_argument(
        "--budget-scale",
        type=_fraction,
        default=0.1,
        help="ppo only: fraction of the authors' PPO budget for pi_s and each "
        "fine-tune (default 0.1)",
    )
    sweep.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output folder (default results/sweeps/<family>)",
    )
    plot = commands.add_parser(
        "plot",
        help="redraw a sweep's figures",
        description="Redraw a sweep's figures and summary table from its saved arrays.",
    )
    plot.add_argument("folder", type=Path, help="a sweep's --out folder")
    return parser


def _fraction(value: str) -> float:
    number = float(value)
    if not 0 < number <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {number}")
    return number


def _positive(value: str) -> int:
    number = int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {number}")
    return number


def sweep(args: argparse.Namespace, command: str) -> None:
    import jax

    from jaxtransfer.sweep import SweepConfig, run_sweep
    from jaxtransfer.sweep_plots import plot_sweep, summary_table
    from jaxtransfer.tables.common import git_commit, write_atomic

    if args.devices > 1:
        # Host devices on CPU; this must precede any JAX operation in the process.
        # If one already ran, the sweep itself reports too few devices.
        with contextlib.suppress(RuntimeError):
            jax.config.update("jax_num_cpu_devices", args.devices)
    if args.distributed:
        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    process = dict(process_index=jax.process_index(), process_count=jax.process_count())
    family = Path(args.family).stem if args.family.endswith(".npz") else args.family
    out = args.out if args.out is not None else Path("results") / "sweeps" / family
    configs = [
        SweepConfig(
            system=system,
            controller=controller,
            family=args.family,
            faults=args.faults,
            seed=args.seed,
            preset=args.preset,
            chunk_size=args.chunk_size,
            devices=args.devices,
            buffer_episodes=args.buffer_episodes,
            budget_scale=args.budget_scale,
        )
        for system in args.system
        for controller in args.controller
    ]
    for config in configs:  # validate every family/system pair before running any
        sample_faults(config.family, make(config.system, config.preset).system, 1, 0)
    for config in configs:
        run_sweep(config, out, **process)
    if process["process_index"] != 0:
        return
    plot_sweep(out)
    table = summary_table(out)
    write_atomic(
        out / "README.md",
        f"# Sweep: {args.family}\n\nCommand: `{command}` (preset {args.preset}, seed "
        f"{args.seed}); commit {git_commit()}; {jax.device_count()} "
        f"{jax.default_backend()} device(s). Regenerate the figures with "
        f"`jaxtransfer plot {out}`.\n\n{table}",
    )
    print(table)


def reproduce(args: argparse.Namespace, command: str) -> None:
    from jaxtransfer.tables import CLASSICAL
    from jaxtransfer.tables.common import git_commit, write_table

    out = args.out if args.out is not None else Path("results") / args.preset
    for name in args.tables:
        start = time.perf_counter()
        print(
            f"[{name}] {', '.join(args.systems)} ({args.preset} preset) ...", flush=True
        )
        if name == "rl":
            from jaxtransfer.tables.rl import write_rl_tables

            write_rl_tables(
                out,
                args.preset,
                args.seed,
                args.systems,
                seeds=args.seeds,
                budget_scale=args.budget_scale,
                command=command,
            )
            for variant in ("known", "identified"):
                print((out / f"rl_{variant}.md").read_text())
            continue
        fn, paper, title = CLASSICAL[name]
        result = fn(preset=args.preset, seed=args.seed, systems=args.systems)
        result.update(commit=git_commit(), command=command)
        result["wall_time_s"] = round(time.perf_counter() - start, 2)
        write_table(result, paper, out, name, title)
        print(f"[{name}] wrote {out / (name + '.md')} in {result['wall_time_s']} s")
        print((out / f"{name}.md").read_text())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    command = "jaxtransfer " + " ".join(argv)
    try:
        if args.command == "reproduce":
            reproduce(args, command)
        elif args.command == "sweep":
            sweep(args, command)
        else:
            from jaxtransfer.sweep_plots import plot_sweep

            for path in plot_sweep(args.folder):
                print(f"wrote {path}")
    except (ValueError, FileNotFoundError) as error:
        print(f"jaxtransfer {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

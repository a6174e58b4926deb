"""The ``jaxtransfer`` command line.

``jaxtransfer reproduce`` writes the paper's tables to ``results/<preset>/``;
``jaxtransfer sweep`` evaluates the transform over many faults (its options are
:class:`~jaxtransfer.experiments.SweepConfig`'s fields, documented there);
``jaxtransfer plot`` redraws a sweep's figures from its saved arrays;
``jaxtransfer settings`` prints a system's settings.

``reproduce`` and ``sweep`` keep JAX's persistent compilation cache in
``$JAXTRANSFER_CACHE_DIR``, else ``$XDG_CACHE_HOME/jaxtransfer/jax`` (``~/.cache/...``
without it), so a second run skips most of the compiling; ``--no-compile-cache`` or
``JAXTRANSFER_COMPILE_CACHE=0`` turns it off, and ``JAX_COMPILATION_CACHE_DIR``, when
set, takes precedence over the folder chosen here.
"""

import argparse
import dataclasses
import os
import sys
import time
import typing
from pathlib import Path

from jaxtransfer import plugins, sweep_command, tasks
from jaxtransfer.experiments import watchdog

CACHE_MIN_COMPILE_S = 0.2
"""Programs that compile in less than this are not written to the persistent cache."""


def compile_cache_folder() -> Path | None:
    """The persistent compilation cache of the CLI, or ``None`` when it is off
    (``JAXTRANSFER_COMPILE_CACHE=0``)."""
    if os.environ.get("JAXTRANSFER_COMPILE_CACHE", "1").lower() in (
        "0",
        "off",
        "no",
        "false",
    ):
        return None
    if os.environ.get("JAXTRANSFER_CACHE_DIR"):
        return Path(os.environ["JAXTRANSFER_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxtransfer" / "jax"


def _enable_compile_cache(enabled: bool) -> None:
    """Point JAX's persistent compilation cache at :func:`compile_cache_folder`."""
    import jax

    folder = compile_cache_folder() if enabled else None
    if folder is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _choices(kind: str, allowed, value: str) -> list[str]:
    names = list(allowed) if value == "all" else [v for v in value.split(",") if v]
    unknown = [v for v in names if v not in allowed]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown {kind} {','.join(unknown) or value!r}; choose from "
            f"{', '.join(allowed)} or 'all'"
        )
    return names


def _systems(value: str) -> list[str]:
    """``--system`` values: names of :func:`plugins.choices`, ``all``, and
    ``module:OBJ`` plugins, kept as written: they are loaded inside the command
    (:func:`jaxtransfer.plugins.resolve_all`), so that a bad one is a one-line error."""
    specs = [v for v in value.split(",") if ":" in v]
    names = ",".join(v for v in value.split(",") if ":" not in v)
    return [*(_choices("system", plugins.choices(), names) if names else []), *specs]


def _positive(value: str) -> int:
    number = int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {number}")
    return number


def _seconds(value: str) -> float:
    number = float(value)
    if not number >= 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {number}")
    return number


def _fraction(value: str) -> float:
    number = float(value)
    if not 0 < number <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {number}")
    return number


def _number_or_word(value: str) -> float | str:
    """A number, or a word that names a rule in its place (``--fit-rcond gcv``)."""
    try:
        return float(value)
    except ValueError:
        return value


def _flag(value: str) -> bool:
    if value.lower() in ("1", "true", "yes"):
        return True
    if value.lower() in ("0", "false", "no"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {value!r}")


def _add_sweep_options(parser: argparse.ArgumentParser) -> None:
    """One option per :class:`SweepConfig` field, its help the field's docstring."""
    from jaxtransfer.experiments import CONTROLLERS, SweepConfig
    from jaxtransfer.experiments.config import field_docs

    docs = field_docs(SweepConfig)
    kinds = {"controllers": tuple(CONTROLLERS)}
    hints = typing.get_type_hints(SweepConfig)
    for field in dataclasses.fields(SweepConfig):
        option = "--" + field.name.replace("_", "-")
        # argparse %-formats help strings, so a docstring's "90 %" must be escaped.
        help_text = " ".join(docs.get(field.name, "").split()).replace("%", "%%")
        if field.name == "system":
            parser.add_argument(
                option,
                dest=field.name,
                default="all",
                type=_systems,
                help=f"comma-separated systems or 'all' (default all), each a name or "
                f"a plugin module:OBJ: {help_text}",
            )
            continue
        if field.name == "controller":
            parser.add_argument(
                option,
                dest=field.name,
                default="lqr",
                type=lambda v: _choices("controller", kinds["controllers"], v),
                help=f"comma-separated controllers or 'all' (default lqr): {help_text}",
            )
            continue
        hint = hints[field.name]
        # Counts must be >= 1 here; other numbers are checked by SweepConfig itself.
        kind = {int: _positive, bool: _flag, float | str: _number_or_word}.get(
            hint, hint
        )
        if hint is int and field.default < 1:  # the seed, buffer_steps
            kind = int
        if field.name == "preset":
            parser.add_argument(
                option,
                default=field.default,
                choices=tuple(tasks.PRESETS),
                help=f"{help_text} (default {field.default})",
            )
            continue
        parser.add_argument(
            option,
            dest=field.name,
            type=kind,
            default=field.default,
            help=f"{help_text} (default {field.default})",
        )


def _add_cache_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--no-compile-cache",
        dest="compile_cache",
        action="store_false",
        help="do not use the persistent compilation cache (default: on, in "
        "$XDG_CACHE_HOME/jaxtransfer/jax; JAXTRANSFER_COMPILE_CACHE=0 also turns it off)",
    )


def _add_out(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument(
        "--out", type=Path, default=None, help=f"output folder (default {default})"
    )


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
        type=_systems,
        help=f"comma-separated systems from {', '.join(plugins.choices())} or plugins "
        "module:OBJ, or 'all' (default: every system with a paper fault)",
    )
    reproduce.add_argument(
        "--preset",
        default="paper",
        choices=tuple(name for name, p in tasks.PRESETS.items() if not p.noisy),
        help="'paper': the authors' code settings (default); 'clean': textbook "
        "settings (the tables have no noisy preset)",
    )
    reproduce.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the evaluation initial states and RL training (default 0)",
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
        "0.25, a few minutes; 1.0 is the paper's budget, ~25 min on 2 CPU cores)",
    )
    _add_out(reproduce, "results/<preset>")
    _add_cache_option(reproduce)
    sweep = commands.add_parser(
        "sweep",
        help="jumpstart over many faults",
        description="Evaluate pi_s, the transformed pi_t (known and identified F), the "
        "oracle and the certainty-equivalent controller over many faults. Each chunk "
        "is written as it finishes; rerunning the same command resumes.",
    )
    _add_sweep_options(sweep)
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
        "--workers",
        type=_positive,
        default=1,
        help="local worker processes, one thread each, that split the chunks (the "
        "multi-host striping on one machine; the recommended way to use several CPU "
        "cores: give the sweep at least as many chunks); default 1",
    )
    sweep.add_argument(
        "--pin-workers",
        action="store_true",
        help="with --workers: pin worker k to CPU k (mod the CPUs this process may "
        "use); unpinned workers are faster",
    )
    sweep.add_argument(
        "--stall-seconds",
        type=_seconds,
        default=watchdog.STALL_S,
        help="end the sweep with an error when a chunk leaves every thread idle this "
        "long, or runs 20 times longer than the slowest earlier chunk and at least "
        f"this long (finished chunks are kept; 0: never; default {watchdog.STALL_S:.0f})",
    )
    sweep.add_argument("--worker", help=argparse.SUPPRESS)  # K/N, set by --workers
    _add_out(sweep, "results/sweeps/<family>")
    _add_cache_option(sweep)
    plot = commands.add_parser(
        "plot",
        help="redraw a sweep's figures",
        description="Redraw the figures of every sweep under a folder from its saved "
        "arrays.",
    )
    plot.add_argument("folder", type=Path, help="a sweep's --out folder")
    settings = commands.add_parser(
        "settings",
        help="print a system's settings",
        description="Print each system's dimensions and task settings (dt, Q, R, "
        "initial-state range, episode length, action limit, termination, ...).",
    )
    settings.add_argument(
        "--system",
        default="all",
        type=_systems,
        help="comma-separated systems or plugins module:OBJ, or 'all' (default)",
    )
    return parser


def reproduce(args: argparse.Namespace, command: str) -> None:
    from jaxtransfer.tables import reproduce as reproduce_tables

    out = args.out if args.out is not None else Path("results") / args.preset
    chosen = plugins.resolve_all(args.systems)
    systems = () if set(chosen) == set(tasks.names()) else chosen
    written = reproduce_tables(
        args.tables,
        out,
        preset=args.preset,
        seed=args.seed,
        systems=systems,
        seeds=args.seeds,
        budget_scale=args.budget_scale,
        command=command,
    )
    for path in written:
        print(path.read_text())


def plot(args: argparse.Namespace) -> None:
    from jaxtransfer.plotting import plot_sweep

    paths = sorted(Path(args.folder).glob("*/*/arrays.npz"))
    for path in plot_sweep(args.folder, paths):
        print(f"wrote {path}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    args.argv = list(argv)
    command = "jaxtransfer " + " ".join(argv)
    start = time.perf_counter()
    if args.command in ("reproduce", "sweep"):
        _enable_compile_cache(args.compile_cache)
    try:
        if args.command == "reproduce":
            reproduce(args, command)
        elif args.command == "sweep":
            sweep_command.sweep(args, command)
        elif args.command == "plot":
            plot(args)
        else:
            systems = plugins.resolve_all(args.system)
            print("\n\n".join(tasks.describe(name) for name in systems))
    except (ValueError, FileNotFoundError) as error:
        print(f"jaxtransfer {args.command}: error: {error}", file=sys.stderr)
        return 2
    if args.command in ("reproduce", "sweep"):
        print(f"[{args.command}] done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

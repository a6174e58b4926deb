"""The ``jaxtransfer`` command line.

``jaxtransfer reproduce`` writes the paper's tables to ``results/<preset>/``.
"""

import argparse
import sys
import time
from pathlib import Path

from jaxtransfer.systems import NAMES, PRESETS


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
        "--out",
        type=Path,
        default=None,
        help="output folder (default results/<preset>)",
    )
    return parser


def reproduce(args: argparse.Namespace, command: str) -> None:
    from jaxtransfer.tables import TABLES
    from jaxtransfer.tables.common import git_commit, write_table

    out = args.out if args.out is not None else Path("results") / args.preset
    for name in args.tables:
        fn, paper, title = TABLES[name]
        start = time.perf_counter()
        print(
            f"[{name}] {', '.join(args.systems)} ({args.preset} preset) ...", flush=True
        )
        result = fn(preset=args.preset, seed=args.seed, systems=args.systems)
        result.update(commit=git_commit(), command=command)
        result["wall_time_s"] = round(time.perf_counter() - start, 2)
        write_table(result, paper, out, name, title)
        print(f"[{name}] wrote {out / (name + '.md')} in {result['wall_time_s']} s")
        print((out / f"{name}.md").read_text())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = _parser().parse_args(argv)
    if args.command == "reproduce":
        reproduce(args, "jaxtransfer " + " ".join(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())

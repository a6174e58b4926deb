"""How far a rerun of the paper's tables is from the committed ones.

For every table in both folders (``lqr``, ``mpc``, ``rl_known``, ``rl_identified``)
this reports, per system and row, whether the episode returns are bit-identical, the
relative change of the cell's mean, and whether the change shows at the printed
precision (two decimals). The old tables may also come from a commit
(``--old-rev``), read with ``git show``.

    jaxtransfer reproduce --out /tmp/rerun
    python benchmarks/paper_agreement.py results/paper /tmp/rerun
    python benchmarks/paper_agreement.py results/paper results/paper --old-rev 1b0d8ea
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

TABLES = ("lqr", "mpc", "rl_known", "rl_identified")


def _load(folder: Path, table: str, rev: str | None) -> dict | None:
    path = folder / f"{table}.json"
    if rev is None:
        return json.loads(path.read_text()) if path.exists() else None
    shown = subprocess.run(
        ["git", "show", f"{rev}:./{path.as_posix()}"], capture_output=True, text=True
    )
    return json.loads(shown.stdout) if shown.returncode == 0 else None


def cell_agreement(old: dict, new: dict) -> dict:
    """One cell: bit-identical returns, the mean's relative change, and whether the
    two-decimal mean differs."""
    a = np.asarray(old["returns"], np.float64).ravel()
    b = np.asarray(new["returns"], np.float64).ravel()
    relative = abs(new["mean"] - old["mean"]) / max(abs(old["mean"]), 1e-12)
    return {
        "identical": bool(a.shape == b.shape and np.array_equal(a, b)),
        "old_mean": old["mean"],
        "new_mean": new["mean"],
        "relative_change": relative,
        "printed_change": f"{old['mean']:.2f}" != f"{new['mean']:.2f}",
    }


def table_agreement(old: dict, new: dict) -> dict:
    """``{system: {row: cell_agreement}}`` over the systems and rows both hold, with
    the old and new commits and machines."""
    cells = {
        system: {
            row: cell_agreement(old["systems"][system][row], rows[row])
            for row in rows
            if row in old["systems"].get(system, {})
        }
        for system, rows in new["systems"].items()
        if system in old["systems"]
    }
    flat = [c for rows in cells.values() for c in rows.values()]
    return {
        "old": {"commit": old.get("commit"), "machine": old.get("machine")},
        "new": {"commit": new.get("commit"), "machine": new.get("machine")},
        "cells": len(flat),
        "identical": sum(c["identical"] for c in flat),
        "printed_changes": sum(c["printed_change"] for c in flat),
        "max_relative_change": max((c["relative_change"] for c in flat), default=0.0),
        "systems": cells,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", type=Path, help="a reproduce --out folder")
    parser.add_argument("new", type=Path, help="a reproduce --out folder")
    parser.add_argument("--old-rev", help="read OLD's tables at this git commit")
    parser.add_argument("--out", type=Path, help="also write the report as JSON")
    args = parser.parse_args()
    report = {}
    for table in TABLES:
        old, new = _load(args.old, table, args.old_rev), _load(args.new, table, None)
        if old is None or new is None:
            continue
        report[table] = agreement = table_agreement(old, new)
        print(
            f"{table}: {agreement['identical']}/{agreement['cells']} cells "
            f"bit-identical, {agreement['printed_changes']} changed at the printed "
            f"precision, largest relative change {agreement['max_relative_change']:.2e}"
        )
        for system, rows in agreement["systems"].items():
            for row, cell in rows.items():
                if cell["printed_change"]:
                    print(
                        f"  {system} {row}: {cell['old_mean']:.2f} -> "
                        f"{cell['new_mean']:.2f}"
                    )
    if not report:
        sys.exit(f"no table found in both {args.old} and {args.new}")
    if args.out is not None:
        args.out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()

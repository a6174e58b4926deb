"""The main job as a new user meets it: ``jaxtransfer sweep`` with no options.

Every system, every strategy, 1024 faults, each run in a fresh process on a fresh
``--out``: first with an empty persistent compilation cache (``cold``), then with the
cache that run filled (``warm``). Per run: the wall time, peak RSS and cores used,
and per system the compute seconds of its chunks (``chunk_compute_s`` of its
``summary.json``). ``--source`` names the checkout to run (default: this one; give
a fresh clone for the issue's measurement); ``--keep`` copies the cold run's
folder there (to compare with the committed ``results/sweeps/diagonal``,
``sweep_agreement.py``).

    python benchmarks/default_sweep.py --out results/benchmarks/default_sweep.json
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, provenance, report, run_process  # noqa: E402


def run(source: Path, out: Path, cache: Path) -> dict:
    """One default sweep from ``source`` into ``out`` with the compile cache
    ``cache``: its :func:`run_process` figure and each system's chunk seconds."""
    env = dict(os.environ, JAXTRANSFER_CACHE_DIR=str(cache), PYTHONPATH=str(source))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    command = [sys.executable, "-m", "jaxtransfer.cli", "sweep", "--out", str(out)]
    # From the checkout itself: ``python -m`` puts the working directory first on
    # sys.path, ahead of PYTHONPATH, so run anywhere else it could import another
    # checkout's jaxtransfer.
    figure = run_process(command, env=env, timeout=3600, cwd=source)
    chunks = {}
    for summary in sorted(out.glob("*/*/summary.json")):
        system = summary.parent.parent.name
        chunks[system] = json.loads(summary.read_text())["chunk_compute_s"]["total"]
    return figure | {"chunk_compute_s": chunks}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--source", type=Path, default=ROOT)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--keep", type=Path, help="copy the cold run's folder here")
    args = parser.parse_args()
    if args.keep and args.keep.exists():
        parser.error(f"--keep {args.keep} exists")
    source_commit = subprocess.run(
        ["git", "-C", str(args.source), "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    result = provenance() | {
        "source": str(args.source.resolve()),
        "source_commit": source_commit,
    }
    with tempfile.TemporaryDirectory(prefix="jaxtransfer-default-sweep-") as tmp:
        cache = Path(tmp) / "cache"
        result["runs"] = {
            name: run(args.source, Path(tmp) / name, cache) for name in ("cold", "warm")
        }
        if args.keep:
            shutil.copytree(Path(tmp) / "cold", args.keep)
    report(result, args.out)


if __name__ == "__main__":
    main()

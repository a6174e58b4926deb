"""Where the test suite's time goes: JAX's tracing, lowering and XLA compile per test.

Runs the README's test command (``pytest -n auto``) with this file as a pytest plugin:
in each xdist worker it adds up JAX's own duration events (``jax.monitoring``: the
jaxpr trace, the lowering to StableHLO and the backend compile) by the test that was
running, and writes them out when the worker ends. The command records the suite's
wall time and exit code, the totals, and the slowest tests with their compile share.
Programs compiled in a CLI subprocess a test starts are not seen (they count in the
test's time, not in its compile).

    python benchmarks/suite_profile.py --out results/benchmarks/suite_profile.json
"""

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
}
"""JAX's duration events, by the name this profile gives them."""
OUT_ENV = "JAXTRANSFER_SUITE_PROFILE_DIR"

_current = {"test": None}
_by_test: dict = collections.defaultdict(lambda: collections.defaultdict(float))


def _listener(event: str, duration: float, **_) -> None:
    if event in EVENTS and _current["test"] is not None:
        _by_test[_current["test"]][EVENTS[event]] += duration


def pytest_configure(config):
    import jax

    jax.monitoring.register_event_duration_secs_listener(_listener)


def pytest_runtest_protocol(item, nextitem):
    _current["test"] = item.nodeid


def pytest_runtest_logreport(report):
    _by_test[report.nodeid]["test_s"] += report.duration  # setup, call, teardown


def pytest_sessionfinish(session):
    folder = os.environ.get(OUT_ENV)
    if folder:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        path = Path(folder) / f"{worker}.json"
        path.write_text(json.dumps({k: dict(v) for k, v in _by_test.items()}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import ROOT, provenance, report

    result = provenance()
    with tempfile.TemporaryDirectory(prefix="jaxtransfer-suite-profile-") as folder:
        env = dict(os.environ, **{OUT_ENV: folder})
        env["PYTHONPATH"] = os.pathsep.join(
            [str(Path(__file__).resolve().parent), env.get("PYTHONPATH", "")]
        ).rstrip(os.pathsep)
        command = [sys.executable, "-m", "pytest", "-n", "auto", "-q"]
        command += ["-p", "suite_profile", "-p", "no:cacheprovider"]
        start = time.perf_counter()
        done = subprocess.run(
            command, cwd=ROOT, env=env, capture_output=True, text=True
        )
        wall = time.perf_counter() - start
        # Each xdist worker's file has its tests' compile events; the controller's
        # (main.json) repeats their durations without them.
        paths = sorted(Path(folder).glob("gw*.json")) or [Path(folder) / "main.json"]
        tests = {}
        for path in paths:
            tests |= json.loads(path.read_text())
    totals = collections.Counter()
    for row in tests.values():
        totals.update(row)
    slowest = sorted(tests.items(), key=lambda kv: -kv[1].get("test_s", 0.0))
    result |= {
        "pytest": " ".join(command[1:]),
        "suite_wall_s": round(wall, 1),
        "returncode": done.returncode,
        "last_line": done.stdout.strip().splitlines()[-1] if done.stdout else "",
        "tests": len(tests),
        "totals_s": {k: round(v, 1) for k, v in sorted(totals.items())},
        "slowest": {
            name: {k: round(v, 2) for k, v in row.items()}
            for name, row in slowest[: args.top]
        },
    }
    report(result, args.out)


if __name__ == "__main__":
    main()

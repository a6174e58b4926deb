"""What the LAPACK guard (``jaxtransfer._lapack_inline``) costs, and what it prevents.

The program is ``shared/diagnostics/lapack_deadlock.py``'s pattern through the
project's entry points (``tests/test_never_hangs.py``'s ``pattern``: six branches,
each a float64 eigendecomposition and an SVD of 512 matrices of 14x14), and with
``--spacecraft`` also the spacecraft's LQR chunk program (512 faults, ``--strategy
none``). Each mode runs in a fresh process, persistent compilation cache off:

- ``guarded``: the library as it is (the lowering loops over sub-batches under
  jaxlib's split), XLA's default thread pool;
- ``guarded_one_thread``: the same with a one-thread pool (``NPROC=1``);
- ``plain_one_thread``: jax's own lowering with a one-thread pool, where jaxlib runs
  every batch inline (the only way the plain lowering cannot hang);
- ``plain``: jax's own lowering on the default pool, with a timeout: on 2 cores the
  pattern hangs on its first call (reported as ``hung``).

For each: lowering and compile seconds, the lowered module's size, the first call and
the median of 5 warm calls.

    python benchmarks/lapack_inline.py --out results/benchmarks/lapack_inline.json
"""

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, load, provenance, report  # noqa: E402

MODES = {
    "guarded": ({}, True),
    "guarded_one_thread": ({"NPROC": "1"}, True),
    "plain_one_thread": ({"NPROC": "1"}, False),
    "plain": ({}, False),
}
"""Each mode's environment and whether the guard is on."""


def child(program: str, guarded: bool) -> dict:
    """Timings of ``program`` (``pattern`` or ``spacecraft``) in this process."""
    import jax
    import numpy as np

    from jaxtransfer import _lapack_inline

    if not guarded:
        _lapack_inline.uninstall()
    if program == "pattern":
        jax.config.update("jax_enable_x64", True)
        sys.path.insert(0, str(ROOT / "tests"))
        from test_never_hangs import pattern

        xs = jax.random.normal(jax.random.key(0), (6, 512, 14, 14))
        function, args = jax.jit(pattern), (xs,)
    else:
        from _common import chunk_config

        from jaxtransfer import tasks
        from jaxtransfer.experiments.base import controller
        from jaxtransfer.experiments.runner import (
            _chunk_inputs,
            chunk_evaluator,
            sweep_faults,
        )

        config = chunk_config("spacecraft", "lqr", "none", 512)
        env = tasks.make(config.system, config.preset)
        inputs = _chunk_inputs(sweep_faults(config), 0, 512, config)
        context = controller("lqr").context(env, config, None)
        function, args = chunk_evaluator(env, config), (context, *inputs)
    start = time.perf_counter()
    lowered = function.lower(*args)
    lower_s = time.perf_counter() - start
    start = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - start
    warm = []
    for _ in range(5):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        warm.append(time.perf_counter() - start)
    return {
        "lower_s": round(lower_s, 3),
        "compile_s": round(compile_s, 3),
        "stablehlo_mb": round(len(lowered.as_text()) / 1e6, 3),
        "first_call_s": round(first_s, 4),
        "warm_s": round(float(np.median(warm)), 4),
    }


def run_mode(program: str, mode: str, timeout: float) -> dict:
    extra, guarded = MODES[mode]
    env = os.environ | {"JAX_ENABLE_COMPILATION_CACHE": "false", **extra}
    code = (
        f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        f"from lapack_inline import child; "
        f"print(json.dumps(child({program!r}, {guarded})))"
    )
    load_start = load()
    try:
        done = subprocess.run(
            [sys.executable, "-c", code],
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            cwd=ROOT,
        )
    except subprocess.TimeoutExpired:
        return {"hung": True, "timeout_s": timeout, "load_start": load_start}
    if done.returncode != 0:
        raise RuntimeError(f"{program}/{mode} failed: {done.stderr[-2000:]}")
    figures = json.loads(done.stdout.strip().splitlines()[-1])
    return {"hung": False, **figures, "load_start": load_start, "load_end": load()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spacecraft", action="store_true")
    parser.add_argument("--timeout", type=float, default=120.0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    result = provenance()
    programs = ["pattern", *(["spacecraft"] if args.spacecraft else [])]
    result["programs"] = {
        program: {mode: run_mode(program, mode, args.timeout) for mode in MODES}
        for program in programs
    }
    report(result, args.out)


if __name__ == "__main__":
    main()

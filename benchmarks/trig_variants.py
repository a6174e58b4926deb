"""What a float32 ``sin``/``cos`` would buy the pendulum's and cart-pole's rollouts.

The library's evaluation rollout (``soa_rollout.library_returns``: ``vmap`` over
faults of ``episode_returns``, clipped LQR feedback), ``--faults`` diagonal faults x
``--episodes`` episodes, with the systems' ``sin``/``cos`` swapped for the timing:

- ``exact``: ``jaxtransfer/systems/_trig.py``, the library's (glibc's algorithm in
  double precision, bit-identical to ``jnp.sin``/``jnp.cos``);
- ``libm``: ``jnp.sin``/``jnp.cos`` (XLA:CPU's scalar calls of the C library);
- ``float32``: a float32 polynomial (Cody-Waite reduction by ``pi/2`` in three parts,
  Cephes' minimax polynomials on ``|r| <= pi/4``), which vectorises at full float32
  width (quadrants by nested ``jnp.where``: ``jnp.select`` ran it 6x slower); its
  largest absolute error against float64 ``np.sin`` on ``|x| < 50`` is reported.

Medians of ``--repeats`` warm calls, the variants timed alternately. Each variant's
returns are compared with ``exact``'s (the tables' results change by this much if the
library switched). A benchmark, not a library path: the swap assigns the systems'
module globals before tracing.

    python benchmarks/trig_variants.py --out results/benchmarks/trig_variants.json
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, load, provenance  # noqa: E402
from soa_rollout import initial_states, library_returns, sample_faults, source_gain  # noqa: E402

import jaxtransfer  # noqa: E402
from jaxtransfer.systems import _trig, cartpole, pendulum  # noqa: E402

SYSTEMS = {"pendulum": pendulum, "cartpole": cartpole}
HALF_PI_PARTS = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)


def _reduced(x: jax.Array):
    """Quadrant ``q`` and ``sin r``, ``cos r`` of ``r = x - q pi/2`` (float32)."""
    q = jnp.round(x * np.float32(2 / np.pi))
    r = ((x - q * HALF_PI_PARTS[0]) - q * HALF_PI_PARTS[1]) - q * HALF_PI_PARTS[2]
    z = r * r
    sin_r = r + r * z * (
        -1.6666654611e-1 + z * (8.3321608736e-3 + z * -1.9515295891e-4)
    )
    cos_r = (
        1.0
        - 0.5 * z
        + z
        * z
        * (
            4.166664568298827e-2
            + z * (-1.388731625493765e-3 + z * 2.443315711809948e-5)
        )
    )
    return q.astype(jnp.int32) & 3, sin_r, cos_r


def sin_float32(x: jax.Array) -> jax.Array:
    if x.dtype != jnp.float32:
        return jnp.sin(x)
    q, s, c = _reduced(x)
    return jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))


def cos_float32(x: jax.Array) -> jax.Array:
    if x.dtype != jnp.float32:
        return jnp.cos(x)
    q, s, c = _reduced(x)
    return jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))


VARIANTS = {
    "exact": (_trig.sin, _trig.cos),
    "libm": (jnp.sin, jnp.cos),
    "float32": (sin_float32, cos_float32),
}


def benchmark(name: str, args) -> dict:
    """Every variant on one system: compile, warm median, returns against ``exact``."""
    module = SYSTEMS[name]
    env = jaxtransfer.make(name, args.preset)
    inputs = (
        source_gain(env),
        *sample_faults("diagonal", env, args.faults, args.seed),
        initial_states(env, args.episodes, args.seed),
    )
    steps = args.faults * args.episodes * env.episode_length
    compiled, returns, entry = {}, {}, {}
    for label, (sin, cos) in VARIANTS.items():
        module.sin, module.cos = sin, cos
        start = time.perf_counter()
        compiled[label] = (
            jax.jit(lambda *a: library_returns(env, *a)).lower(*inputs).compile()
        )
        entry[label] = {"compile_s": round(time.perf_counter() - start, 3)}
        returns[label] = np.asarray(jax.block_until_ready(compiled[label](*inputs)))
    module.sin, module.cos = VARIANTS["exact"]
    times = {label: [] for label in VARIANTS}
    load_start = load()
    for _ in range(args.repeats):
        for label, fn in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*inputs))
            times[label].append(time.perf_counter() - start)
    load_end = load()
    exact = returns["exact"]
    warm = {label: statistics.median(times[label]) for label in VARIANTS}
    for label in VARIANTS:
        rel = np.abs(returns[label] - exact) / np.maximum(np.abs(exact), 1e-6)
        entry[label] |= {
            "warm_s": round(warm[label], 4),
            "msteps_per_s": round(steps / warm[label] / 1e6, 1),
            "over_exact": round(warm["exact"] / warm[label], 2),
            "returns_max_rel_diff_vs_exact": float(rel.max()),
            "episodes_rel_diff_above_1e-3": float((rel > 1e-3).mean()),
        }
    return entry | {
        "env_steps": steps,
        "load_start": load_start,
        "load_end": load_end,
        "loaded": max(load_start, load_end) > LOADED,
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--preset", default="clean", choices=("paper", "clean"))
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/trig_variants.json")
    )
    args = parser.parse_args()
    unknown = set(args.systems.split(",")) - set(SYSTEMS)
    if unknown:
        parser.error(
            f"--systems: {sorted(unknown)} have no sin/cos; use {list(SYSTEMS)}"
        )
    angles = np.random.default_rng(args.seed).uniform(-50, 50, 1_000_000)
    angles = angles.astype(np.float32)
    error = np.abs(
        np.asarray(jax.jit(sin_float32)(angles)) - np.sin(angles.astype(np.float64))
    )
    result = provenance() | {
        "preset": args.preset,
        "faults": args.faults,
        "episodes": args.episodes,
        "repeats": args.repeats,
        "seed": args.seed,
        "float32_sin_max_abs_error_abs_x_below_50": float(error.max()),
        "results": {},
    }
    for name in args.systems.split(","):
        entry = benchmark(name, args)
        result["results"][name] = entry
        print(name, {k: entry[k]["msteps_per_s"] for k in VARIANTS}, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(finish(result), indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Fault-batched PPO fine-tuning (issue 11, target 7): aggregate env-steps/s, a profile
of one update, and peak RSS per 1000 faults.

**Throughput.** The sweep's fine-tunes are ``make_train`` vmapped over a chunk of
faults (``jaxtransfer/experiments/ppo.py``: ``jax.jit(jax.vmap(per_fault))``, three
fine-tunes per fault, each with the sweep's evaluation after every update). This
times exactly that trainer: ``jax.jit(jax.vmap(make_train(config, evaluate=...)))``
with the system's SB3 config (clean preset, the sweep's default) on ``--faults``
diagonal faults in chunks of ``--chunk-size``, every argument batched over faults as
the sweep batches them. Compile is timed apart; the warm figure is the median over
``--repeats`` passes over all chunks; only training steps count (not evaluation).

**Profile** (one chunk): the pieces of one update compiled and timed alone under the
same vmap (the rollout scan of ``make_env_step``, GAE with its two value passes, the
epoch shuffles, ``n_epochs * num_minibatches`` steps of ``make_sgd_step``), the
shuffle also with ``jax.random.permutation`` (what ``make_train`` used before), and a
per-operation trace of the SGD step (``jax.profiler``; XLA CPU thunks) grouped into
the six ``64 x 64 x 64`` products per fault and step, the other products, and the
elementwise rest (Adam, tanh, clipping). Rates are set against a 512x512 matmul and a
batched ``(chunk, 64, 64) @ (chunk, 64, 64)`` product measured in the same command,
and against the update's FLOPs (by hand: the dense products only).

**Memory.** ``--rss-faults``: ``jaxtransfer sweep --controller ppo`` in child
processes at those fault counts (one chunk each, 1-update budgets, one source seed),
peak RSS of each child; the slope is the memory per 1000 faults.

    python benchmarks/ppo_faults.py --system spring_mass --faults 1024 \\
        --chunk-size 256 --out results/benchmarks/ppo_faults.json
"""

import argparse
import collections
import glob
import gzip
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import faults as faults_lib
from jaxtransfer._io import load_average, write_atomic
from jaxtransfer.env import initial_states, reset, sample_initial_states
from jaxtransfer.rl import config_networks, make_train, sb3_config
from jaxtransfer.rl.ppo import (
    EPISODE_WINDOW,
    EpisodeStats,
    RolloutCarry,
    compute_gae,
    make_env_step,
    make_optimizer,
    make_sgd_step,
    permutation,
)
from jaxtransfer.rollout import episode_returns

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, provenance  # noqa: E402


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    return statistics.median(runs), runs


def _load() -> list[float]:
    return load_average()


def _inputs(config, faults, seed: int = 0):
    """Per-fault keys, fresh initial params and the faults (all batched)."""
    networks = config_networks(config)
    count = faults.F_A.shape[0]
    keys = jax.random.split(jax.random.key(seed), count)
    return keys, faults, jax.vmap(networks.init)(keys)


def _evaluator(config):
    """The sweep's per-update evaluation: the mean return of the deterministic
    policy on the evaluation states (``experiments/ppo.py``'s ``mean_return``)."""
    env, networks = config.env, config_networks(config)
    x0s = initial_states(env, env.eval_episodes, 0)
    return lambda p, f: episode_returns(env, networks.mean, p, f, x0s).mean()


def throughput(config, faults, chunk: int, repeats: int, evaluate: bool) -> dict:
    """Compile once, then warm passes over all chunks of ``faults``."""
    count = faults.F_A.shape[0]
    keys, faults, init = _inputs(config, faults)
    train = jax.jit(
        jax.vmap(make_train(config, evaluate=_evaluator(config) if evaluate else None))
    )
    chunks = [slice(i, i + chunk) for i in range(0, count, chunk)]
    part = lambda tree, s: jax.tree.map(lambda a: a[s], tree)  # noqa: E731
    load_start = _load()
    start = time.perf_counter()
    compiled = train.lower(
        keys[chunks[0]], part(faults, chunks[0]), part(init, chunks[0])
    )
    compiled = compiled.compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(
        compiled(keys[chunks[0]], part(faults, chunks[0]), part(init, chunks[0]))
    )
    first_s = time.perf_counter() - start

    def run_all():
        return [compiled(keys[s], part(faults, s), part(init, s)) for s in chunks]

    run_s, runs = _median_time(run_all, repeats)
    steps = count * config.num_updates * config.rollout_size
    return {
        "faults": count,
        "chunk_size": chunk,
        "with_evaluation": evaluate,
        "env_steps": steps,
        "compile_s": round(compile_s, 2),
        "first_chunk_s": round(first_s, 2),
        "warm_s_median": round(run_s, 2),
        "warm_s_all": [round(r, 2) for r in runs],
        "env_steps_per_s": round(steps / run_s),
        "loadavg_start": load_start,
        "loadavg_end": _load(),
    }


# ---------------------------------------------------------------------------------
# Profile of one update.


def _rollout_fn(config, networks):
    env = config.env

    def rollout(params, fault, key):
        stats = EpisodeStats(
            jnp.zeros((EPISODE_WINDOW,)), jnp.zeros((), jnp.int32), jnp.zeros(())
        )
        state = reset(env, sample_initial_states(env, key))
        carry = RolloutCarry(params, state, jnp.zeros((), jnp.int32), stats, key)
        step = make_env_step(config, networks, fault)
        return jax.lax.scan(step, carry, length=config.n_steps)[1]

    return rollout


def update_flops(config) -> float:
    """Dense-product FLOPs of one update by hand: the rollout's actor forwards, GAE's
    two critic passes, and ``n_epochs`` gradient steps over the rollout at about
    three forwards each (forward, input and weight gradients)."""
    system = config.env.system
    sizes = (system.state_dim, *config.hidden_sizes)
    hidden = sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    actor = hidden + 2 * sizes[-1] * system.action_dim
    critic = hidden + 2 * sizes[-1]
    per_step = actor + 2 * critic + 3 * config.n_epochs * (actor + critic)
    return float(config.rollout_size * per_step)


def _trace(compiled, args, reps: int) -> dict[str, float]:
    """Milliseconds per call of each XLA CPU thunk of ``compiled`` (jax.profiler)."""
    jax.block_until_ready(compiled(*args))
    with tempfile.TemporaryDirectory() as folder:
        with jax.profiler.trace(folder, create_perfetto_trace=True):
            jax.block_until_ready(compiled(*args))
        (path,) = glob.glob(f"{folder}/**/*.trace.json.gz", recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    total = collections.Counter()
    for event in events:
        name = event.get("name", "")
        if event.get("ph") != "X" or name.startswith("$") or "Thunk" in name:
            continue
        if name.startswith(("while", "PjitFunction", "CommonPjRt")):
            continue
        total[name] += event["dur"] / 1e3 / reps
    return dict(total)


def _shapes(compiled) -> dict[str, str]:
    """Output shape of each HLO instruction, by name."""
    shapes = {}
    for line in compiled.as_text().splitlines():
        match = re.match(r"\s*(?:ROOT )?%(\S+) = (\S+) ", line)
        if match:
            shapes[match.group(1)] = match.group(2)
    return shapes


def profile(config, faults, chunk: int, repeats: int) -> dict:
    """Where one update's time goes for ``chunk`` faults (see the module doc)."""
    networks, tx = config_networks(config), make_optimizer(config)
    system = config.env.system
    n, m, B = system.state_dim, system.action_dim, config.batch_size
    keys, faults, params = _inputs(config, jax.tree.map(lambda a: a[:chunk], faults))
    load_start = _load()
    times = {}

    def timed(name, fn, *args):
        compiled = jax.jit(jax.vmap(fn)).lower(*args).compile()
        jax.block_until_ready(compiled(*args))
        times[name] = _median_time(lambda: compiled(*args), repeats)[0]
        return compiled

    rollout = timed("rollout", _rollout_fn(config, networks), params, faults, keys)
    traj = rollout(params, faults, keys)

    def gae(p, t):
        return compute_gae(
            t.truncation,
            t.termination,
            t.reward,
            networks.value(p, t.obs),
            networks.value(p, t.next_obs),
            discount=config.gamma,
            lambda_=config.gae_lambda,
        )

    timed("gae", gae, params, traj)
    size, epochs = config.rollout_size, config.n_epochs

    def shuffle(perm):
        def run(key, t):
            orders = jax.vmap(lambda k: perm(k, size))(jax.random.split(key, epochs))
            fields = (t.obs, t.action, t.log_prob, t.reward, t.reward)
            return jax.lax.map(
                lambda o: jax.tree.map(
                    lambda a: a[o].reshape(-1, B, *a.shape[1:]), fields
                ),
                orders,
            )

        return run

    timed("shuffle", shuffle(permutation), keys, traj)
    timed("shuffle_jax_random_permutation", shuffle(jax.random.permutation), keys, traj)
    steps = epochs * config.num_minibatches
    sgd_step = make_sgd_step(config, networks, tx)

    def sgd(p, batch):
        return jax.lax.scan(sgd_step, (p, tx.init(p)), batch)[0]

    data = lambda *shape: jax.random.normal(
        jax.random.key(1), (chunk, steps, B, *shape)
    )  # noqa: E731
    batch = (data(n), data(m), data(), data(), data())
    timed("sgd", sgd, params, batch)

    # Per-operation trace of the SGD (a short scan: the trace is large).
    trace_steps = 8
    short = jax.tree.map(lambda a: a[:, :trace_steps], batch)
    compiled_short = jax.jit(jax.vmap(sgd)).lower(params, short).compile()
    thunks = _trace(compiled_short, (params, short), trace_steps)
    shapes = _shapes(compiled_short)
    hidden = config.hidden_sizes[-1]
    big = f"f32[{chunk},{hidden},{hidden}]"
    groups = collections.Counter()
    for name, ms in thunks.items():
        is_dot = name.startswith(("dot", "ynn"))
        if (
            is_dot
            and shapes.get(name, "").startswith(big)
            and config.batch_size == hidden
        ):
            groups["dense_64x64x64_products"] += ms
        elif is_dot:
            groups["other_products_and_reductions"] += ms
        else:
            groups["elementwise_adam_tanh_clip"] += ms
    per_step = sum(groups.values())
    top = sorted(thunks.items(), key=lambda kv: -kv[1])[:12]

    matmul = {}
    a = jax.random.normal(jax.random.key(0), (512, 512))
    mm = jax.jit(jnp.matmul).lower(a, a).compile()
    matmul["512x512_gflops"] = round(
        2 * 512**3 / _median_time(lambda: mm(a, a), 20)[0] / 1e9, 1
    )
    x = jax.random.normal(jax.random.key(0), (chunk, hidden, hidden))
    bmm = jax.jit(jnp.matmul).lower(x, x).compile()
    bmm_s = _median_time(lambda: bmm(x, x), 20)[0]
    matmul[f"batched_{chunk}x{hidden}^3_gflops"] = round(
        2 * chunk * hidden**3 / bmm_s / 1e9, 1
    )
    matmul[f"batched_{chunk}x{hidden}^3_ms"] = round(1e3 * bmm_s, 3)

    update_s = times["rollout"] + times["gae"] + times["shuffle"] + times["sgd"]
    flops = update_flops(config) * chunk
    products = 6 * 2 * hidden**3 * chunk  # the six 64^3 products of one SGD step
    return {
        "chunk": chunk,
        "update_ms_sum_of_pieces": round(1e3 * update_s, 1),
        "pieces_ms": {k: round(1e3 * v, 1) for k, v in times.items()},
        "shares": {
            k: round(times[k] / update_s, 3)
            for k in ("rollout", "gae", "shuffle", "sgd")
        },
        "env_steps_per_s_from_pieces": round(chunk * size / update_s),
        "update_gflop_by_hand": round(flops / 1e9, 2),
        "achieved_gflops": round(flops / update_s / 1e9, 1),
        "matmul": matmul,
        "sgd_step_trace_ms": {k: round(v, 3) for k, v in groups.items()},
        "sgd_step_ms": round(1e3 * times["sgd"] / steps, 3),
        "sgd_step_traced_ms": round(per_step, 3),
        "dense_products_gflops": round(
            products / (groups["dense_64x64x64_products"] / 1e3) / 1e9, 1
        )
        if groups["dense_64x64x64_products"]
        else None,
        "sgd_top_thunks_ms": {k: [round(v, 3), shapes.get(k, "")] for k, v in top},
        "loadavg_start": load_start,
        "loadavg_end": _load(),
    }


# ---------------------------------------------------------------------------------
# Peak RSS of the PPO sweep.

RSS_CHILD = (
    "import resource, subprocess, sys; "
    "rc = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL).returncode; "
    "print(rc, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
)


def sweep_rss(system: str, counts: list[int], timeout: float) -> dict:
    """Peak RSS (MiB) of ``jaxtransfer sweep --controller ppo`` at each fault count."""
    rows = []
    for count in counts:
        with tempfile.TemporaryDirectory() as out:
            command = [
                sys.executable, "-m", "jaxtransfer.cli", "sweep",
                "--system", system, "--controller", "ppo",
                "--faults", str(count), "--chunk-size", str(count),
                "--source-budget-scale", "0.02", "--finetune-budget-scale", "0.02",
                "--source-seeds", "1", "--out", out,
            ]  # fmt: skip
            start = time.perf_counter()
            try:
                done = subprocess.run(
                    [sys.executable, "-c", RSS_CHILD, *command],
                    capture_output=True, text=True, timeout=timeout, check=True,
                )  # fmt: skip
            except subprocess.TimeoutExpired:
                rows.append({"faults": count, "timed_out_s": timeout})
                continue
            rc, kib = map(int, done.stdout.split())
            rows.append(
                {
                    "faults": count,
                    "returncode": rc,
                    "peak_rss_mib": round(kib / 1024, 1),
                    "wall_s": round(time.perf_counter() - start, 1),
                }
            )
    good = [r for r in rows if r.get("returncode") == 0]
    result = {
        "command": "jaxtransfer sweep --system SYSTEM --controller ppo --faults N "
        "--chunk-size N --source-budget-scale 0.02 --finetune-budget-scale 0.02 "
        "--source-seeds 1",
        "runs": rows,
    }
    if len(good) >= 2:
        slope, base = np.polyfit(
            [r["faults"] for r in good], [r["peak_rss_mib"] for r in good], 1
        )
        result["mib_per_1000_faults"] = round(1000 * slope, 1)
        result["mib_base"] = round(base, 1)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", default="spring_mass")
    parser.add_argument("--preset", default="clean", choices=("paper", "clean"))
    parser.add_argument("--faults", type=int, default=1024)
    parser.add_argument("--chunk-size", type=int, default=256)
    parser.add_argument(
        "--budget-scale",
        type=float,
        default=0.05,
        help="fine-tune budget as a fraction of the system's (the committed spring "
        "sweep's 0.05: 3 updates)",
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-evaluation", action="store_true")
    parser.add_argument("--no-profile", action="store_true")
    parser.add_argument("--profile-chunk", type=int, default=None)
    parser.add_argument(
        "--rss-faults", type=int, nargs="*", default=[64, 256], help="sweep sizes"
    )
    parser.add_argument("--rss-timeout", type=float, default=300.0)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/ppo_faults.json")
    )
    args = parser.parse_args(argv)
    record = provenance(None if argv is None else [__file__, *argv])
    config = sb3_config(args.system, args.preset, budget_scale=args.budget_scale)
    n = config.env.system.state_dim
    faults = faults_lib.diagonal(jax.random.key(0), args.faults, n)
    result = record | {
        "benchmark": "ppo_faults",
        "system": args.system,
        "preset": args.preset,
        "config": {k: v for k, v in vars(config).items() if not k.startswith("_")},
        "target": "issue 11 target 7: >= 100k aggregate env-steps/s (SB3 config, "
        "1024 faults)",
        "throughput": throughput(
            config, faults, args.chunk_size, args.repeats, not args.no_evaluation
        ),
    }
    if not args.no_profile:
        result["profile"] = profile(
            config, faults, args.profile_chunk or args.chunk_size, args.repeats
        )
    if args.rss_faults:
        result["sweep_rss"] = sweep_rss(args.system, args.rss_faults, args.rss_timeout)
    loads = [
        result["throughput"]["loadavg_start"][:1],
        result["throughput"]["loadavg_end"][:1],
    ]
    result["loaded"] = any(v and v[0] > LOADED for v in loads)
    write_atomic(args.out, json.dumps(finish(result), indent=1) + "\n")
    summary = {
        "env_steps_per_s": result["throughput"]["env_steps_per_s"],
        "compile_s": result["throughput"]["compile_s"],
        "loaded": result["loaded"],
        "profile_shares": result.get("profile", {}).get("shares"),
        "sgd_trace": result.get("profile", {}).get("sgd_step_trace_ms"),
        "rss": result.get("sweep_rss", {}).get("mib_per_1000_faults"),
    }
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

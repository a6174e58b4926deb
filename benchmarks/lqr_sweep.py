"""The LQR sweep, 4 systems x 4096 faults: cold, cached and warm, against NumPy.

Issue 11's targets 2-4 and 6, and the scaling of the classical sweep. Every side does
what ``jaxtransfer sweep --controller lqr`` does per fault (5 buffer episodes and the
fit of ``P_t``, the estimated fault, both transforms, two CARE designs, 5 policies x
10 evaluation episodes, the diagnostics), on the same diagonal faults, clean preset:

- ``library``: the command line, ``jaxtransfer sweep --system all --controller lqr
  --faults F --strategy none`` (targets 2-4 are the plain sweep), in fresh processes
  writing to a temporary folder: ``cold`` with an empty persistent compilation cache,
  ``cached`` with the cache the cold run filled, ``no_cache`` with
  ``--no-compile-cache``, and ``warm``: ``run_sweep`` on the same configs a second
  time in one process (everything compiled). Each with its peak RSS;
- ``numpy_batched``: ``benchmarks/numpy_sweep.py``'s NumPy/SciPy worker, batched over
  faults and episodes (SciPy's CARE per fault), a fresh process from start to exit;
- ``numpy_per_fault_loop``: the second, labelled baseline: the same NumPy code one
  fault at a time, timed on ``--loop-faults`` faults and extrapolated;
- ``stages``: every stage of the LQR ``per_fault`` jitted on its own and timed warm on
  all faults (system x preset), with the evaluation's env-steps/s and the number of
  loop fusions per step of its compiled scan;
- ``workers``: the cached command with ``--workers 1`` and ``--workers 2``
  (``--workers-chunk``, 512: 8 chunks per system), the ratio is target 6;
- ``devices``: the spring's command with ``--devices 2`` on two host devices at
  ``--devices-chunk`` (1024, the size that used to hang), against ``--devices 1``,
  under ``--device-timeout``;
- ``scaling``: warm ``run_sweep`` time vs faults (``--scaling-faults``, 256 to 16384,
  all systems) and vs episode length (the spring registered with ``--episode-scales``,
  1-8x, its episode);
- ``memory``: peak RSS of the cart-pole command (the largest per-fault buffers) vs
  ``--memory-chunks``, in MiB per 1000 faults of a chunk.
- ``strategies``: issue 12's cost, the command with ``--strategy all`` (the default)
  against ``--strategy none``, cold and cached, in fresh processes, both with the
  sweep flags ``--strategy-flags`` (run_all.sh runs it alone: at the defaults into
  ``lqr_sweep_strategies_default.json``, with 5 and 10 forecast states into
  ``lqr_sweep_strategies_forecast{5,10}.json``).

``--skip`` leaves sections out, ``--systems`` systems (the devices run takes the spring
and the memory run the cart-pole where they are listed, else the first and the last
system). ``run_all.sh`` runs the workers section alone, into its own
``lqr_sweep_workers.json``, so that it can be rerun alone. ``benchmarks/smoke.sh`` runs
it at tiny sizes (a check, not figures).

The load average is recorded before and after every timing; a figure with either
above 1.5 is marked ``loaded``. ``OPENBLAS_NUM_THREADS=1`` unless set.

    python benchmarks/lqr_sweep.py --faults 4096 --skip workers \
        --out results/benchmarks/lqr_sweep.json
    python benchmarks/lqr_sweep.py --faults 4096 \
        --skip library,stages,devices,scaling,memory,strategies \
        --out results/benchmarks/lqr_sweep_workers.json
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy_sweep  # noqa: E402
from _common import figure, finish, load, provenance, run_process  # noqa: E402
from numpy_sweep import sweep_command  # noqa: E402
from soa_rollout import loop_shapes  # noqa: E402

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole")


def warm_runs(
    faults_list, systems, chunk, tmp: Path, episode_scales=(), episode_faults=4096
) -> dict:
    """Warm ``run_sweep`` times, in a fresh process: each setting run once to compile,
    then again into another folder (timed; ``chunks_s``: the chunks' compute in it,
    by faults, so the rest is the runner's). ``episode_scales``: the spring
    registered with its episode this many times longer, on ``episode_faults``
    faults."""
    code = f"""
import dataclasses, json, sys, time
from pathlib import Path
from jaxtransfer import tasks
from jaxtransfer.experiments import SweepConfig, run_sweep
out = Path({str(tmp)!r})
result = {{"faults": {{}}, "chunks_s": {{}}, "episode_length": {{}}}}
def timed(configs, label):
    for c in configs: run_sweep(c, out / ("compile_" + label), progress_fn=None)
    start = time.perf_counter()
    summaries = [run_sweep(c, out / ("warm_" + label), progress_fn=None) for c in configs]
    chunks = sum(s["chunk_compute_s"]["total"] for s in summaries)
    return round(time.perf_counter() - start, 3), round(chunks, 3)
for faults in {list(faults_list)!r}:
    configs = [SweepConfig(system=s, controller="lqr", faults=faults, chunk_size=min(faults, {chunk}),
               preset="clean", strategy="none") for s in {list(systems)!r}]
    result["faults"][faults], result["chunks_s"][faults] = timed(configs, f"f{{faults}}")
system, settings = tasks._lookup("spring_mass")
for scale in {list(episode_scales)!r}:
    name = f"spring_mass_x{{scale}}"
    if name not in tasks.names():
        tasks.register(dataclasses.replace(system, name=name),
                       dataclasses.replace(settings, episode_length=settings.episode_length * scale))
    c = SweepConfig(system=name, controller="lqr", faults={episode_faults}, chunk_size=min({episode_faults}, {chunk}),
                    preset="clean", strategy="none")
    result["episode_length"][settings.episode_length * scale] = timed([c], name)[0]
print(json.dumps(result))
"""
    load_start = load()
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["load_start"], result["load_end"] = load_start, load()
    result["loaded"] = max(load_start, result["load_end"]) > 1.5
    return result


def end_to_end(args, tmp: Path, env: dict) -> dict:
    """Cold, cached, uncached and warm runs of the command on all ``--systems``."""
    cache = tmp / "compile_cache"
    env = env | {"JAXTRANSFER_CACHE_DIR": str(cache)}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    command = sweep_command(tmp / "cold", args.faults, args.systems)
    result = {"command": " ".join(["jaxtransfer", *command[1:-1], "<tmpdir>"])}
    result["cold"] = run_process(command, env)
    result["cold"]["cache"] = (
        "empty JAXTRANSFER_CACHE_DIR (persistent compilation cache)"
    )
    result["cached"] = run_process(
        sweep_command(tmp / "cached", args.faults, args.systems), env
    )
    result["no_cache"] = run_process(
        sweep_command(
            tmp / "no_cache", args.faults, args.systems, "--no-compile-cache"
        ),
        env,
    )
    warm = warm_runs([args.faults], args.systems, 512, tmp / "warm")
    result["warm"] = figure(
        warm["faults"][str(args.faults)],
        warm["load_start"],
        warm["load_end"],
        chunks_s=warm["chunks_s"][str(args.faults)],
    )
    result["warm"]["what"] = "run_sweep of the same configs, second run in one process"
    return result


def numpy_baselines(args, tmp: Path, env: dict, library_out: Path) -> dict:
    """The batched NumPy process, the per-fault loop and their cross-check."""
    folder = tmp / "numpy"
    folder.mkdir()
    for name in args.systems:
        numpy_sweep.prepare(name, "clean", "diagonal", args.faults, 0, folder)
    worker = lambda mode: [  # noqa: E731
        sys.executable,
        str(Path(numpy_sweep.__file__).resolve()),
        "--worker",
        mode,
        str(folder),
        "--system",
        ",".join(args.systems),
        "--loop-faults",
        str(args.loop_faults),
    ]
    result = {"batched": run_process(worker("batched"), env)}
    result["batched"]["worker"] = json.loads((folder / "batched.json").read_text())
    loop = run_process(worker("loop"), env)
    systems = json.loads((folder / "loop.json").read_text())
    result["per_fault_loop"] = loop | {
        "label": "second baseline: the same NumPy/SciPy code one fault at a time in a "
        "Python loop, timed on the first --loop-faults faults and extrapolated",
        "systems": systems,
        "extrapolated_s": round(
            sum(s["extrapolated_to_all_faults_s"] for s in systems.values()), 1
        ),
    }
    check = {}
    for name in args.systems:
        with np.load(folder / f"numpy_{name}.npz") as data:
            ours = dict(data)
        with np.load(library_out / name / "lqr" / "arrays.npz") as data:
            library = dict(data)
        agreement = numpy_sweep.agreement(ours, library)
        check[name] = {
            "mean_return_within_1pct": {
                p: agreement[p]["mean_return_within_1pct"] for p in numpy_sweep.POLICIES
            },
            "diverged_equal": {
                p: agreement[p]["diverged_equal"] for p in numpy_sweep.POLICIES
            },
            **{
                k: agreement[k]
                for k in (
                    "oracle_valid",
                    "certainty_equivalent_valid",
                    "identified_full_rank",
                )
            },
        }
    result["check_against_library"] = check
    return result


def stages(name: str, preset: str, faults: int, repeats: int) -> dict:
    """Warm time of each stage of the LQR ``per_fault`` on ``faults`` faults."""
    import jax
    import jax.numpy as jnp

    from jaxtransfer import tasks
    from jaxtransfer.control import linear_feedback
    from jaxtransfer.control.lqr import lqr_stabilising
    from jaxtransfer.experiments import SweepConfig
    from jaxtransfer.experiments import lqr as lqr_experiment
    from jaxtransfer.experiments.adaptation import fit_sums
    from jaxtransfer.experiments.runner import chunk_evaluator, sweep_faults
    from jaxtransfer.identify import estimate_fault, fit_normal_equations
    from jaxtransfer.rollout import episode_return, rollout_with_sum
    from jaxtransfer.transform import Transform, mismatch_operator, transform_from_fault

    config = SweepConfig(
        system=name,
        controller="lqr",
        faults=faults,
        chunk_size=faults,
        preset=preset,
        strategy="none",
    )
    env = tasks.make(name, preset)
    context = lqr_experiment.context(env, config, None)
    fault_batch = jax.tree.map(jnp.asarray, sweep_faults(config))
    K_s, source, x0s = context["K_s"], context["source"], context["x0s"]
    buffer = context["x0s_buffer"][: config.buffer_episodes]
    vmap = jax.vmap

    summed = fit_sums(*source.B.shape)

    def buffer_rollouts(f):  # the fit's sums, as adapt() keeps them (no rows)
        run = lambda x0: rollout_with_sum(env, linear_feedback, K_s, f, x0, summed)  # noqa: E731
        return vmap(run)(buffer)[1]

    def fit(sums):
        return fit_normal_equations(sums, env.dt)

    def transforms(f, A_t_hat, B_t_hat):
        est = estimate_fault(source.A_hat, source.B_hat, A_t_hat, B_t_hat)
        known = transform_from_fault(source.A, source.B, f.F_A, f.F_B)
        identified = transform_from_fault(source.A_hat, source.B_hat, est.F_A, est.F_B)
        return known, identified

    def designs(f, A_t_hat, B_t_hat):
        A = jnp.stack([f.F_A @ source.A, A_t_hat])
        B = jnp.stack([f.F_B @ source.B, B_t_hat])
        return lqr_stabilising(A, B, env.Q, env.R)

    policy = lqr_experiment.transformed_feedback

    def evaluation(f, params):
        run = lambda p, x0: episode_return(env, policy, p, f, x0)  # noqa: E731
        return vmap(vmap(run, (None, 0)), (0, None))(params, x0s)

    def diagnostics(f, A_t_hat, B_t_hat):
        return mismatch_operator(
            jnp.stack([source.A, source.A_hat]),
            jnp.stack([source.B, source.B_hat]),
            jnp.stack([f.F_A @ source.A, A_t_hat]),
            jnp.stack([f.F_B @ source.B, B_t_hat]),
        )

    def timed(fn, *inputs):
        jitted = jax.jit(vmap(fn))
        start = time.perf_counter()
        compiled = jitted.lower(*inputs).compile()
        compile_s = time.perf_counter() - start
        out = jax.block_until_ready(compiled(*inputs))
        runs = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*inputs))
            runs.append(time.perf_counter() - start)
        return (
            out,
            compiled,
            {"warm_s": round(min(runs), 4), "compile_s": round(compile_s, 3)},
        )

    load_start = load()
    result = {}
    sums, _, result["buffer_rollouts"] = timed(buffer_rollouts, fault_batch)
    (A_t_hat, B_t_hat, _), _, result["fit"] = timed(fit, sums)
    (known, identified), _, result["transforms"] = timed(
        transforms, fault_batch, A_t_hat, B_t_hat
    )
    (K_design, _, ok), _, result["lqr_designs"] = timed(
        designs, fault_batch, A_t_hat, B_t_hat
    )
    m, n = K_s.shape
    count = fault_batch.F_A.shape[0]
    none = Transform(
        S=jnp.zeros((count, m, n), K_s.dtype),
        M=jnp.broadcast_to(jnp.eye(m, dtype=K_s.dtype), (count, m, m)),
    )
    K_design = jnp.where(ok[..., None, None], K_design, 0.0)
    K_tile = jnp.broadcast_to(K_s, (count, m, n))
    gains = jnp.stack([K_tile, K_tile, K_tile, K_design[:, 0], K_design[:, 1]], 1)
    parts = [none, known, identified, none, none]
    params = (gains, jax.tree.map(lambda *a: jnp.stack(a, 1), *parts))
    _, compiled, result["evaluation"] = timed(evaluation, fault_batch, params)
    result["evaluation"]["env_steps_per_s_M"] = round(
        count
        * params[0].shape[1]
        * x0s.shape[0]
        * env.episode_length
        / result["evaluation"]["warm_s"]
        / 1e6,
        1,
    )
    result["evaluation"]["loops"] = loop_shapes(compiled.as_text())
    _, _, result["diagnostics"] = timed(diagnostics, fault_batch, A_t_hat, B_t_hat)
    evaluator = chunk_evaluator(env, config)
    indices = np.arange(count, dtype=np.int32)
    start = time.perf_counter()
    jax.block_until_ready(evaluator(context, fault_batch, indices))
    first = time.perf_counter() - start
    whole = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(evaluator(context, fault_batch, indices))
        whole.append(time.perf_counter() - start)
    result["per_fault_whole"] = {
        "warm_s": round(min(whole), 4),
        "first_call_s": round(first, 3),
    }
    parts_s = sum(
        result[k]["warm_s"]
        for k in (
            "buffer_rollouts",
            "fit",
            "transforms",
            "lqr_designs",
            "evaluation",
            "diagnostics",
        )
    )
    result["sum_of_stages_s"] = round(parts_s, 4)
    return result | figure(0.0, load_start, load())


def stage_profiles(args) -> dict:
    """:func:`stages` for every system and preset, each in a fresh process."""
    out = {}
    for name in args.systems:
        for preset in ("paper", "clean"):
            code = (
                f"import sys, json; sys.path.insert(0, {str(Path(__file__).parent)!r});"
                "import lqr_sweep;"
                f"print(json.dumps(lqr_sweep.stages({name!r}, {preset!r}, "
                f"{args.faults}, {args.repeats})))"
            )
            proc = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True
            )
            out[f"{name}/{preset}"] = json.loads(proc.stdout.strip().splitlines()[-1])
            print(name, preset, out[f"{name}/{preset}"]["per_fault_whole"], flush=True)
    return out


def chunk_time(out: Path, systems, count: int) -> dict:
    """What the runs' chunks took: ``chunk_compute_s``, the compute seconds every
    chunk file records (the first chunk of each pair in each process includes loading
    its program), summed over systems and processes, and ``per_process_chunks_s``,
    that over ``count``; the rest of a run's wall time is outside the chunks (imports,
    tracing, contexts, the gather, the figures, waiting for the other worker)."""
    total = sum(
        json.loads((out / name / "lqr" / "summary.json").read_text())[
            "chunk_compute_s"
        ]["total"]
        for name in systems
    )
    return {
        "chunk_compute_s": round(total, 2),
        "per_process_chunks_s": round(total / count, 2),
    }


def workers(args, tmp: Path, env: dict) -> dict:
    """Target 6: ``--workers 2`` against ``--workers 1``, both from a filled cache.

    One worker is the CLI's own process, whose XLA runs its intra-op threads on every
    core; ``workers_1_one_thread`` is that process held to one XLA thread (the flags
    each ``--workers`` process gets), the like-for-like reference for two workers, and
    ``workers_1_one_core`` the same pinned to core 0 (``taskset``), which shows how
    much of a second core the flags still leave it."""
    from jaxtransfer.sweep_command import WORKER_XLA_FLAGS

    env = env | {"JAXTRANSFER_CACHE_DIR": str(tmp / "compile_cache")}
    one_thread = env | {"XLA_FLAGS": WORKER_XLA_FLAGS}
    chunk = str(args.workers_chunk)
    result = {}
    one_core = ["taskset", "-c", "0"] if shutil.which("taskset") else None
    runs = (
        ("fill", 2, env, []),
        ("fill_one_process", 1, env, []),
        ("workers_1", 1, env, []),
        ("workers_1_one_thread", 1, one_thread, []),
        ("workers_1_one_core", 1, one_thread, one_core),
        ("workers_2", 2, env, []),
    )
    for label, count, label_env, prefix in runs:
        if prefix is None:
            result[label] = "taskset not found"
            continue
        command = sweep_command(
            tmp / label,
            args.faults,
            args.systems,
            "--chunk-size",
            chunk,
            "--workers",
            str(count),
        )
        result[label] = run_process([*prefix, *command], label_env) | chunk_time(
            tmp / label, args.systems, count
        )
    # The fills only fill the cache, once per set of XLA flags (part of its key): the
    # workers' flags, which are also the one-thread run's, and the default ones.
    del result["fill"], result["fill_one_process"]
    identical = []
    for name in args.systems:
        one = np.load(tmp / "workers_1" / name / "lqr" / "arrays.npz")
        two = np.load(tmp / "workers_2" / name / "lqr" / "arrays.npz")
        identical += [np.array_equal(one[k], two[k], equal_nan=True) for k in one.files]
    result["arrays_identical"] = all(identical)
    result["speedup"] = round(result["workers_1"]["s"] / result["workers_2"]["s"], 2)
    result["speedup_over_one_thread"] = round(
        result["workers_1_one_thread"]["s"] / result["workers_2"]["s"], 2
    )
    if isinstance(result["workers_1_one_core"], dict):
        result["speedup_over_one_core"] = round(
            result["workers_1_one_core"]["s"] / result["workers_2"]["s"], 2
        )
    result["command"] = (
        f"jaxtransfer sweep --system {','.join(args.systems)} --controller lqr "
        f"--faults {args.faults} --strategy none --chunk-size {chunk} --workers N "
        "(cached)"
    )
    return result


def strategies(args, tmp: Path, env: dict) -> dict:
    """Issue 12's cost target: the sweep with every strategy (``--strategy all``, the
    default) against the plain one, both with ``--strategy-flags``, cold (each from
    its own empty cache) and cached (a second process on that cache); the ratios are
    all / none."""
    result = {}
    flags = args.strategy_flags.split()
    for strategy in ("none", "all"):
        cache = {"JAXTRANSFER_CACHE_DIR": str(tmp / f"strategy_cache_{strategy}")}
        for label in ("cold", "cached"):
            command = sweep_command(
                tmp / f"strategy_{strategy}_{label}",
                args.faults,
                args.systems,
                *flags,
                strategy=strategy,
            )
            result[f"{strategy}_{label}"] = run_process(command, env | cache)
    result["ratio"] = {
        label: round(result[f"all_{label}"]["s"] / result[f"none_{label}"]["s"], 2)
        for label in ("cold", "cached")
    }
    result["command"] = (
        f"jaxtransfer sweep --system {','.join(args.systems)} --controller lqr "
        f"--faults {args.faults} --strategy none|all {args.strategy_flags}"
    ).rstrip()
    return result


def devices(args, tmp: Path, env: dict) -> dict:
    """``--devices 2`` at a chunk of ``--devices-chunk`` faults (1024 used to hang)
    against 1 device, then again from the cache."""
    env = env | {
        "JAXTRANSFER_CACHE_DIR": str(tmp / "compile_cache"),
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
    }
    system = "spring_mass" if "spring_mass" in args.systems else args.systems[0]
    result = {"chunk_size": args.devices_chunk, "system": system}
    for label, count in (("devices_1", 1), ("devices_2", 2), ("devices_2_cached", 2)):
        command = sweep_command(
            tmp / label,
            args.faults,
            (system,),
            "--chunk-size",
            str(args.devices_chunk),
            "--devices",
            str(count),
        )
        try:
            result[label] = run_process(command, env, timeout=args.device_timeout)
        except subprocess.TimeoutExpired:
            result[label] = f"timeout after {args.device_timeout} s"
    return result


def memory(args, tmp: Path, env: dict) -> dict:
    """Peak RSS of the cart-pole command (the largest per-fault buffers; else the
    last of ``--systems``) vs chunk size, and per 1000 faults."""
    env = env | {"JAXTRANSFER_CACHE_DIR": str(tmp / "compile_cache")}
    system = "cartpole" if "cartpole" in args.systems else args.systems[-1]
    rows = {}
    for chunk in args.memory_chunks:
        command = sweep_command(
            tmp / f"m{chunk}", args.faults, (system,), "--chunk-size", str(chunk)
        )
        rows[chunk] = run_process(command, env)
    chunks = sorted(rows)
    slope = (rows[chunks[-1]]["peak_rss_mb"] - rows[chunks[0]]["peak_rss_mb"]) / (
        (chunks[-1] - chunks[0]) / 1000
    )
    return {
        "system": system,
        "faults": args.faults,
        "by_chunk_size": rows,
        "rss_mb_per_1000_faults_in_a_chunk": round(slope, 1),
        "note": "the runner holds one chunk's buffers at a time, so peak memory grows "
        "with --chunk-size, not with --faults",
    }


SECTIONS = (
    "library", "numpy", "stages", "workers", "devices", "scaling", "memory", "strategies"
)  # fmt: skip
"""What ``--skip`` can leave out, in the order they run."""


def numpy_ratios(library: dict, numpy: dict) -> dict:
    """Target 4: both NumPy baselines' times over the library's cold, cached, warm."""
    loop = numpy["per_fault_loop"]["extrapolated_s"]
    runs = ("cold", "cached", "warm")
    return {
        "ratios_numpy_batched_over_library": {
            k: round(numpy["batched"]["s"] / library[k]["s"], 2) for k in runs
        },
        "ratios_per_fault_loop_over_library": {
            k: round(loop / library[k]["s"], 1) for k in runs
        },
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument(
        "--systems",
        default=",".join(SYSTEMS),
        help="comma-separated (targets 2-4 and 6 are for all four)",
    )
    parser.add_argument("--loop-faults", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device-timeout", type=float, default=300.0)
    parser.add_argument(
        "--workers-chunk",
        type=int,
        default=512,
        help="--chunk-size of the --workers runs (8 chunks per system at 4096)",
    )
    parser.add_argument(
        "--devices-chunk",
        type=int,
        default=1024,
        help="--chunk-size of the --devices runs (1024 used to hang)",
    )
    parser.add_argument(
        "--scaling-faults", type=int, nargs="+", default=[256, 1024, 4096, 16384]
    )
    parser.add_argument(
        "--episode-scales",
        type=int,
        nargs="+",
        default=[1, 2, 4, 8],
        help="the spring's episode length times these, on --faults faults",
    )
    parser.add_argument(
        "--memory-chunks", type=int, nargs="+", default=[256, 512, 1024, 2048]
    )
    parser.add_argument(
        "--strategy-flags",
        default="",
        help="sweep flags of both runs of the strategies section, e.g. "
        "'--buffer-episodes 1 --forecast-episodes 5'",
    )
    parser.add_argument(
        "--skip",
        default="",
        help=f"comma-separated sections to skip, of {', '.join(SECTIONS)}; the NumPy "
        "baselines run only with the library's end-to-end runs",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/lqr_sweep.json")
    )
    args = parser.parse_args()
    args.systems = tuple(args.systems.split(","))
    skip = set(args.skip.split(",")) - {""}
    if unknown := sorted(skip - set(SECTIONS)):
        parser.error(f"--skip takes sections from {SECTIONS}, got {unknown}")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    env = dict(os.environ)
    result = provenance() | {
        "faults": args.faults,
        "systems": ",".join(args.systems),
        "family": "diagonal",
        "preset": "clean",
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        if "library" not in skip:
            result["library"] = end_to_end(args, tmp, env)
            print("library", json.dumps(result["library"]), flush=True)
        if not {"library", "numpy"} & skip:
            result["numpy"] = numpy_baselines(args, tmp, env, tmp / "cold")
            result |= numpy_ratios(result["library"], result["numpy"])
            print("ratios", result["ratios_numpy_batched_over_library"], flush=True)
        if "stages" not in skip:
            result["stages"] = stage_profiles(args)
        if "workers" not in skip:
            result["workers"] = workers(args, tmp, env)
            print("workers", result["workers"]["speedup"], flush=True)
        if "devices" not in skip:
            result["devices"] = devices(args, tmp, env)
        if "scaling" not in skip:
            result["scaling"] = warm_runs(
                args.scaling_faults,
                args.systems,
                512,
                tmp / "scaling",
                args.episode_scales,
                args.faults,
            )
            print("scaling", result["scaling"], flush=True)
        if "memory" not in skip:
            result["memory"] = memory(args, tmp, env)
        if "strategies" not in skip:
            result["strategies"] = strategies(args, tmp, env)
            print("strategies", result["strategies"]["ratio"], flush=True)
    finish(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

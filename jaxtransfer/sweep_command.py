"""``jaxtransfer sweep``: one :class:`~jaxtransfer.experiments.SweepConfig` per system
and controller from the parsed options, run in this process, over hosts or in local
worker processes, then the figures and the output folder's ``README.md``."""

import argparse
import concurrent.futures
import contextlib
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxtransfer import plugins, tasks

SWEEP_LISTS = {"system": "systems", "controller": "controllers"}
"""SweepConfig fields that the command line takes as comma-separated lists."""
WORKER_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false"
"""XLA flags of each ``--workers`` process: Eigen's kernels on one thread, so that N
workers share N cores (XLA's own intra-op pool is not limited, and takes some of a
second core: a process with this flag ran its chunks 1.4x faster unpinned than
pinned to one core, docs/benchmarks.md)."""
SWEEP_FILES = ("arrays.npz", "faults.csv", "summary.json")
"""What a sweep writes per system and controller (beside its ``chunks/``)."""
TOP_FILES = (
    "README.md",
    "transfer_outcomes.png",
    "jumpstart_distributions.png",
    "jumpstart_vs_magnitude.png",
    "time_to_threshold.png",
)
"""What a sweep writes at the top of its ``--out``."""


def sweep_configs(args: argparse.Namespace) -> list:
    """One :class:`SweepConfig` per system and controller; each controller gets the
    options it reads. An option that no chosen controller reads, set away from its
    default, is refused."""
    from jaxtransfer.experiments import CONTROLLERS, SweepConfig
    from jaxtransfer.experiments.config import controller_fields, field_defaults

    defaults = field_defaults()
    specific = set(controller_fields())
    used = {o for c in args.controller for o in CONTROLLERS[c].options}
    for name in sorted(specific - used):
        if getattr(args, name) != defaults[name]:
            option = "--" + name.replace("_", "-")
            readers = [c for c, e in CONTROLLERS.items() if name in e.options]
            raise ValueError(
                f"{option} applies only to --controller {'/'.join(readers)}"
            )
    common = {f.name for f in dataclasses.fields(SweepConfig)} - specific
    configs = []
    for controller in args.controller:
        names = (common - set(SWEEP_LISTS)) | set(CONTROLLERS[controller].options)
        options = {name: getattr(args, name) for name in names}
        configs += [
            SweepConfig(system=system, controller=controller, **options)
            for system in args.system
        ]
    return configs


def sweep(args: argparse.Namespace, command: str) -> None:
    """Run ``jaxtransfer sweep`` on parsed ``args`` (``command``: the line, for the
    README). Every system/family pair and the ``--out`` folder are checked before any
    sweep starts.

    Raises:
        ValueError: naming a bad option, family, plugin, folder or failed worker.
    """
    import jax

    from jaxtransfer import _io, faults
    from jaxtransfer.experiments.runner import check_out, record_out
    from jaxtransfer.experiments.summary import (
        fine_tuning_table,
        strategy_table,
        summary_table,
    )
    from jaxtransfer.plotting import plot_sweep

    if not args.distributed:
        for name in ("coordinator", "num_processes", "process_id"):
            if getattr(args, name) is not None:
                option = "--" + name.replace("_", "-")
                raise ValueError(f"{option} applies only with --distributed")
    if args.workers > 1 and (args.distributed or args.devices > 1):
        other = "--distributed" if args.distributed else "--devices"
        raise ValueError(f"--workers does not combine with {other}")
    if args.pin_workers and args.workers == 1:
        raise ValueError("--pin-workers applies only with --workers 2 or more")
    # Both must precede any JAX operation in the process (a plugin's check runs some):
    # after one, --devices gets too few devices and --distributed fails.
    if args.devices > 1:  # host devices on CPU
        with contextlib.suppress(RuntimeError):
            jax.config.update("jax_num_cpu_devices", args.devices)
    if args.distributed:
        jax.distributed.initialize(
            coordinator_address=args.coordinator,
            num_processes=args.num_processes,
            process_id=args.process_id,
        )
    args.system = plugins.resolve_all(args.system)
    configs = sweep_configs(args)
    for config in configs:  # validate every family/system pair before running any
        env = tasks.make(config.system, config.preset)
        faults.check_family(
            config.family,
            env.system.state_dim,
            env.paper_fault,
            env.system.actuator_states,
        )
    family = Path(args.family).stem if args.family.endswith(".npz") else args.family
    out = args.out if args.out is not None else Path("results") / "sweeps" / family
    own = [f"{c.system}/{c.controller}/{name}" for c in configs for name in SWEEP_FILES]
    check_out(out, [*TOP_FILES, *own])
    record_out(out, own)  # now, so that a sweep killed after one pair resumes here
    commit = _io.git_commit()  # the code this process loaded, not the tree at the end
    if args.workers > 1:
        _run_workers(args.workers, configs, out, args.argv, args.pin_workers)
    else:
        if args.worker is not None:  # one of the --workers processes
            index, count = (int(v) for v in args.worker.split("/"))
            process = dict(process_index=index, process_count=count)
        else:
            process = dict(
                process_index=jax.process_index(), process_count=jax.process_count()
            )
        _run_pipelined(configs, out, process | dict(stall_s=args.stall_seconds))
        if args.worker is not None or process["process_index"] != 0:
            return
    paths = [out / c.system / c.controller / "arrays.npz" for c in configs]
    figures = plot_sweep(out, paths)
    summaries = [path.with_name("summary.json") for path in paths]
    table = summary_table(summaries)
    if strategies := strategy_table(summaries):
        table += f"\nSafe-adaptation strategies (docs/safety.md):\n\n{strategies}"
    if tuning := fine_tuning_table(summaries):
        table += f"\nRL fine-tuning, time to threshold (docs/sweeps.md):\n\n{tuning}"
    record_out(out, [*(p.name for p in figures), "README.md"])
    _io.write_atomic(
        out / "README.md",
        f"# Sweep: {args.family}\n\nCommand: `{command}` (preset {args.preset}, seed "
        f"{args.seed}); commit {commit}; {jax.device_count()} "
        f"{jax.default_backend()} device(s)"
        f"{f', {args.workers} worker processes' if args.workers > 1 else ''}"
        f"{' pinned to one CPU each' if args.pin_workers else ''}. "
        "Regenerate the figures with "
        f"`jaxtransfer plot {out}`.\n\n{table}",
    )
    print(table)


def _run_pipelined(configs: list, out: Path, options: dict) -> None:
    """``run_sweep`` each config in turn (with ``options``) while a thread prepares
    the later ones in order (``runner.prepare``: each context computed, each chunk
    program traced and compiled): Python's tracing and XLA's compile then overlap the
    chunks' compute."""
    from jaxtransfer.experiments import run_sweep
    from jaxtransfer.experiments.runner import prepare

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        ahead = [pool.submit(prepare, config, out) for config in configs]
        try:
            for config, prepared in zip(configs, ahead, strict=True):
                run_sweep(config, out, prepared=prepared.result(), **options)
        finally:  # an error or interrupt: no more preparing (the current one ends)
            pool.shutdown(cancel_futures=True)


def _run_workers(
    count: int, configs: list, out: Path, argv: list[str], pin: bool = False
) -> None:
    """Run the sweep in ``count`` local worker processes and wait for them.

    Worker ``k`` reruns this command with ``--worker k/count``: it computes the chunks
    ``i`` with ``i % count == k`` of every sweep (``run_sweep``'s striping, as hosts
    do), worker 0 waits for the others' chunk files and writes each sweep's arrays and
    summary. Each gets Eigen on one thread (:data:`WORKER_XLA_FLAGS`) and, with ``pin``,
    one CPU (the ``k``-th of those this process may use, cyclically). This process
    only waits, then draws the figures; if a worker fails the others are stopped.

    Raises:
        ValueError: naming the worker that failed, with the end of its error output.
    """
    chunks = min(-(-c.faults // c.chunk_size) for c in configs)
    if chunks < count:
        print(
            f"[sweep] warning: {chunks} chunk(s) for {count} workers; lower "
            "--chunk-size to give every worker a share",
            file=sys.stderr,
        )
    flags = os.environ.get("XLA_FLAGS", "")
    env = dict(os.environ, XLA_FLAGS=f"{flags} {WORKER_XLA_FLAGS}".strip())
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    base = [sys.executable, "-m", "jaxtransfer.cli", *_without_workers(argv)]
    with (
        tempfile.TemporaryDirectory(prefix="jaxtransfer-workers-") as logs,
        contextlib.ExitStack() as stack,
    ):
        # Worker 0 reports progress here; the others' error output goes to files.
        files = [
            stack.enter_context(open(Path(logs) / f"worker_{k}.log", "w"))
            for k in range(1, count)
        ]
        cpus = sorted(os.sched_getaffinity(0))
        workers = [
            subprocess.Popen(
                [*base, "--worker", f"{k}/{count}", "--out", str(out)],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=None if k == 0 else files[k - 1],
                preexec_fn=(
                    (lambda cpu=cpus[k % len(cpus)]: os.sched_setaffinity(0, {cpu}))
                    if pin
                    else None
                ),
            )
            for k in range(count)
        ]
        try:
            pending = dict(enumerate(workers))
            while pending:
                for k, worker in list(pending.items()):
                    if worker.poll() is None:
                        continue
                    del pending[k]
                    if worker.returncode != 0:
                        log = Path(logs) / f"worker_{k}.log"
                        tail = log.read_text().strip().splitlines()[-1:] if k else []
                        raise ValueError(
                            f"worker {k}/{count} failed (exit {worker.returncode})"
                            + "".join(f": {line}" for line in tail)
                        )
                time.sleep(0.05)
        finally:
            for worker in workers:
                if worker.poll() is None:
                    worker.terminate()
            for worker in workers:
                worker.wait()


def _without_workers(argv: list[str]) -> list[str]:
    """``argv`` without ``--workers N`` (``--workers=N``), ``--pin-workers`` and ``--out
    DIR``."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg == "--pin-workers":
            continue
        if arg in ("--workers", "--out"):
            skip = True
            continue
        if arg.startswith(("--workers=", "--out=")):
            continue
        kept.append(arg)
    return kept

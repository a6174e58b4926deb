"""Sweeps over many faults: a jitted, vmapped chunk inside an honest Python outer loop.

The hot path is pure and compiled: one chunk of faults goes through one ``jit(vmap)``
call of a controller's ``per_fault`` (:func:`chunk_evaluator`), optionally split over
local devices along the fault axis with ``shard_map`` (each device runs the vmapped
``per_fault`` on its own faults: no collective, whatever the chunk size; GSPMD's
automatic partitioning instead gathered the batch around LAPACK calls, and two host
devices on two busy cores could wait on each other forever). On CPU, separate worker
processes (``jaxtransfer sweep --workers N``, the ``process_index`` striping below)
use the cores better. Around it, NOT jitted, a thin loop writes each
finished chunk atomically to ``<out>/<system>/<controller>/chunks/``, skips chunks
already on disk (so rerunning an interrupted command resumes it), reports progress,
and at the end concatenates the per-fault arrays into ``arrays.npz`` (and the table
``faults.csv``) and summarises them in ``summary.json``. Several processes (hosts)
sharing ``out`` split the chunks. :func:`prepare` does a sweep's work before its first
chunk (the context, tracing and compile) ahead, so that the CLI overlaps it with the
previous sweep's chunks.
"""

import dataclasses
import hashlib
import json
import os
import sys
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from jaxtransfer import _io, tasks
from jaxtransfer import faults as fault_families
from jaxtransfer.env import Env
from jaxtransfer.experiments import faults_csv, progress, watchdog
from jaxtransfer.experiments.adaptation import fault_states
from jaxtransfer.experiments.base import controller
from jaxtransfer.experiments.config import SweepConfig
from jaxtransfer.experiments.summary import summarise
from jaxtransfer.faults import Fault

_COMPILED: dict[tuple, Callable] = {}
_STARTED = time.time()
"""When this process imported the runner: older temporary files are stale."""
NOT_TRACED = ("family", "faults", "chunk_size")
"""The :class:`SweepConfig` fields that ``per_fault`` never reads (the faults arrive as
arguments, and a chunk's shape retraces by itself): every other field, the seed
included, is in the key of the compiled evaluator."""


def chunk_evaluator(env: Env, config: SweepConfig) -> Callable:
    """``jit(vmap(per_fault))`` over ``(faults, indices)`` for ``config``'s
    controller, compiled once per setting of the fields but :data:`NOT_TRACED`;
    ``indices: (N,)`` int32 are the faults' positions in the sweep. With
    ``config.devices > 1``, a ``shard_map`` of it over that many local devices: each
    runs its slice of the chunk, nothing is exchanged."""
    experiment = controller(config.controller)
    key = (env, *(v for k, v in vars(config).items() if k not in NOT_TRACED))
    if key not in _COMPILED:
        per_fault = lambda context, fault, index: experiment.per_fault(  # noqa: E731
            env, config, fault_states(env, config, context, index), fault, index
        )
        batched = jax.vmap(per_fault, in_axes=(None, 0, 0))
        if config.devices > 1:
            spec = jax.sharding.PartitionSpec
            batched = jax.shard_map(
                batched,
                mesh=_mesh(config.devices),
                in_specs=(spec(), spec("faults"), spec("faults")),
                out_specs=spec("faults"),
                check_vma=False,
            )
        _COMPILED[key] = jax.jit(batched)
    return _COMPILED[key]


def _mesh(devices: int) -> jax.sharding.Mesh:
    """A 1-D mesh ``("faults",)`` over the first ``devices`` local devices.

    Raises:
        ValueError: when fewer local devices exist.
    """
    available = jax.local_devices()
    if devices > len(available):
        raise ValueError(
            f"--devices {devices} but only {len(available)} local device(s); on CPU set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={devices}, or use "
            f"--workers {devices} (separate processes, recommended on CPU)"
        )
    return jax.sharding.Mesh(np.array(available[:devices]), ("faults",))


def sweep_faults(config: SweepConfig) -> Fault:
    """The sweep's faults, ``(N, n, n)`` NumPy arrays (chunks are sliced host-side)."""
    env = tasks.make(config.system, config.preset)
    sampled = fault_families.sample(
        config.family,
        env.system.state_dim,
        config.faults,
        config.seed,
        paper_fault=env.paper_fault,
        actuator_states=env.system.actuator_states,
    )
    return jax.tree.map(np.asarray, sampled)


MANIFEST = ".jaxtransfer-sweep.json"
"""The files a sweep wrote into its ``--out`` folder, so that a later sweep there
overwrites them and nothing else."""


def check_out(out: Path, files: list[str]) -> None:
    """Refuse, before any work, an ``out`` that is a file, cannot be written, or
    holds one of ``files`` (relative paths) that no sweep wrote there.

    Raises:
        ValueError: naming the problem.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    existing = out
    while not existing.exists():
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out} cannot be written ({existing} is not writable)")
    ours = set(_manifest(out))
    for name in files:
        if (out / name).exists() and name not in ours:
            raise ValueError(
                f"--out {out} holds a {name} that jaxtransfer sweep did not write; "
                "use another --out"
            )


def _manifest(out: Path) -> list[str]:
    path = Path(out) / MANIFEST
    try:
        return json.loads(path.read_text())["files"]
    except (OSError, ValueError, KeyError):
        return []


def record_out(out: Path, files: list[str]) -> None:
    """Add ``files`` to ``out``'s manifest (see :func:`check_out`)."""
    names = sorted({*_manifest(out), *map(str, files)})
    _io.write_atomic(
        Path(out) / MANIFEST, json.dumps({"files": names}, indent=1) + "\n"
    )


CHUNK_EXTRAS = ("__meta__", "__seconds__")
"""The entries of a chunk file besides its per-fault arrays."""


class ChunkError(ValueError):
    """A chunk file on disk is unreadable or belongs to a different sweep."""


def _save_chunk(path: Path, arrays: dict, meta: dict, seconds: float) -> None:
    """``arrays`` with their ``meta`` and the ``seconds`` the chunk took to compute."""
    _io.save_npz_atomic(
        path,
        __meta__=np.asarray(json.dumps(meta)),
        __seconds__=np.asarray(seconds),
        **arrays,
    )


def _load_chunk(path: Path, meta: dict) -> tuple[dict, float | None]:
    """A chunk's arrays and compute seconds (``None`` in chunks from before they were
    recorded)."""
    try:
        with open(path, "rb") as file, np.load(file) as data:
            stored = json.loads(str(data["__meta__"]))
            seconds = float(data["__seconds__"]) if "__seconds__" in data else None
            arrays = {k: data[k] for k in data.files if k not in CHUNK_EXTRAS}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as error:
        raise ChunkError(
            f"chunk file {path} is corrupt ({type(error).__name__}: {error}); delete it "
            "and rerun the same command to recompute it"
        ) from None
    if stored != meta:
        raise ChunkError(
            f"chunk file {path} belongs to a different sweep ({stored} != {meta}); use "
            "another --out or delete the folder"
        )
    return arrays, seconds


def _digest(faults: Fault) -> str:
    """A short hash of a fault set's ``F_A`` and ``F_B``."""
    data = np.asarray(faults.F_A).tobytes() + np.asarray(faults.F_B).tobytes()
    return hashlib.sha256(data).hexdigest()[:16]


def _finished(folder: Path, finished: dict) -> dict | None:
    """The ``summary.json`` of a sweep in ``folder`` that finished with the same
    ``{fingerprint, fault_sha256}`` (its chunks may be gone: they are not committed),
    else ``None``."""
    try:
        stored = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if stored.get("finished") != finished or not (folder / "arrays.npz").exists():
        return None
    return stored


def _sharded(tree, devices: int):
    if devices == 1:
        return tree
    sharding = jax.sharding.NamedSharding(
        _mesh(devices), jax.sharding.PartitionSpec("faults")
    )
    return jax.device_put(tree, sharding)


class _SweepState(NamedTuple):
    """A sweep's task, faults and folder; ``finished``, what its ``summary.json``
    records once done; ``stored``, the ``summary.json`` of a sweep in ``folder``
    that finished under the same settings and faults (else ``None``)."""

    env: Env
    faults: Fault
    folder: Path
    finished: dict
    stored: dict | None


def _sweep_state(config: SweepConfig, out: Path) -> _SweepState:
    """``config``'s :class:`_SweepState` under ``out``."""
    faults = sweep_faults(config)
    folder = Path(out) / config.system / config.controller
    finished = {"fingerprint": config.fingerprint(), "fault_sha256": _digest(faults)}
    return _SweepState(
        tasks.make(config.system, config.preset),
        faults,
        folder,
        finished,
        _finished(folder, finished),
    )


def _chunk(faults: Fault, i: int, size: int) -> Fault:
    """Chunk ``i`` of ``faults``, ``size`` faults a chunk (the last may be short)."""
    return jax.tree.map(lambda a: a[i * size : (i + 1) * size], faults)


def _chunk_inputs(chunk: Fault, i: int, total: int, config: SweepConfig) -> tuple:
    """``(faults, indices)``: the inputs of chunk ``i`` (its faults ``chunk`` of the
    sweep's ``total``), padded to ``config.chunk_size`` with the last fault (one
    compiled shape for every chunk) and placed on ``config.devices`` devices."""
    size, count = config.chunk_size, chunk.F_A.shape[0]
    padded = jax.tree.map(
        lambda a: np.concatenate([a, np.repeat(a[-1:], size - count, 0)]), chunk
    )
    indices = np.minimum(np.arange(i * size, (i + 1) * size), total - 1)
    return _sharded((padded, indices.astype(np.int32)), config.devices)


class Prepared(NamedTuple):
    """What :func:`prepare` computed ahead of a sweep: its settings' fingerprint, the
    controller's context and the compiled chunk program."""

    fingerprint: str
    context: dict
    program: Callable


def _context_and_program(
    env: Env, config: SweepConfig, folder: Path, inputs: tuple, verbose: bool
) -> tuple[dict, Callable]:
    """The controller's context and the compiled chunk program for chunk ``inputs``,
    with a line before each and after the compile (``verbose``)."""
    label = f"{config.system}/{config.controller}" if verbose else None
    with progress.stage(label, "computing the controller's context"):
        context = controller(config.controller).context(env, config, folder)
    what = f"the chunk program ({config.chunk_size} faults)"
    with progress.stage(label, f"tracing {what}"):
        lowered = chunk_evaluator(env, config).lower(context, *inputs)
    with progress.stage(label, f"compiling {what}", _cache_folder()):
        program = lowered.compile()
    return context, program


def _cache_folder() -> str | None:
    """JAX's persistent compilation cache folder, ``None`` when it is off."""
    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir


def prepare(config: SweepConfig, out: Path, verbose: bool = True) -> Prepared | None:
    """The context of ``config``'s sweep under ``out`` and its compiled chunk program,
    for :func:`run_sweep`; ``None`` when the sweep finished earlier under the same
    settings. Run in a thread while another sweep computes its chunks, the tracing and
    XLA's compile overlap that computation. ``verbose``: report the compile."""
    env, faults, folder, _, stored = _sweep_state(config, out)
    if stored is not None:
        return None
    chunk = _chunk(faults, 0, config.chunk_size)
    inputs = _chunk_inputs(chunk, 0, faults.F_A.shape[0], config)
    context, program = _context_and_program(env, config, folder, inputs, verbose)
    return Prepared(config.fingerprint(), context, program)


def _stall_hint(folder: Path) -> str:
    return (
        f"the finished chunks are kept in {folder / 'chunks'}: rerun the same command "
        "to resume; if it stalls again, try --workers 2 --pin-workers or a smaller "
        "--chunk-size, or raise --stall-seconds"
    )


def print_progress(
    label: str, done: int, total: int, faults_done: int, faults: int, elapsed: float
) -> None:
    """The default ``progress_fn``: one line per finished chunk, with an ETA."""
    eta = elapsed / max(done, 1) * (total - done)
    line = (
        f"[{label}] chunk {done}/{total} ({faults_done}/{faults} faults) "
        f"{elapsed:.1f} s elapsed, ETA {eta:.1f} s"
    )
    if sys.stderr.isatty():  # one line redrawn in place; a log gets a line per chunk
        print(
            "\r" + line, end="\n" if done == total else "", file=sys.stderr, flush=True
        )
    else:
        print(line, file=sys.stderr, flush=True)


def _compute_seconds(seconds) -> dict:
    """``{total, chunks_timed}``: the summed compute seconds of the chunks that
    recorded theirs, whichever process and run computed them."""
    timed = [s for s in seconds if s is not None]
    return {"total": round(sum(timed), 2), "chunks_timed": len(timed)}


def run_sweep(
    config: SweepConfig,
    out: Path,
    progress_fn: Callable | None = print_progress,
    *,
    process_index: int = 0,
    process_count: int = 1,
    poll_s: float = 5.0,
    wait_s: float = 6 * 3600.0,
    prepared: Prepared | None = None,
    stall_s: float = watchdog.STALL_S,
) -> dict | None:
    """Run (or resume) one sweep; returns its summary and writes arrays and summary.

    Files under ``out/<system>/<controller>/``: ``chunks/chunk_#####.npz`` (one per
    chunk, written atomically), then ``arrays.npz`` (all faults), ``faults.csv`` (a
    row per fault, :mod:`~jaxtransfer.experiments.faults_csv`) and ``summary.json``
    (its ``wall_time_s`` is this process's; ``chunk_compute_s`` sums the compute time
    each chunk file records, whichever run made it; ``finished`` the fingerprint and
    fault hash). A sweep whose ``summary.json`` records the same ``finished`` is not
    recomputed: its ``arrays.npz`` is summarised again, keeping the recorded times.
    ``progress_fn(label, chunks_done, chunks, faults_done, faults, elapsed_s)`` is
    called after each chunk (``None``: silent).

    Several processes (hosts) sharing ``out`` split the chunks: process ``k`` of ``P``
    computes chunks ``i`` with ``i % P == k``. Process 0 then waits for the others'
    chunk files (polling every ``poll_s`` s, for at most ``wait_s`` s) and writes the
    arrays and summary; the others return ``None`` once their share is on disk.

    ``prepared``: :func:`prepare`'s result for this ``config`` (``None``: the context
    is computed, and the chunk program compiled, when a chunk first needs them).
    ``stall_s``: a chunk that leaves the process idle that long, or that runs far
    longer than the earlier ones, ends the process with a one-line error
    (:mod:`~jaxtransfer.experiments.watchdog`; ``0``: never). Temporary files that
    an interrupted run left in ``chunks/`` are deleted.

    Raises:
        ChunkError: for a corrupt or foreign chunk file.
        TimeoutError: when other processes' chunks are still missing after ``wait_s``.
        ValueError: for a ``prepared`` made under other settings.
    """
    if prepared is not None and prepared.fingerprint != config.fingerprint():
        raise ValueError("prepared was made for a sweep under other settings")
    if not 0 <= process_index < process_count:
        raise ValueError(
            f"process_index must be in [0, {process_count}), got {process_index}"
        )
    experiment = controller(config.controller)
    env, faults, folder, finished, stored = _sweep_state(config, out)
    magnitude = np.asarray(fault_families.magnitude(faults))
    total = faults.F_A.shape[0]
    if stored is not None:
        if progress_fn is not None:
            print(
                f"[{config.system}/{config.controller}] finished earlier under the same "
                f"settings ({folder / 'summary.json'}): summarised again, not recomputed",
                file=sys.stderr,
                flush=True,
            )
        if process_index != 0:
            return None
        with np.load(folder / "arrays.npz") as data:
            arrays = {k: data[k] for k in data.files}
        kept = ("config", "wall_time_s", "chunk_compute_s", "finished")
        summary = summarise(arrays, experiment.summary) | {k: stored[k] for k in kept}
        _io.write_atomic(folder / "summary.json", json.dumps(summary, indent=1) + "\n")
        return summary
    context = None if prepared is None else prepared.context
    program = None if prepared is None else prepared.program
    size = config.chunk_size
    n_chunks = -(-total // size)
    t0 = time.perf_counter()
    _io.remove_stale_temporaries(folder / "chunks", older_than=_STARTED)
    chunks, seconds, others = {}, {}, {}
    for i in range(n_chunks):
        path = folder / "chunks" / f"chunk_{i:05d}.npz"
        chunk = _chunk(faults, i, size)
        count = chunk.F_A.shape[0]
        meta = {
            "fingerprint": config.fingerprint(),
            "chunk": i,
            "faults": count,
            "fault_sha256": _digest(chunk),
        }
        if path.exists():
            chunks[i], seconds[i] = _load_chunk(path, meta)
        elif i % process_count != process_index:
            others[i] = (path, meta)
            continue
        else:
            inputs = _chunk_inputs(chunk, i, total, config)
            if program is None:
                context, program = _context_and_program(
                    env, config, folder, inputs, progress_fn is not None
                )
            label = f"{config.system}/{config.controller} chunk {i + 1}/{n_chunks}"
            progress.start_chunk(None if progress_fn is None else label)
            timed = [s for s in seconds.values() if s is not None]
            start = time.perf_counter()
            try:
                with watchdog.watch(
                    label,
                    _stall_hint(folder),
                    stall_s,
                    max(timed) if timed else None,
                ):
                    result = jax.block_until_ready(program(context, *inputs))
            finally:
                progress.start_chunk(None)
            seconds[i] = time.perf_counter() - start
            arrays = {k: np.asarray(v)[:count] for k, v in result.items()}
            _save_chunk(path, arrays, meta, seconds[i])
            chunks[i] = arrays
        if progress_fn is not None:
            progress_fn(
                f"{config.system}/{config.controller}",
                i + 1,
                n_chunks,
                min((i + 1) * size, total),
                total,
                time.perf_counter() - t0,
            )
    if process_index != 0:
        return None
    deadline = time.perf_counter() + wait_s
    while others:  # chunks of other processes: wait until they are on disk
        for i, (path, meta) in list(others.items()):
            if path.exists():
                chunks[i], seconds[i] = _load_chunk(path, meta)
                del others[i]
        if others and time.perf_counter() > deadline:
            missing = ", ".join(path.name for path, _ in others.values())
            raise TimeoutError(
                f"after {wait_s:.0f} s the other processes' chunks are still missing "
                f"from {folder / 'chunks'}: {missing}"
            )
        if others:
            time.sleep(poll_s)
    chunks = [chunks[i] for i in range(n_chunks)]
    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    arrays["F_A"], arrays["F_B"] = np.asarray(faults.F_A), np.asarray(faults.F_B)
    arrays["fault_magnitude"] = magnitude
    table = faults_csv.render(arrays)  # per-fault arrays only, before the extras
    if experiment.extras is not None:
        arrays |= {k: np.asarray(v) for k, v in experiment.extras(env, config).items()}
    _io.save_npz_atomic(folder / "arrays.npz", **arrays)
    _io.write_atomic(folder / "faults.csv", table)
    summary = summarise(arrays, experiment.summary) | {
        "config": dataclasses.asdict(config),
        "wall_time_s": round(time.perf_counter() - t0, 2),
        "chunk_compute_s": _compute_seconds(seconds.values()),
        "finished": finished,
    }
    _io.write_atomic(folder / "summary.json", json.dumps(summary, indent=1) + "\n")
    return summary

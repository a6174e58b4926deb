"""Provenance and process timing shared by the benchmarks (not part of the library)."""

import os
import resource
import shlex
import subprocess
import sys
import time
from pathlib import Path

LOADED = 1.5
"""A figure measured while the 1-minute load average exceeded this is marked ``loaded``."""
ROOT = Path(__file__).resolve().parents[1]


def load() -> float:
    return round(os.getloadavg()[0], 2)


def host_reference() -> dict:
    """Seconds of two fixed single-thread workloads that run no library code (median
    of 3), so that a slow host tells itself apart from a slow library: the same
    machine type ran 5-7x slower on some days, with a normal load average. Also
    :func:`two_process_speed`, what the host's second core adds."""
    import numpy as np
    import scipy.linalg

    A, B = np.array([[0.0, 1.0], [-1.0, -0.1]]), np.array([[0.0], [1.0]])

    def python_loop():
        total = 0
        for i in range(1_000_000):
            total += i
        return total

    def care():
        for _ in range(200):
            scipy.linalg.solve_continuous_are(A, B, np.eye(2), np.eye(1))

    return {
        "work": "a 1e6-step Python loop; 200 SciPy CAREs of a 2-state system",
        "python_loop_s": round(median_s(python_loop), 4),
        "scipy_care_s": round(median_s(care), 4),
        "two_processes": two_process_speed(),
    }


def _workload(kind: str) -> float:
    """Median seconds of 3 repeats of a fixed single-thread workload: ``"matmul"``,
    200 float32 256x256 NumPy matmuls (SIMD-bound, in cache; one BLAS thread under
    ``OPENBLAS_NUM_THREADS=1``), or ``"copy"``, 10 copies of 64 MiB (memory-bound)."""
    import numpy as np

    if kind == "matmul":
        a0 = np.random.default_rng(0).standard_normal((256, 256)).astype(np.float32)

        def work():
            a = a0
            for _ in range(200):
                a = a @ a0
                a /= np.abs(a).max()

    else:
        source, target = np.ones(1 << 24, np.float32), np.empty(1 << 24, np.float32)

        def work():
            for _ in range(10):
                np.copyto(target, source)

    return median_s(work)


def median_s(work) -> float:
    """Median seconds of 3 calls of ``work()``."""
    times = []
    for _ in range(3):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return sorted(times)[1]


def two_process_speed() -> dict:
    """How fast each of two processes runs a :func:`_workload` at once, against one
    alone: about 1 where the host's two cores work apart, about 0.5 where they share
    what the workload needs (one physical core for the matmuls, as two hyperthreads
    do; the memory bandwidth for the copies), which bounds what ``--workers 2`` can
    gain."""
    env = os.environ | {"OPENBLAS_NUM_THREADS": "1"}

    def run(kind):
        code = (
            f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"from _common import _workload; print(_workload({kind!r}))"
        )
        return subprocess.Popen(
            [sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True
        )

    def alone_and_together(kind):
        alone = float(run(kind).communicate()[0])
        pair = [run(kind), run(kind)]
        return alone, max(float(p.communicate()[0]) for p in pair)

    alone, together = alone_and_together("matmul")
    copy_alone, copy_together = alone_and_together("copy")
    return {
        "work": "per process, the median of 3: 200 float32 256x256 NumPy matmuls (one "
        "BLAS thread), and 10 copies of 64 MiB; one process alone, then two at once",
        "alone_s": round(alone, 4),
        "together_s": round(together, 4),
        "speed_each": round(alone / together, 2),
        "copy_alone_s": round(copy_alone, 4),
        "copy_together_s": round(copy_together, 4),
        "copy_speed_each": round(copy_alone / copy_together, 2),
    }


def provenance(argv: list[str] | None = None) -> dict:
    """Command, commit, machine (``jaxtransfer._io.machine``), where the library was
    imported from (``PYTHONPATH`` may point at another checkout), the host's
    :func:`host_reference` timings, the load and the time now."""
    import jaxtransfer
    from jaxtransfer._io import git_commit, machine

    argv = sys.argv if argv is None else argv
    return {
        "command": "python " + shlex.join([os.path.relpath(argv[0], ROOT), *argv[1:]]),
        "commit": git_commit(),
        "machine": machine(),
        "imported_from": str(Path(jaxtransfer.__file__).resolve().parent),
        "host_reference": host_reference(),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
        "load_start": list(os.getloadavg()),
        "started_unix_s": round(time.time(), 1),
    }


def finish(result: dict) -> dict:
    """Adds the load at the end, whether any figure was measured loaded, and the
    benchmark's whole wall time (``wall_s``, from :func:`provenance`)."""
    result["load_end"] = list(os.getloadavg())
    if "started_unix_s" in result:
        result["wall_s"] = round(time.time() - result["started_unix_s"], 1)
    result["loaded_anywhere"] = (
        max(result["load_start"][0], result["load_end"][0]) > LOADED
    )
    return result


def report(result: dict, out: Path | None) -> None:
    """:func:`finish` ``result``, print it as JSON and write it to ``out`` (if any)."""
    import json

    text = json.dumps(finish(result), indent=1)
    print(text)
    if out:
        out.write_text(text + "\n")


def figure(seconds: float, load_start: float, load_end: float, **extra) -> dict:
    """One timing with its load averages and the ``loaded`` mark."""
    return {
        "s": round(seconds, 3),
        "load_start": load_start,
        "load_end": load_end,
        "loaded": max(load_start, load_end) > LOADED,
        **extra,
    }


def run_process(
    command: list[str],
    env: dict | None = None,
    timeout: float = 1800.0,
    cwd: Path | None = None,
):
    """Run ``command`` to completion: ``figure(wall_s, ..., peak_rss_mb=..., cpu_s=...,
    cores=...)``.

    From ``wait4``: the child's peak resident set size in MiB, and the CPU time (user +
    system) of the child and the descendants it waited for (``--workers``' processes);
    ``cores`` is CPU time over wall time.

    Raises:
        subprocess.CalledProcessError: for a non-zero exit (stderr's tail attached).
        subprocess.TimeoutExpired: after ``timeout`` s (the child is killed).
    """
    load_start = load()
    start = time.perf_counter()
    with subprocess.Popen(
        command,
        env=env,
        cwd=cwd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    ) as child:
        deadline = start + timeout
        while True:
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                child.kill()
                child.wait()
                raise subprocess.TimeoutExpired(command, timeout)
            time.sleep(0.02)
        wall = time.perf_counter() - start
        code = os.waitstatus_to_exitcode(status)
        child.returncode = code
        error = child.stderr.read()
    if code != 0:
        raise subprocess.CalledProcessError(code, command, stderr=error[-2000:])
    cpu = usage.ru_utime + usage.ru_stime
    return figure(
        wall,
        load_start,
        load(),
        peak_rss_mb=round(usage.ru_maxrss / 1024, 1),
        cpu_s=round(cpu, 3),
        cores=round(cpu / wall, 2),
    )


def chunk_config(system: str, controller: str, strategy: str, faults: int, **overrides):
    """The :class:`~jaxtransfer.experiments.SweepConfig` of one chunk of ``faults``:
    the system's actuator faults where it has actuators, else the diagonal family;
    ``overrides``: other fields."""
    from jaxtransfer import tasks
    from jaxtransfer.experiments import SweepConfig

    actuated = bool(tasks.make(system).system.actuator_states)
    return SweepConfig(
        system=system,
        controller=controller,
        family="actuators" if actuated else "diagonal",
        faults=faults,
        chunk_size=faults,
        strategy=strategy,
        **overrides,
    )


def self_peak_rss_mb() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)

"""Provenance and safe writes, for the library and the benchmarks alike.

- :func:`git_commit`: the commit a result was made at;
- :func:`write_atomic` and :func:`save_npz_atomic`: a file appears whole or not at all
  (a temporary file in the same folder, then ``os.replace``), so an interrupted run
  never leaves a half-written result;
- :func:`machine`: what a benchmark or a sweep ran on, with the load average.
"""

import contextlib
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np


def git_commit() -> str:
    """The current commit of the source tree (``+dirty`` if it has uncommitted
    changes to tracked files outside ``results/``, which holds outputs, not code), or
    ``"unknown"`` outside a checkout."""

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            check=True,
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short", "HEAD")
        dirty = git(
            "status",
            "--porcelain",
            "--untracked-files=no",
            "--",
            ":(top,exclude)results",
        )
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


TEMPORARY_SUFFIX = ".partial"
"""The suffix of a file being written: no ``*.npz`` or ``*.json`` pattern matches it."""


def _temporary(path: Path) -> tuple[int, str]:
    """An open descriptor and the name of a new temporary file beside ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX
    )


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    fd, tmp = _temporary(path)
    try:
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_npz_atomic(path: str | Path, **arrays) -> None:
    """``numpy.savez(path, **arrays)``, atomically (see :func:`write_atomic`)."""
    path = Path(path)
    fd, tmp = _temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def remove_stale_temporaries(folder: str | Path, older_than: float) -> list[Path]:
    """Delete the temporary files that an interrupted write left in ``folder``: those
    of :func:`write_atomic` and :func:`save_npz_atomic` (and the ``*.tmp.npz`` of
    earlier versions) last modified before ``older_than`` (a ``time.time()``), so that
    a live writer's file is kept. Returns the deleted paths."""
    removed = []
    for pattern in (f".*{TEMPORARY_SUFFIX}", "*.tmp.npz"):
        for path in Path(folder).glob(pattern):
            with contextlib.suppress(OSError):
                if path.stat().st_mtime < older_than:
                    path.unlink()
                    removed.append(path)
    return removed


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return []


def _cpu_model() -> str:
    """``/proc/cpuinfo``'s model name and vector extensions (Linux leaves
    ``platform.processor`` empty), e.g. ``"AMD EPYC (avx2, fma)"``, or ``""``."""
    try:
        with open("/proc/cpuinfo") as file:
            info = dict(
                line.split(":", 1)
                for line in file.read().split("\n\n")[0].splitlines()
                if ":" in line
            )
    except OSError:
        return ""
    info = {k.strip(): v.strip() for k, v in info.items()}
    simd = [f for f in ("avx2", "avx512f", "fma") if f in info.get("flags", "").split()]
    model = info.get("model name", "")
    return f"{model} ({', '.join(simd)})" if simd else model


def machine() -> dict:
    """Platform, cores, versions, JAX devices and the load average now."""
    import jax

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or _cpu_model(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "loadavg": load_average(),
    }

"""A chunk that stops making progress ends the sweep with a one-line error.

A compiled chunk cannot be interrupted from Python: a program that never returns (a
deadlock inside XLA, as jaxlib's batched LAPACK kernels once caused) would keep the
sweep waiting for ever. :func:`watch` runs beside the chunk in a thread and calls it
stalled when either

- the process used less than :data:`IDLE_CORES` of a core for ``stall_s`` seconds in
  a row (every thread waiting: the mark of a deadlock; a slow chunk keeps a core
  busy), or
- the chunk ran :data:`SLOWDOWN` times longer than the slowest earlier chunk of the
  sweep, and at least ``stall_s``.

Then it prints what stalled and what to try, and ends the process (exit code
:data:`EXIT_CODE`). Finished chunks are already on disk, so rerunning the same
command resumes from them.
"""

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable

STALL_S = 300.0
"""Default seconds of idleness (or least overrun) that make a chunk stalled."""
IDLE_CORES = 0.02
"""CPU use, in cores, below which the process counts as idle."""
SLOWDOWN = 20.0
"""How many times the slowest earlier chunk a chunk may take before it is stalled."""
EXIT_CODE = 3
"""The exit code of a process ended by the watchdog."""


def _exit(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
    sys.stdout.flush()
    os._exit(EXIT_CODE)


@contextlib.contextmanager
def watch(
    label: str,
    hint: str,
    stall_s: float = STALL_S,
    expected_s: float | None = None,
    on_stall: Callable[[str], None] = _exit,
):
    """Watch the work inside the ``with`` block, named ``label``; on a stall call
    ``on_stall`` with a one-line message that ends with ``hint`` (the default prints
    it and ends the process). ``expected_s``: the slowest earlier chunk, if any.
    ``stall_s <= 0`` turns the watchdog off."""
    if stall_s <= 0:
        yield
        return
    done = threading.Event()
    poll = min(5.0, stall_s / 10)

    def run():
        start = time.monotonic()
        idle_since, cpu = start, time.process_time()
        while not done.wait(poll):
            now, used = time.monotonic(), time.process_time()
            if used - cpu > IDLE_CORES * poll:
                idle_since = now
            cpu = used
            running = now - start
            if now - idle_since >= stall_s:
                why = f"every thread idle for {now - idle_since:.0f} s"
            elif expected_s and running >= max(stall_s, SLOWDOWN * expected_s):
                why = f"{running:.0f} s, against {expected_s:.1f} s for the slowest earlier chunk"
            else:
                continue
            on_stall(f"jaxtransfer sweep: error: [{label}] stalled ({why}); {hint}")
            return

    thread = threading.Thread(target=run, name="jaxtransfer-watchdog", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()

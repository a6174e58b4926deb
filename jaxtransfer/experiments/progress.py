"""Progress lines of a running sweep: per finished chunk, and inside long chunks.

The runner reports each finished chunk through its ``progress_fn``. A PPO chunk of a
thousand faults runs for minutes as one compiled call, so its training loops also
report every update from inside the computation (``jax.debug.callback``, logging only);
:func:`inside_chunk` turns those calls into at most one line every
:data:`INTERVAL_S` seconds, and only while the runner has switched it on. Tracing and
compiling, which take minutes for the larger programs, report through :func:`stage`.
"""

import contextlib
import sys
import threading
import time

import jax

INTERVAL_S = 10.0
"""Least time between two lines from inside one chunk."""

_state = {"label": None, "start": 0.0, "last": 0.0}


def start_chunk(label: str | None) -> None:
    """Report updates from inside the chunk about to run under ``label`` (``None``:
    stay silent)."""
    now = time.perf_counter()
    _state.update(label=label, start=now, last=now)


def inside_chunk(name: str, total: int, update) -> None:
    """The ``progress`` callback of a training loop: update ``update`` of ``total``
    of the fine-tune ``name`` has finished (called once per fault of the batch)."""
    label = _state["label"]
    now = time.perf_counter()
    if label is None or now - _state["last"] < INTERVAL_S:
        return
    _state["last"] = now
    print(
        f"[{label}] inside the chunk: {name} update {int(update) + 1}/{total}, "
        f"{now - _state['start']:.0f} s",
        file=sys.stderr,
        flush=True,
    )


HEARTBEAT_S = 30.0
"""Time between two "still compiling" lines."""


@contextlib.contextmanager
def stage(label: str | None, doing: str, cache: str | None | bool = False):
    """Lines around one stage of preparing a chunk program under ``label`` (``None``:
    silent): ``doing`` before it ("tracing the chunk program"), a line every
    :data:`HEARTBEAT_S` while it runs, and its time after it. For a compile,
    ``cache`` is the persistent compilation cache's folder (``None``: off), and the
    last line says whether the cache supplied the program or will supply it next
    time; ``False``: not a compile."""
    if label is None:
        yield
        return
    hits = []
    listener = lambda event, **_: event == CACHE_HIT and hits.append(event)  # noqa: E731
    jax.monitoring.register_event_listener(listener)
    start, done = time.perf_counter(), threading.Event()

    def heartbeat():
        while not done.wait(HEARTBEAT_S):
            say(label, f"still {doing}, {time.perf_counter() - start:.0f} s")

    say(label, doing)
    thread = threading.Thread(target=heartbeat, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        jax.monitoring.unregister_event_listener(listener)
    note = ""
    if cache is None:
        note = " (the persistent compilation cache is off)"
    elif cache is not False:
        note = (
            f" (read from the persistent compilation cache {cache})"
            if hits
            else f" (the next run reads it from the persistent compilation cache {cache})"
        )
    say(label, f"done {doing} in {time.perf_counter() - start:.1f} s{note}")


CACHE_HIT = "/jax/compilation_cache/cache_hits"
"""JAX's monitoring event for a program read from the persistent cache."""


def say(label: str, message: str) -> None:
    print(f"[{label}] {message}", file=sys.stderr, flush=True)

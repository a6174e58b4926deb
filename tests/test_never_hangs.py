"""No program can deadlock XLA:CPU in jaxlib's batched LAPACK kernels, and a sweep that
stalls all the same ends with an error.

The default ``jaxtransfer sweep`` hung on the spacecraft: two batched LAPACK kernels
running at once each blocked one of the two pool threads (``jaxtransfer._lapack_inline``
has the mechanism). The checks: every LAPACK call of the programs that hung stays
under jaxlib's split; the guarded lowering gives each matrix's plain LAPACK result
bit for bit; the pattern that hung runs 20 times in a row; the watchdog ends a stalled
chunk with one line.
"""

import os
import re
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtransfer import _lapack_inline, _linalg
from jaxtransfer.experiments import watchdog

pytestmark = pytest.mark.skipif(
    not _lapack_inline.needed(), reason="this jaxlib never splits a LAPACK batch"
)

CALL = re.compile(r"stablehlo\.custom_call @(lapack_\w+)\(.*?:\s*\((.*?)\)\s*->", re.S)


def lapack_calls(lowered_text: str) -> list[tuple[str, tuple[int, ...]]]:
    """``(target, first operand shape)`` of every LAPACK custom call in StableHLO."""
    calls = []
    for target, operands in CALL.findall(lowered_text):
        shape = re.match(r"tensor<([\dx]*)x?[a-z]", operands.split(",")[0].strip())
        dims = tuple(int(d) for d in shape.group(1).split("x") if d)
        calls.append((target, dims))
    return calls


def split_by_jaxlib(target: str, shape: tuple[int, ...]) -> bool:
    """Whether jaxlib 0.10 would split this call over the pool (an upper bound on its
    flop estimate: :data:`_lapack_inline.COST_BOUND`)."""
    core = 1 if target.startswith("lapack_dgtsv") or "gtsv" in target else 2
    batch, matrix = shape[:-core], shape[-core:]
    return int(np.prod(batch)) > _lapack_inline.sub_batch(list(matrix))


def branch(x):
    """One branch of ``shared/diagnostics/lapack_deadlock.py``, through the project's
    entry points: a float64 eigendecomposition, then a pseudo-inverse (an SVD)."""
    s = _linalg.matmul(x, jnp.swapaxes(x, -1, -2))
    w, v = _linalg.symmetric_eigen(s, 8)
    return jnp.sum(_linalg.pinv(v * w[..., None, :] + x)) + jnp.sum(w)


def pattern(xs):
    """Six independent branches: on two pool threads, two of them hung."""
    return sum(branch(xs[k] * (k + 1)) for k in range(xs.shape[0]))


def test_the_pattern_that_hung_makes_no_call_jaxlib_would_split():
    with jax.enable_x64(True):
        xs = jnp.zeros((6, 512, 14, 14), jnp.float64)
        calls = lapack_calls(jax.jit(pattern).lower(xs).as_text())
    assert {t for t, _ in calls} >= {"lapack_dsyevd_ffi", "lapack_dgesdd_ffi"}
    assert not [c for c in calls if split_by_jaxlib(*c)]


def test_the_pattern_that_hung_runs_20_times_in_a_row():
    """In a process of its own, so that a hang is a timeout here, not a stalled
    suite; the unguarded program hangs on its first call on the 2-core machine."""
    code = textwrap.dedent(
        """
        import jax, jax.numpy as jnp
        jax.config.update("jax_enable_x64", True)
        from tests.test_never_hangs import pattern
        xs = jax.random.normal(jax.random.key(0), (6, 512, 14, 14))
        program = jax.jit(pattern)
        for i in range(20):
            program(xs + i).block_until_ready()
        print("20 calls")
        """
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "20 calls"


@settings(max_examples=6, deadline=None)
@given(
    batch=st.integers(1, 40),
    n=st.sampled_from([5, 9, 14]),
    seed=st.integers(0, 2**16),
)
def test_a_looped_batch_gives_each_matrix_its_plain_lapack_result(batch, n, seed):
    """The guarded lowering loops over sub-batches (with padding where they do not
    divide the batch); each matrix's results are those of one plain LAPACK call on
    it alone, bit for bit."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(batch, n, n))
    S = X @ np.swapaxes(X, -1, -2) + n * np.eye(n)

    def decompositions(x, s):
        w, v = jnp.linalg.eigh(s)
        u, sv, vt = jnp.linalg.svd(x)
        lu, _, perm = jax.lax.linalg.lu(x)
        chol = jnp.linalg.cholesky(s)
        tri = jax.lax.linalg.triangular_solve(chol, x, left_side=True, lower=True)
        return w, v, u, sv, vt, lu, perm, chol, tri

    with jax.enable_x64(True):
        together = jax.jit(decompositions)(X, S)
        one = jax.jit(decompositions)
        alone = [one(X[i], S[i]) for i in range(batch)]
    for k, result in enumerate(together):
        expected = np.stack([np.asarray(a[k]) for a in alone])
        np.testing.assert_array_equal(np.asarray(result), expected, err_msg=str(k))


def test_the_spacecraft_chunk_program_makes_no_call_jaxlib_would_split():
    """The program that hung: the spacecraft's LQR chunk at the default chunk size,
    every strategy."""
    from jaxtransfer import tasks
    from jaxtransfer.experiments import SweepConfig
    from jaxtransfer.experiments.base import controller
    from jaxtransfer.experiments.runner import (
        _chunk,
        _chunk_inputs,
        chunk_evaluator,
        sweep_faults,
    )

    config = SweepConfig(system="spacecraft", controller="lqr")  # the default sweep's
    env = tasks.make(config.system, config.preset)
    faults = sweep_faults(config)
    inputs = _chunk_inputs(_chunk(faults, 0, config.chunk_size), 0, 1024, config)
    context = controller(config.controller).context(env, config, None)
    text = chunk_evaluator(env, config).lower(context, *inputs).as_text()
    calls = lapack_calls(text)
    assert calls and not [c for c in calls if split_by_jaxlib(*c)]


def test_the_watchdog_ends_an_idle_chunk_with_one_line():
    messages = []
    with watchdog.watch("sys/lqr chunk 1/2", "try this", 0.5, None, messages.append):
        time.sleep(1.5)  # every thread idle, as in the deadlock
    assert len(messages) == 1
    assert re.fullmatch(
        r"jaxtransfer sweep: error: \[sys/lqr chunk 1/2\] stalled \(every thread idle "
        r"for \d+ s\); try this",
        messages[0],
    )


def test_the_watchdog_ends_a_chunk_far_slower_than_the_earlier_ones():
    messages = []
    with watchdog.watch("sys/lqr chunk 2/2", "hint", 0.3, 0.01, messages.append):
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # busy: not idle, but 20x the slowest chunk
            pass
    assert len(messages) == 1 and "against 0.0 s for the slowest" in messages[0]


def test_the_watchdog_leaves_a_busy_chunk_alone():
    messages = []
    with watchdog.watch("sys/lqr chunk 1/2", "hint", 0.5, None, messages.append):
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            pass
    assert messages == []


def test_a_stalled_process_exits_with_its_one_line_error():
    code = textwrap.dedent(
        """
        import time
        from jaxtransfer.experiments import watchdog
        with watchdog.watch("spacecraft/lqr chunk 2/2", "rerun to resume", 0.5):
            time.sleep(30)
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == watchdog.EXIT_CODE
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxtransfer sweep: error: [")
    assert lines[0].endswith("rerun to resume")

"""jaxlib's batched LAPACK kernels, lowered so that they cannot deadlock XLA:CPU.

Before 0.11.1, jaxlib splits a batched LAPACK call worth more than
:data:`SPLIT_FLOPS` into tasks on XLA:CPU's intra-op thread pool and blocks its own
thread until they finish (``ParallelBatchMap`` in ``jaxlib/cpu/lapack_kernels.cc``).
Two such calls running at once on a two-thread pool leave no thread to run the tasks,
and the program never returns: the default ``jaxtransfer sweep`` met it in the
spacecraft's chunk program, and six independent branches of batched ``eigh`` and
``svd`` in one jitted function meet it on their first call
(``tests/test_never_hangs.py``).

:func:`install` re-registers the CPU lowering of every LAPACK primitive. A batch that
jaxlib would split is lowered as a loop (``lax.map``) over sub-batches that each stay
under the split, so every kernel runs inline on the thread that calls it, whatever
runs beside it: no program can hang there, whatever its system size, chunk size or
strategies, a plugin's own ``jnp.linalg`` calls included. Each matrix still goes
through the same LAPACK routine with the same arguments, so the results are bit for
bit those of the plain lowering. Upstream runs every batch inline from jaxlib 0.11.1
on, where :func:`install` does nothing.
"""

import math

import jax.numpy as jnp
import jaxlib
from jax import lax
from jax._src.interpreters import mlir

SPLIT_FLOPS = 200_000
"""jaxlib's ``kMinWorkPerTask``: a batch whose flop estimate reaches it is split."""
COST_BOUND = 30
"""``COST_BOUND * d**3`` bounds jaxlib's flop estimate of every LAPACK kernel on one
matrix whose dimensions are at most ``d`` (the largest is the complex SVD's
``3 * 10 * m * n * min(m, n)``)."""
PRIMITIVES = {
    "cholesky": 2,
    "eig": 2,
    "eigh": 2,
    "geqp3": 2,
    "geqrf": 2,
    "hessenberg": 2,
    "householder_product": 2,
    "lu": 2,
    "ormqr": 2,
    "schur": 2,
    "svd": 2,
    "triangular_solve": 2,
    "tridiagonal": 2,
    "tridiagonal_solve": 1,
}
"""The LAPACK primitives, each with the number of trailing (matrix) axes of its first
operand; the axes before them are the batch, shared by every operand and result."""
FIXED_IN = (0, 11, 1)
"""The first jaxlib whose LAPACK kernels never split a batch."""

_installed: dict = {}


def sub_batch(matrix_dims: list[int]) -> int:
    """The most matrices of at most ``max(matrix_dims)`` a side that one kernel call
    may take and still run inline."""
    d = max(matrix_dims, default=1)
    return max(1, (SPLIT_FLOPS - 1) // (COST_BOUND * d**3))


def _batch_shape(ctx, core: int) -> tuple[int, ...] | None:
    """The batch shape of a LAPACK call, or ``None`` when an operand or result does
    not start with it (then the call is lowered as it was)."""
    first = ctx.avals_in[0].shape
    batch = tuple(first[: len(first) - core])
    for aval in (*ctx.avals_in, *ctx.avals_out):
        if tuple(aval.shape[: len(batch)]) != batch:
            return None
    return batch


def _inline_rule(primitive, core: int, plain):
    """A CPU lowering of ``primitive`` that loops over sub-batches small enough to run
    inline, and lowers a batch already that small with the ``plain`` rule."""

    def rule(ctx, *operands, **params):
        batch = _batch_shape(ctx, core)
        if not batch:
            return plain(ctx, *operands, **params)
        dims = [d for aval in ctx.avals_in for d in aval.shape[len(batch) :]]
        size, count = sub_batch(dims), math.prod(batch)
        if count <= size:
            return plain(ctx, *operands, **params)

        def looped(*args):
            steps = -(-count // size)
            flat = [a.reshape(count, *a.shape[len(batch) :]) for a in args]
            padded = [  # the last matrix repeated: a whole number of sub-batches
                jnp.concatenate([a, jnp.repeat(a[-1:], steps * size - count, 0)])
                for a in flat
            ]
            split = [a.reshape(steps, size, *a.shape[1:]) for a in padded]

            def call(sub):
                out = primitive.bind(*sub, **params)
                return list(out) if primitive.multiple_results else [out]

            results = lax.map(call, split)
            results = [
                r.reshape(steps * size, *r.shape[2:])[:count].reshape(
                    *batch, *r.shape[2:]
                )
                for r in results
            ]
            return results if primitive.multiple_results else results[0]

        return mlir.lower_fun(looped, multiple_results=primitive.multiple_results)(
            ctx, *operands
        )

    return rule


def needed(version: str = jaxlib.__version__) -> bool:
    """Whether jaxlib ``version`` splits LAPACK batches over the thread pool."""
    numbers = tuple(int(part) for part in version.split(".")[:3] if part.isdigit())
    return numbers < FIXED_IN


def install() -> None:
    """Lower every LAPACK primitive on CPU through :func:`_inline_rule` (once; nothing
    where jaxlib runs its batches inline itself)."""
    if _installed or not needed():
        return
    cpu = mlir._platform_specific_lowerings["cpu"]
    for primitive, entry in list(cpu.items()):
        core = PRIMITIVES.get(primitive.name)
        if core is None:
            continue
        _installed[primitive] = entry
        rule = _inline_rule(primitive, core, entry.rule)
        mlir.register_lowering(primitive, rule, platform="cpu", inline=entry.inline)


def uninstall() -> None:
    """Restore jax's own CPU lowerings (for a benchmark of what :func:`install`
    costs; a program lowered without it can hang on jaxlib < 0.11.1)."""
    for primitive, entry in _installed.items():
        mlir.register_lowering(
            primitive, entry.rule, platform="cpu", inline=entry.inline
        )
    _installed.clear()


install()

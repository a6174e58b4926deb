"""Small-matrix products written as unrolled broadcast multiply-and-add.

On CPU, ``vmap``-ped ``jnp.matmul`` of tiny (n <= 4) operands lowers to batched dot
kernels that run 25-75x slower than the same product spelled out elementwise
(jax-ml/jax#33004). A ``jnp.sum`` over the contracted axis is still a reduce, which
XLA:CPU keeps out of the surrounding loop fusion: in an RK4 rollout that made every
step several kernels and ran 4x slower than adding the ``q`` products one by one
(``benchmarks/rollout_ceiling.py``). Every hot-path product goes through these two
helpers, whose contraction is a Python-unrolled chain of adds.
"""

import functools

import jax
import jax.numpy as jnp


def matvec(M: jax.Array, v: jax.Array) -> jax.Array:
    """``M @ v`` for ``M: (..., p, q)``, ``v: (..., q)`` -> ``(..., p)``."""
    products = M * v[..., None, :]
    return functools.reduce(jnp.add, [products[..., j] for j in range(M.shape[-1])])


def matvec_columns(M: jax.Array, v: jax.Array) -> jax.Array:
    """:func:`matvec` with ``v`` sliced before it is multiplied: the same products,
    summed in the same order.

    For a ``v`` stacked from components (the rollouts' state), XLA folds each slice
    of the stack back into its component, so the stack is never materialised; with
    :func:`matvec` it is, once a step. The policies evaluated in rollouts use this
    one.
    """
    terms = [M[..., :, j] * v[..., j, None] for j in range(M.shape[-1])]
    return functools.reduce(jnp.add, terms)


def matmul(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for ``A: (..., p, q)``, ``B: (..., q, r)`` -> ``(..., p, r)``."""
    terms = [A[..., :, k, None] * B[..., None, k, :] for k in range(A.shape[-1])]
    return functools.reduce(jnp.add, terms)


def trace(M: jax.Array) -> jax.Array:
    """``tr M`` for ``M: (..., p, p)`` -> ``(...)``, by unrolled adds (a reduce, which
    XLA:CPU keeps out of a loop's fusion, is avoided)."""
    return functools.reduce(jnp.add, [M[..., i, i] for i in range(M.shape[-1])])


def broadcast_batch(*arrays: jax.Array) -> list[jax.Array]:
    """Broadcast the leading (batch) axes of matrices ``(..., p, q)`` to a common shape.

    Explicit, so that batched solvers work under ``jax_numpy_rank_promotion="raise"``.
    """
    batch = jnp.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    return [jnp.broadcast_to(a, batch + a.shape[-2:]) for a in arrays]


# ---------------------------------------------------------------------------------
# Small dense linear algebra, unrolled over the entries.
#
# ``jnp.linalg`` on batched tiny matrices runs LAPACK once per matrix from a loop
# (and, sharded over host devices, makes XLA gather the batch around each call). The
# routines below work on a matrix as a list of rows of entries, each entry an array
# of the batch shape (a scalar inside ``vmap``): every step is elementwise over the
# batch, so XLA fuses it into loops over the whole batch. They are for the small,
# static sizes of this package (n <= 8); their cost grows as n^3 operations per
# matrix, their compiled size as n^3 too.


def entries(M: jax.Array) -> list[list[jax.Array]]:
    """``M: (..., p, q)`` as ``p`` rows of ``q`` entries ``(...)``."""
    return [[M[..., i, j] for j in range(M.shape[-1])] for i in range(M.shape[-2])]


def from_entries(rows) -> jax.Array:
    """The inverse of :func:`entries`: rows of entries ``(...)`` as ``(..., p, q)``."""
    return jnp.stack([jnp.stack(list(row), -1) for row in rows], -2)


UNROLLED_INVERSE_MAX = 4
"""Largest ``N`` that :func:`inverse_and_logdet` eliminates entry by entry; above it
XLA:CPU's fusion repeats the elimination in each output's loop (an 8x8 inverse
compiled for 20 s and ran 300x slower than LAPACK), so LAPACK's LU is used."""


def inverse_and_logdet(M: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(M^-1, log|det M|)`` for ``M: (..., N, N)``.

    For ``N <= UNROLLED_INVERSE_MAX``: Gauss-Jordan elimination with partial pivoting
    (the largest remaining entry of each column, as LAPACK's ``getrf``), unrolled on
    the entries. Larger: one LAPACK LU, its triangular solves and its diagonal. A
    singular ``M`` gives non-finite results.
    """
    N = M.shape[-1]
    if N > UNROLLED_INVERSE_MAX:
        lu, _, permutation = jax.lax.linalg.lu(M)
        logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu, axis1=-2, axis2=-1))), -1)
        eye = jnp.broadcast_to(jnp.eye(N, dtype=M.dtype), M.shape)
        rhs = jnp.take_along_axis(eye, permutation[..., :, None], axis=-2)
        lower = jax.lax.linalg.triangular_solve(
            lu, rhs, left_side=True, lower=True, unit_diagonal=True
        )
        inverse = jax.lax.linalg.triangular_solve(
            lu, lower, left_side=True, lower=False
        )
        return inverse, logdet
    a = entries(M)
    zero, one = jnp.zeros_like(a[0][0]), jnp.ones_like(a[0][0])
    b = [[one if i == j else zero for j in range(N)] for i in range(N)]
    logdet = zero
    for k in range(N):
        for r in range(k + 1, N):  # bring the largest |a[r][k]|, r >= k, to row k
            swap = jnp.abs(a[r][k]) > jnp.abs(a[k][k])
            for rows in (a, b):
                top, other = rows[k], rows[r]
                rows[k] = [
                    jnp.where(swap, y, x) for x, y in zip(top, other, strict=True)
                ]
                rows[r] = [
                    jnp.where(swap, x, y) for x, y in zip(top, other, strict=True)
                ]
        pivot = a[k][k]
        logdet = logdet + jnp.log(jnp.abs(pivot))
        scale = 1.0 / pivot
        a[k] = [x * scale for x in a[k]]
        b[k] = [x * scale for x in b[k]]
        for i in range(N):
            if i == k:
                continue
            factor = a[i][k]
            a[i] = [x - factor * y for x, y in zip(a[i], a[k], strict=True)]
            b[i] = [x - factor * y for x, y in zip(b[i], b[k], strict=True)]
    return from_entries(b), logdet


def solve_small(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A^-1 B`` for a small ``A: (..., N, N)`` (an LQR's ``R``), ``B: (..., N, r)``:
    :func:`inverse_and_logdet`'s inverse times ``B``."""
    return matmul(inverse_and_logdet(A)[0], B)


def cholesky_factor(rows: list[list[jax.Array]]) -> list[list[jax.Array]]:
    """The lower Cholesky factor ``L`` (``M = L L^T``) of a symmetric positive definite
    ``M`` given as rows of entries (:func:`entries`, any layout of the batch): row
    ``i`` of the result holds ``L[i][:i + 1]``. A matrix that is not positive definite
    gives non-finite entries."""
    N = len(rows)
    L = []
    for i in range(N):
        row = []
        for j in range(i + 1):
            s = rows[i][j]
            above = row if j == i else L[j]
            for k in range(j):
                s = s - row[k] * above[k]
            row.append(jnp.sqrt(s) if i == j else s / L[j][j])
        L.append(row)
    return L


def cholesky_solve(L: list[list[jax.Array]], b: list[jax.Array]) -> list[jax.Array]:
    """``M^-1 b`` for ``b`` a list of ``N`` entries, from ``M``'s :func:`cholesky_factor`:
    forward then back substitution."""
    N = len(b)
    y = []
    for i in range(N):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y.append(s / L[i][i])
    x = [None] * N
    for i in reversed(range(N)):
        s = y[i]
        for k in range(i + 1, N):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return x


def lstsq(A: jax.Array, B: jax.Array) -> jax.Array:
    """The least-squares ``X`` minimising ``||A X - B||`` for ``A: (..., p, q)`` of full
    column rank (``p >= q``), ``B: (..., p, r)``: Householder QR of ``[A | B]``, one
    column at a time on whole arrays, then back substitution. Rank deficiency gives
    non-finite or huge entries (LAPACK's ``gelsd`` returns the minimum-norm solution).
    """
    p, q = A.shape[-2:]
    M = jnp.concatenate([A, B], -1)
    rows = jnp.arange(p)
    for j in range(q):
        below = rows >= j
        x = jnp.where(below, M[..., :, j], 0.0)
        norm = jnp.sqrt(jnp.sum(x * x, -1))
        head = M[..., j, j]
        alpha = -jnp.where(head >= 0, 1.0, -1.0) * norm
        v = x - jnp.where(rows == j, alpha[..., None], 0.0)
        vv = jnp.sum(v * v, -1)
        scale = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0)
        w = jnp.sum(v[..., :, None] * M, -2)  # v^T M
        M = M - (scale[..., None, None] * v[..., :, None]) * w[..., None, :]
    R, rhs = M[..., :q, :q], M[..., :q, q:]
    X = [None] * q
    for i in reversed(range(q)):
        total = rhs[..., i, :]
        for j in range(i + 1, q):
            total = total - R[..., i, j, None] * X[j]
        X[i] = total / R[..., i, i, None]
    return jnp.stack(X, -2)


UNROLLED_EIGEN_MAX = 6
"""Largest ``p`` that :func:`symmetric_eigen` diagonalises by unrolled Jacobi
rotations; above it the ``p (p - 1) / 2`` rotations of a sweep, chained in one loop
body, made XLA:CPU compile for minutes (p = 14: 5 min), so LAPACK's ``eigh`` is used."""


def symmetric_eigen(G: jax.Array, sweeps: int) -> tuple[jax.Array, jax.Array]:
    """``(w, V)`` with ``G = V diag(w) V^T`` for symmetric ``G: (..., p, p)``, by
    ``sweeps`` cyclic Jacobi sweeps on whole arrays (each rotation zeroes one
    off-diagonal pair; convergence is quadratic, and 8 sweeps reach double precision
    for p <= 6); for ``p > UNROLLED_EIGEN_MAX`` by ``jnp.linalg.eigh`` (``sweeps``
    unused). Eigenvalues unsorted: ``w: (..., p)``, ``V: (..., p, p)`` (columns).
    """
    p = G.shape[-1]
    if p > UNROLLED_EIGEN_MAX:
        return jnp.linalg.eigh(G)
    index = jnp.arange(p)
    pairs = [(i, j) for i in range(p) for j in range(i + 1, p)]

    def rotate_columns(M, i, j, c, s):
        col_i, col_j = M[..., :, i], M[..., :, j]
        new_i = c[..., None] * col_i - s[..., None] * col_j
        new_j = s[..., None] * col_i + c[..., None] * col_j
        M = jnp.where(index == i, new_i[..., :, None], M)
        return jnp.where(index == j, new_j[..., :, None], M)

    def sweep(_, state):
        A, V = state
        for i, j in pairs:
            off = A[..., i, j]
            rotate = off != 0
            tau = (A[..., j, j] - A[..., i, i]) / (2.0 * jnp.where(rotate, off, 1.0))
            t = jnp.where(tau >= 0, 1.0, -1.0) / (
                jnp.abs(tau) + jnp.sqrt(1.0 + tau * tau)
            )
            t = jnp.where(rotate, t, 0.0)
            c = 1.0 / jnp.sqrt(1.0 + t * t)
            s = t * c
            A = rotate_columns(A, i, j, c, s)
            A = jnp.swapaxes(
                rotate_columns(jnp.swapaxes(A, -1, -2), i, j, c, s), -1, -2
            )
            V = rotate_columns(V, i, j, c, s)
        return A, V

    V = jnp.broadcast_to(jnp.eye(p, dtype=G.dtype), G.shape)
    A, V = jax.lax.fori_loop(0, sweeps, sweep, (G, V))
    return jnp.diagonal(A, axis1=-2, axis2=-1), V


def pinv(M: jax.Array) -> jax.Array:
    """Moore-Penrose pseudo-inverse of ``M: (..., p, q)`` in ``M``'s dtype.

    A column or a row (``min(p, q) = 1``) in closed form, ``M^T / ||M||^2`` (zero for
    ``M = 0``), which is what ``jnp.linalg.pinv``'s SVD gives it (its cut-off keeps a
    single nonzero singular value); larger matrices go to ``jnp.linalg.pinv``.
    """
    if min(M.shape[-2:]) != 1:
        return jnp.linalg.pinv(M)
    Mt = jnp.swapaxes(M, -1, -2)
    norm2 = jnp.sum(M * M, axis=(-2, -1), keepdims=True)
    nonzero = norm2 > 0
    return jnp.where(nonzero, Mt / jnp.where(nonzero, norm2, 1.0), 0.0)


def routh_hurwitz(M: jax.Array) -> jax.Array:
    """Whether every eigenvalue of ``M: (..., n, n)`` has a negative real part.

    The characteristic polynomial by the Faddeev-LeVerrier recursion, then the Routh
    array: Hurwitz exactly when the first column is positive throughout (a zero,
    a NaN or an inf entry counts as not). Unrolled, no eigenvalues computed.
    """
    n = M.shape[-1]
    # Faddeev-LeVerrier: c_n = 1, N_k = M N_{k-1} + c_{n-k+1} I, c_{n-k} = -tr(M N_k)/k.
    eye = jnp.broadcast_to(jnp.eye(n, dtype=M.dtype), M.shape)
    coefficients = [jnp.ones(M.shape[:-2], M.dtype)]  # of s^n, s^(n-1), ..., s^0
    N = jnp.zeros_like(M)
    for k in range(1, n + 1):
        N = matmul(M, N) + coefficients[-1][..., None, None] * eye
        MN = matmul(M, N)
        coefficients.append(-trace(MN) / k)
    # Routh array rows: [a0, a2, a4, ...], [a1, a3, ...], then the recurrence.
    width = n // 2 + 1
    pad = lambda row: row + [jnp.zeros_like(coefficients[0])] * (width - len(row))  # noqa: E731
    previous, current = pad(coefficients[0::2]), pad(coefficients[1::2])
    stable = coefficients[0] > 0
    for _ in range(n):
        stable = stable & (current[0] > 0)
        nxt = [
            (current[0] * previous[j + 1] - previous[0] * current[j + 1]) / current[0]
            for j in range(width - 1)
        ]
        previous, current = current, pad(nxt)
    return stable

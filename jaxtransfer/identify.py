r"""Least-squares identification of a linear model from episode buffers.

Fits ``x_{i+1} = P [x_i; u_i]`` over the valid rows of a buffer and decomposes ``P``
as the paper's Euler model ``P = [I + dt A, dt B]``:

.. math::  A = (P_x - I) / dt, \quad B = P_u / dt.

The solve is in float64 (``jax.enable_x64`` inside the call): the normal equations
``G = Z^T Z``, ``C = Z^T Y`` of the (masked) regressors ``Z = [x, u]``, summed over
the rows (float32 products are exact in float64), and the eigendecomposition ``G = V
diag(s^2) V^T`` by cyclic Jacobi rotations (:func:`~jaxtransfer._linalg.symmetric_eigen`,
elementwise over a batch of fits, no LAPACK call in a ``vmap``-ped loop). The singular
values ``s`` of ``Z`` below ``RCOND * s_max`` are truncated as an SVD of ``Z`` would
(squaring costs nothing here: at the cut-off ``s^2 / s_max^2 = 1e-12`` is still four
orders above float64's round-off), and the rank, condition number ``s_max / s_min`` and
residual are returned with the fit. The sums (:class:`NormalEquations`) can also be
added step by step in a rollout's carry (:func:`add_rows`,
:func:`~jaxtransfer.rollout.rollout_with_sum`), so that a buffer's rows are never
written: the per-fault fits of a sweep (:func:`~jaxtransfer.experiments.adaptation.adapt`)
are :func:`fit_normal_equations` of those. Fault estimates are ``F_A = A_t A_s^+`` and
``F_B = B_t B_s^+``.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import _checks
from jaxtransfer._linalg import from_entries, matmul, pinv, symmetric_eigen
from jaxtransfer.faults import Fault
from jaxtransfer.systems.base import split

RCOND = 1e-6
"""Relative singular-value cut-off: about ten float32 epsilons, the data's precision."""
GCV = "gcv"
"""The structured fit's data-chosen cut-off (:func:`gcv_keep`), in place of a fixed
relative ``rcond``."""


class FitDiagnostics(NamedTuple):
    """Attributes: ``rank`` of ``[x, u]`` (int), ``condition`` number ``s_max/s_min``
    (inf when rank-deficient), ``residual`` RMS of ``x_next - P [x; u]`` over valid rows."""

    rank: jax.Array
    condition: jax.Array
    residual: jax.Array


JACOBI_SWEEPS = 8
"""Cyclic Jacobi sweeps of the ``(n + m)``-square Gram matrix (double precision after
about 5 for n + m <= 6; larger Gram matrices go to LAPACK's ``eigh``,
:data:`~jaxtransfer._linalg.UNROLLED_EIGEN_MAX`)."""


class NormalEquations(NamedTuple):
    """A least-squares fit's sums over the valid rows, float64, by entries: with ``Z =
    [x, u]`` (``p = n + m`` columns) and ``Y = x_next``, ``gram[a][b] = Z_a^T Z_b``
    (``a <= b``), ``cross[a][k] = Z_a^T Y_k``, ``squares[k] = Y_k^T Y_k`` and the
    ``count`` of rows. Each entry has one shape (e.g. ``()``, or ``(E,)`` partial sums
    per episode, which :func:`fit_normal_equations` adds)."""

    gram: tuple
    cross: tuple
    squares: tuple
    count: jax.Array


def _products(z, y, w) -> NormalEquations:
    """The summands of one row (or elementwise of many), float64; call under x64."""
    Z = [jnp.asarray(c, jnp.float64) * w for c in z]
    Y = [jnp.asarray(c, jnp.float64) * w for c in y]
    p = len(Z)
    return NormalEquations(
        gram=tuple(tuple(Z[a] * Z[b] for b in range(a, p)) for a in range(p)),
        cross=tuple(tuple(Z[a] * Yk for Yk in Y) for a in range(p)),
        squares=tuple(Yk * Yk for Yk in Y),
        count=w,
    )


def no_rows(p: int, n: int, shape=()) -> NormalEquations:
    """The sums of no rows: zeros of ``shape`` for ``p`` regressors and ``n`` targets."""
    with jax.enable_x64(True):
        zeros = jnp.zeros(shape, jnp.float64)
        return _products([zeros] * p, [zeros] * n, zeros)


def add_rows(sums: NormalEquations, z, y, mask) -> NormalEquations:
    """``sums`` with the rows ``z`` (``p`` columns), ``y`` (``n``) where ``mask``
    added elementwise: one step of an episode, each entry of the sums' shape (what
    a rollout keeps in its carry instead of recording the rows)."""
    with jax.enable_x64(True):
        rows = _products(z, y, jnp.asarray(mask, jnp.float64))
        return jax.tree.map(jnp.add, sums, rows)


def normal_equations(z, y, mask) -> NormalEquations:
    """The sums over rows of any shape ``rows`` (``(T,)``, ``(E, T)``): ``z``, ``y``
    ``p`` and ``n`` arrays ``rows``, the columns of ``[x, u]`` and ``x_next``;
    ``mask: rows`` bool. (Recorded rows of a rollout cost a float64 copy in the
    reduction's layout: a buffer that needs no rows sums in the carry instead.)"""
    axes = tuple(range(-jnp.ndim(mask), 0))
    with jax.enable_x64(True):
        rows = _products(z, y, jnp.asarray(mask, jnp.float64))
        return jax.tree.map(lambda a: jnp.sum(a, axes), rows)


def _total(a):
    """The sum over all of an entry's axes."""
    return jnp.sum(a, tuple(range(jnp.ndim(a))))


def _solve(sums: NormalEquations, dt):
    """``(P_T: (p, n), G, C, A, B, rank, condition)``, float64, of the sums (``G``,
    ``C`` as nested lists of entries); call under x64."""
    p, n = len(sums.gram), len(sums.squares)
    G = [[None] * p for _ in range(p)]
    for a in range(p):
        for b in range(a, p):
            G[a][b] = G[b][a] = _total(sums.gram[a][b - a])
    C = [[_total(c) for c in row] for row in sums.cross]
    eigenvalues, V = symmetric_eigen(from_entries(G), JACOBI_SWEEPS)
    s = jnp.sqrt(jnp.maximum(eigenvalues, 0.0))
    s_max, s_min = jnp.max(s, -1), jnp.min(s, -1)
    keep = s > RCOND * s_max[..., None]
    inverse = jnp.where(keep, 1.0 / jnp.where(keep, eigenvalues, 1.0), 0.0)
    # P^T = G^+ C = V diag(1/s^2) V^T C, with the truncated directions dropped.
    VtC = matmul(jnp.swapaxes(V, -1, -2), from_entries(C))
    P_T = matmul(V, inverse[..., :, None] * VtC)  # (n + m, n): Y ~ Z P^T
    P = jnp.swapaxes(P_T, -1, -2)
    A = (P[..., :, :n] - jnp.eye(n)) / dt
    B = P[..., :, n:] / dt
    rank = keep.sum(-1).astype(jnp.int32)
    condition = jnp.where(jnp.all(keep, -1), s_max / s_min, jnp.inf)
    return P_T, G, C, A, B, rank, condition


def fit_normal_equations(sums: NormalEquations, dt, dtype=jnp.float32):
    """``(A, B, FitDiagnostics)``, of ``dtype``, from :class:`NormalEquations` (each
    entry summed over its axes first); no checks, jit/vmap-safe.

    Without the rows, each target's squared residual is ``y^T y - 2 p^T c + p^T G p``
    (``p``, ``c`` its columns of ``P^T`` and ``Z^T Y``), with the float64 round-off
    of ``y^T y`` summed over the steps. Summed in a rollout's carry, the states may
    differ from the recorded ones by an ulp, and a small residual may differ from the
    recorded rows' by a few percent (4 % once, at 1e-4 of the RMS of ``x_next``, on a
    dithered pendulum buffer in one run of the test suite).
    """
    n = len(sums.squares)
    with jax.enable_x64(True):
        P_T, G, C, A, B, rank, condition = _solve(sums, dt)
        G, C = from_entries(G), from_entries(C)
        GP = matmul(G, P_T)
        squares = sum(
            _total(sums.squares[k])
            - 2 * jnp.sum(P_T[:, k] * C[:, k])
            + jnp.sum(P_T[:, k] * GP[:, k])
            for k in range(n)
        )
        count = jnp.maximum(_total(sums.count), 1.0)
        residual = jnp.sqrt(jnp.maximum(squares, 0.0) / (count * n))
        return (
            A.astype(dtype),
            B.astype(dtype),
            FitDiagnostics(rank, condition.astype(dtype), residual.astype(dtype)),
        )


def fit_columns(z, y, mask, dt):
    """``(A, B, FitDiagnostics)`` from regressor columns: no checks, jit/vmap-safe.

    Args:
        z: ``n + m`` arrays ``rows``, the columns of ``[x, u]``; y: ``n`` arrays
            ``rows``, the columns of ``x_next``; mask: ``rows`` bool; dt: the step.
            ``rows``: any shape (:func:`normal_equations`). The residual is summed
            over the rows in a second pass.
    """
    n, p = len(y), len(z)
    dtype = jnp.result_type(*z, *y)
    axes = tuple(range(-jnp.ndim(mask), 0))
    total = lambda a: jnp.sum(a, axes)  # noqa: E731
    with jax.enable_x64(True):
        P_T, _, _, A, B, rank, condition = _solve(normal_equations(z, y, mask), dt)
        w = jnp.asarray(mask, jnp.float64)
        Z = [jnp.asarray(c, jnp.float64) * w for c in z]
        count = jnp.maximum(total(w), 1.0)
        squares = 0.0
        for k in range(n):
            fitted = functools.reduce(jnp.add, [Z[a] * P_T[a, k] for a in range(p)])
            squares = squares + total(
                (jnp.asarray(y[k], jnp.float64) * w - fitted) ** 2
            )
        residual = jnp.sqrt(squares / (count * n))
        return (
            A.astype(dtype),
            B.astype(dtype),
            FitDiagnostics(rank, condition.astype(dtype), residual.astype(dtype)),
        )


def fit_linear_core(x, u, x_next, mask, dt):
    """``(A, B, FitDiagnostics)`` for ``x: (T, n)``, ``u: (T, m)``; no checks, jit/vmap-safe."""
    return fit_columns(split(x) + split(u), split(x_next), mask, dt)


_fit_jit = jax.jit(fit_linear_core)
fit_linear_batched = jax.jit(jax.vmap(fit_linear_core, in_axes=(0, 0, 0, 0, None)))
"""``fit_linear`` over a leading batch axis (e.g. faults), without boundary checks:
``x: (N, T, n)``, ``u: (N, T, m)``, ``x_next: (N, T, n)``, ``mask: (N, T)``, ``dt``.
Rank deficiency shows in ``diagnostics.rank`` instead of raising."""


def fit_linear(x, u, x_next, dt: float, mask=None):
    """Fit ``x_next = x + dt (A x + B u)`` by least squares.

    Args:
        x: ``(T, n)`` states. u: ``(T, m)`` actions applied. x_next: ``(T, n)`` next
            states. dt: the sampling interval. mask: ``(T,)`` bool, rows to use (padded
            or post-termination rows False); all rows by default.

    Returns:
        ``(A: (n, n), B: (n, m), FitDiagnostics)``.

    Raises:
        ValueError: naming the argument, for mismatched shapes, NaN/inf, ``dt <= 0``,
            fewer valid rows than ``n + m``, or regressors ``[x, u]`` of deficient rank
            (e.g. all-zero or constant-proportional actions), which leave ``(A, B)``
            undetermined.

    Examples:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> x, u = rng.normal(size=(50, 1)), rng.normal(size=(50, 1))
        >>> A, B, info = fit_linear(x, u, x + 0.1 * (-2 * x + 3 * u), dt=0.1)
        >>> np.round(np.asarray(A), 4).tolist(), np.round(np.asarray(B), 4).tolist()
        ([[-2.0]], [[3.0]])
    """
    x = _checks.array("x", x, ndim=2)
    u = _checks.array("u", u, ndim=2)
    x_next = _checks.array("x_next", x_next, ndim=2)
    T, n = x.shape
    m = u.shape[1]
    if u.shape[0] != T:
        raise ValueError(f"u must have {T} rows like x, got shape {tuple(u.shape)}")
    if x_next.shape != (T, n):
        raise ValueError(
            f"x_next must have shape {(T, n)} like x, got {tuple(x_next.shape)}"
        )
    if not dt > 0 or not np.isfinite(dt):
        raise ValueError(f"dt must be a positive number, got {dt}")
    mask = np.ones(T, bool) if mask is None else _checks.array("mask", mask, ndim=1)
    if mask.shape != (T,):
        raise ValueError(f"mask must have shape {(T,)}, got {tuple(mask.shape)}")
    if not any(_checks.is_traced(v) for v in (x, u, x_next, mask)):
        valid = np.asarray(mask, bool)
        if valid.sum() < n + m:
            raise ValueError(
                f"mask leaves {int(valid.sum())} valid rows; at least n + m = {n + m} needed"
            )
        Z = np.concatenate([x, u], axis=1)[valid].astype(np.float64)
        s = np.linalg.svd(Z, compute_uv=False)
        rank = int((s > RCOND * s[0]).sum()) if s[0] > 0 else 0
        if rank < n + m:
            zero_u = not np.any(u[valid])
            hint = " (u is all zero)" if zero_u else " (inputs are not exciting)"
            raise ValueError(
                f"identification data is rank-deficient: [x, u] has rank {rank} < "
                f"n + m = {n + m}{hint}; (A, B) is not determined"
            )
    return _fit_jit(x, u, x_next, mask, dt)


def estimate_fault(A_s, B_s, A_t, B_t) -> Fault:
    """``Fault(F_A = A_t A_s^+, F_B = B_t B_s^+)`` from source and target models.

    For ``m < n``, ``F_B`` is the minimum-norm gain with ``F_B B_s = B_t`` (rank m).
    Shapes: ``A_*: (..., n, n)``, ``B_*: (..., n, m)`` -> ``F_A, F_B: (..., n, n)``.
    """
    dtype = jnp.result_type(A_s, B_s, A_t, B_t)
    with jax.enable_x64(True):
        A_s, B_s, A_t, B_t = (jnp.asarray(v, jnp.float64) for v in (A_s, B_s, A_t, B_t))
        # Under vmap over faults the source model is shared: its pseudo-inverses are
        # computed once, and the products are unrolled.
        F_A = matmul(A_t, jnp.linalg.pinv(A_s))
        F_B = matmul(B_t, pinv(B_s))
        return Fault(F_A=F_A.astype(dtype), F_B=F_B.astype(dtype))


def fit_fault_core(
    system,
    params,
    x,
    u,
    x_next,
    valid,
    dt,
    integrator,
    state_bound,
    weights=None,
    rcond: float | str = RCOND,
):
    """The structured fault fit (no checks; jit/vmap-safe): ``(Fault, FitDiagnostics)``.

    Fits only the ``2 n^2`` entries of ``F_A`` and ``F_B`` in ``x_dot = F_A f(x) +
    F_B g(x) u``, with the system's own ``f`` and ``g``, by least squares on the
    finite differences ``(x' - x)/dt`` of episodes ``x, x_next: (E, T, n)``, ``u: (E,
    T, m)``, ``valid: (E, T)``. The unknown is the deviation from the nominal
    (identity) fault, solved in float64 at minimum norm: entries the data cannot see
    (those multiplying a field component that is always zero) stay nominal. Rows that
    jump by more than pi (an angle wrapped) or reach ``state_bound`` are left out;
    ``weights: (E, T)``, if given, counts each transition that many times (a
    bootstrap resample). Singular values of the regressors below ``rcond`` times the
    largest are cut: under sensor noise a closed-loop buffer near the origin leaves
    directions that mostly the noise excites, and a larger cut than the default's
    float32 precision keeps them nominal (``benchmarks/structured_fit_noise.py``).
    ``rcond=GCV`` chooses the cut from the data instead (:func:`gcv_keep`).
    """
    n = x.shape[-1]
    dtype = x.dtype

    def per_episode(x_e, u_e, x_next_e):
        f = jax.vmap(lambda z: system.drift(params, z))
        g = jax.vmap(lambda z, a: system.input_field(params, z) @ a)
        if integrator == "lagged_trapezoid":
            f_x, gu = f(x_e), g(x_e, u_e)
            shift = lambda a: jnp.concatenate([jnp.zeros_like(a[:1]), a[:-1]])  # noqa: E731
            return 0.5 * (f_x + shift(f_x)), 0.5 * (gu + shift(gu))
        mid = 0.5 * (x_e + x_next_e)
        return f(mid), g(mid, u_e)

    f_reg, gu_reg = jax.vmap(per_episode)(x, u, x_next)
    rows = lambda a: a.reshape(-1, a.shape[-1])  # noqa: E731
    f_reg, gu_reg = rows(f_reg), rows(gu_reg)
    y = rows((x_next - x) / dt)
    smooth = jnp.all(jnp.abs(x_next - x) < jnp.pi, -1) & jnp.all(
        jnp.abs(x_next) < state_bound, -1
    )
    with jax.enable_x64(True):
        w = jnp.asarray(rows((valid & smooth)[..., None]), jnp.float64)
        if weights is not None:
            w = w * jnp.sqrt(jnp.asarray(rows(weights[..., None]), jnp.float64))
        Phi = jnp.concatenate([f_reg, gu_reg], -1).astype(jnp.float64) * w
        nominal = (f_reg + gu_reg).astype(jnp.float64)
        Y = (y.astype(jnp.float64) - nominal) * w  # the deviation's target
        # The SVD Phi = U diag(s) V^T from the Gram matrix's eigenvectors: (2n, 2n)
        # eigenproblems are 3-10x cheaper than the SVD of the (E T, 2n) regressors,
        # and in float64 they resolve s down to 1e-8 s[0], below the float32 data's
        # own precision (the cut is at RCOND = 1e-6).
        eigenvalues, V = jnp.linalg.eigh(Phi.T @ Phi)
        s = jnp.sqrt(jnp.maximum(eigenvalues[::-1], 0.0))
        V = V[:, ::-1]
        positive = s > 0
        s_inv = jnp.where(positive, 1.0 / jnp.where(positive, s, 1.0), 0.0)
        projections = s_inv[:, None] * (V.T @ (Phi.T @ Y))  # U^T Y
        if rcond == GCV:
            keep = gcv_keep(s, projections, jnp.sum(Y**2), jnp.sum(w**2))
        else:
            keep = s > rcond * s[0]
        delta = V @ (jnp.where(keep, s_inv, 0.0)[:, None] * projections)  # (2n, n)
        eye = jnp.eye(n, dtype=jnp.float64)
        fault = Fault(
            F_A=(eye + delta[:n].T).astype(dtype), F_B=(eye + delta[n:].T).astype(dtype)
        )
        count = jnp.maximum(w.sum(), 1.0)
        residual = jnp.sqrt(jnp.sum((Y - Phi @ delta) ** 2) / (count * n))
        diagnostics = FitDiagnostics(
            rank=keep.sum().astype(jnp.int32),
            condition=jnp.where(keep[-1], s[0] / s[-1], jnp.inf).astype(dtype),
            residual=residual.astype(dtype),
        )
    return fault, diagnostics


def gcv_keep(
    s: jax.Array, projections: jax.Array, total: jax.Array, count: jax.Array
) -> jax.Array:
    r"""Which singular directions a truncated least-squares fit keeps, chosen by
    generalised cross-validation (Golub, Heath and Wahba 1979; Hansen 1987 for the
    truncated SVD).

    Keeping the ``k`` largest of the regressors' singular values ``s`` leaves the
    residual sum of squares :math:`r_k = \|Y\|^2 - \sum_{i<k} \|u_i^T Y\|^2`, and
    the fit has ``k`` degrees of freedom per target column, so the kept count
    minimises :math:`r_k / (N - k)^2` over ``k = 0 .. rank`` (the rank at
    :data:`RCOND`; ``k = 0`` is the nominal model). A direction is kept where the
    residual it removes outweighs the degree of freedom it costs: noise-free data
    keep (nearly) every determined direction, noisy data drop those that mostly the
    noise excites. In float64, inside the fit.

    Args:
        s: ``(p,)`` singular values, descending.
        projections: ``(p, c)`` the targets on the left singular vectors, ``U^T Y``.
        total: ``||Y||^2``. count: ``N``, the (weighted) number of rows.

    Returns:
        ``(p,)`` bool, the first ``k`` True.
    """
    p = s.shape[0]
    determined = s > RCOND * s[0]
    explained = jnp.cumsum(jnp.where(determined, jnp.sum(projections**2, -1), 0.0))
    kept = jnp.arange(p + 1)
    residual = jnp.concatenate([jnp.zeros(1, explained.dtype), explained])
    residual = jnp.maximum(total - residual, 0.0)
    dof = count - kept.astype(residual.dtype)
    score = jnp.where(
        (dof > 0) & (kept <= determined.sum()), residual / dof**2, jnp.inf
    )
    # The first minimiser, without argmin (whose reduction jax types at float32
    # here, inside enable_x64 under a trace).
    best = jnp.sum(jnp.cumsum(score == jnp.min(score)) == 0)
    return jnp.arange(p) < best


def structural_rank(system, params, rcond: float = RCOND) -> int:
    """The largest rank the regressors ``[f(x), g(x) u]`` of :func:`fit_fault_core`
    can reach: their rank on ``8 n`` generic states and inputs (uniform in ``[-1,
    1]``, seed 0), in float64 on the host (eagerly, also inside a trace). Columns
    that are always zero (a field component that vanishes everywhere) or always a
    combination of others (the spacecraft's spin, a sum of its thrust states) keep it
    below ``2 n``; a buffer whose fit has a lower rank leaves some of the fault's
    directions at their nominal values, undetermined by the data."""
    n, m = system.state_dim, system.action_dim
    rng = np.random.default_rng(0)
    with jax.ensure_compile_time_eval():
        x = jnp.asarray(rng.uniform(-1, 1, (8 * n, n)), jnp.float32)
        u = jnp.asarray(rng.uniform(-1, 1, (8 * n, m)), jnp.float32)
        f = jax.vmap(system.drift, (None, 0))(params, x)
        g = jax.vmap(system.input_field, (None, 0))(params, x)
        rows = np.concatenate(
            [np.asarray(f), np.asarray(jnp.einsum("bnm,bm->bn", g, u))], 1
        )
    s = np.linalg.svd(rows.astype(np.float64), compute_uv=False)
    return int(np.sum(s > rcond * s[0]))

"""Linear-quadratic regulators, continuous (CARE) and discrete (DARE), in pure JAX.

Both minimise ``J = sum/integral of x^T Q x + u^T R u`` and return python-control's
``(K, S, E)``: the gain of ``u = -K x``, the Riccati solution and the closed-loop
eigenvalues. The Riccati solves run in float64 (``jax.enable_x64`` inside the call),
because ``R = 1e-5`` makes them ill-conditioned in float32; results come back in the
inputs' dtype. Leading batch axes broadcast (``A: (..., n, n)``), and the functions
``jit`` and ``vmap``.
"""

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import _checks
from jaxtransfer._linalg import broadcast_batch, matvec

SIGN_ITERATIONS = 60
"""Newton iterations of the matrix sign function (determinant-scaled; ~15 suffice)."""
DOUBLING_ITERATIONS = 60
"""Structured doubling steps (error ~ rho^(2^k); 60 covers rho up to 1 - 1e-15)."""


def _sym(X):
    return 0.5 * (X + jnp.swapaxes(X, -1, -2))


def _care_solution(A, B, Q, R):
    """Stabilising CARE solution by the matrix sign function of the Hamiltonian."""
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=A.dtype)
    G = B @ jnp.linalg.solve(R, B.T)
    H = jnp.block([[A, -G], [-Q, -A.T]])

    def sign_step(Z, _):
        _, logdet = jnp.linalg.slogdet(Z)
        scale = jnp.exp(-logdet / (2 * n))
        return 0.5 * (scale * Z + jnp.linalg.inv(Z) / scale), None

    W, _ = jax.lax.scan(sign_step, H, length=SIGN_ITERATIONS)
    # The stable subspace [I; X] satisfies (W + I) [I; X] = 0.
    lhs = jnp.concatenate([W[:n, n:], W[n:, n:] + eye])
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]])
    X = jnp.linalg.lstsq(lhs, rhs)[0]
    return _sym(X)


def _dare_solution(A, B, Q, R):
    """Stabilising DARE solution by the structured doubling algorithm (SDA)."""
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    G = B @ jnp.linalg.solve(R, B.T)

    def doubling_step(carry, _):
        Ak, Gk, Hk = carry
        W = eye + Gk @ Hk
        WA = jnp.linalg.solve(W, Ak)
        WG = jnp.linalg.solve(W, Gk)
        return (Ak @ WA, _sym(Gk + Ak @ WG @ Ak.T), _sym(Hk + Ak.T @ Hk @ WA)), None

    (_, _, X), _ = jax.lax.scan(doubling_step, (A, G, Q), length=DOUBLING_ITERATIONS)
    return X


def _lqr_core(A, B, Q, R):
    X = _care_solution(A, B, Q, R)
    K = jnp.linalg.solve(R, B.T @ X)
    return K, X, jnp.linalg.eigvals(A - B @ K)


def _dlqr_core(A, B, Q, R):
    X = _dare_solution(A, B, Q, R)
    K = jnp.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    return K, X, jnp.linalg.eigvals(A - B @ K)


_SIGNATURE = "(n,n),(n,m),(n,n),(m,m)->(m,n),(n,n),(n)"
_lqr_batched = jax.jit(jnp.vectorize(_lqr_core, signature=_SIGNATURE))
_dlqr_batched = jax.jit(jnp.vectorize(_dlqr_core, signature=_SIGNATURE))


def _stabilizable(A: np.ndarray, B: np.ndarray, discrete: bool) -> bool:
    """PBH test: rank [A - lambda I, B] = n for every unstable eigenvalue lambda."""
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        unstable = abs(lam) >= 1 - 1e-12 if discrete else lam.real >= -1e-12
        if unstable:
            pencil = np.hstack([A - lam * np.eye(n), B])
            if (
                np.linalg.matrix_rank(pencil, tol=1e-9 * max(1.0, np.abs(pencil).max()))
                < n
            ):
                return False
    return True


def _validated(A, B, Q, R, discrete: bool):
    A = _checks.array("A", A, min_ndim=2)
    B = _checks.array("B", B, min_ndim=2)
    n, m = A.shape[-1], B.shape[-1]
    _checks.trailing_shape("A", A, (n, n))
    _checks.trailing_shape("B", B, (n, m))
    Q = _checks.weight("Q", Q, n)
    R = _checks.weight("R", R, m)
    concrete = [not _checks.is_traced(v) for v in (A, B, Q, R)]
    if concrete[2] and Q.ndim == 2:
        if not np.allclose(Q, Q.T, atol=1e-8 * max(1.0, np.abs(Q).max())):
            raise ValueError("Q must be symmetric")
        if np.linalg.eigvalsh(Q.astype(np.float64)).min() < -1e-10 * max(
            1.0, np.abs(Q).max()
        ):
            raise ValueError("Q must be positive semi-definite")
    if (
        concrete[3]
        and R.ndim == 2
        and (
            not np.allclose(R, R.T)
            or np.linalg.eigvalsh(R.astype(np.float64)).min() <= 0
        )
    ):
        raise ValueError("R must be symmetric positive definite")
    both_concrete_2d = concrete[0] and concrete[1] and A.ndim == 2 and B.ndim == 2
    if both_concrete_2d and not _stabilizable(
        A.astype(np.float64), B.astype(np.float64), discrete
    ):
        kind = "|lambda| >= 1" if discrete else "Re(lambda) >= 0"
        raise ValueError(
            f"(A, B) is not stabilisable: a mode with {kind} is uncontrollable"
        )
    return A, B, Q, R


def _solve(core, A, B, Q, R, discrete):
    A, B, Q, R = _validated(A, B, Q, R, discrete)
    dtype = jnp.result_type(A, B)
    complex_dtype = jnp.complex128 if dtype == jnp.float64 else jnp.complex64
    with jax.enable_x64(True):
        K, X, E = core(
            *broadcast_batch(*(jnp.asarray(v, jnp.float64) for v in (A, B, Q, R)))
        )
        return K.astype(dtype), X.astype(dtype), E.astype(complex_dtype)


def lqr(A, B, Q, R) -> tuple[jax.Array, jax.Array, jax.Array]:
    r"""Continuous-time LQR: ``u = -K x`` minimising ``\int x^T Q x + u^T R u dt``.

    .. math::  A^T S + S A - S B R^{-1} B^T S + Q = 0, \quad K = R^{-1} B^T S

    Solved by the scaled Newton iteration of the matrix sign function of the
    Hamiltonian ``[[A, -B R^-1 B^T], [-Q, -A^T]]`` in float64.

    Args:
        A: ``(..., n, n)``. B: ``(..., n, m)``. Q: ``(n, n)`` or a scalar (``Q I``).
        R: ``(m, m)`` or a scalar.

    Returns:
        ``K: (..., m, n)``, ``S: (..., n, n)``, ``E: (..., n)`` eigenvalues of ``A - B K``.

    Raises:
        ValueError: for wrong shapes, NaN/inf, a non-PSD ``Q``, a non-PD ``R`` or an
            unstabilisable ``(A, B)`` (checked on concrete inputs).

    Examples:
        >>> K, S, E = lqr([[0.0]], [[1.0]], 1.0, 1.0)  # S = 1, K = 1
        >>> round(float(K[0, 0]), 6)
        1.0
    """
    return _solve(_lqr_batched, A, B, Q, R, discrete=False)


def dlqr(A, B, Q, R) -> tuple[jax.Array, jax.Array, jax.Array]:
    r"""Discrete-time LQR: ``u_k = -K x_k`` minimising ``sum x^T Q x + u^T R u``.

    .. math::  S = A^T S A - A^T S B (R + B^T S B)^{-1} B^T S A + Q,
               \quad K = (R + B^T S B)^{-1} B^T S A

    Solved by the structured doubling algorithm in float64.

    Args:
        A: ``(..., n, n)``. B: ``(..., n, m)``. Q: ``(n, n)`` or a scalar. R: ``(m, m)``
            or a scalar.

    Returns:
        ``K: (..., m, n)``, ``S: (..., n, n)``, ``E: (..., n)`` eigenvalues of ``A - B K``.

    Raises:
        ValueError: as :func:`lqr`.

    Examples:
        >>> K, S, E = dlqr([[0.0]], [[1.0]], 1.0, 1.0)  # A = 0: S = Q, K = 0
        >>> float(S[0, 0]), float(K[0, 0])
        (1.0, 0.0)
    """
    return _solve(_dlqr_batched, A, B, Q, R, discrete=True)


def linear_feedback(K: jax.Array, x: jax.Array) -> jax.Array:
    """The LQR policy ``u = -K x`` for ``K: (m, n)``, ``x: (n,)``; a ``Policy``."""
    return -matvec(K, x)

r"""The policy transform: make the target system see the source's state change.

With source model ``(A_s, B_s)`` and target model ``(A_t, B_t)``, matching
``A_t x + B_t u_t = A_s x + B_s u_s`` in the least-squares sense gives

.. math::  u_t = S x + M u_s, \quad S = B_t^+ (A_s - A_t), \quad M = B_t^+ B_s,

which, for ``A_t = F_A A_s`` and ``B_t = F_B B_s``, is the paper's
``u_t = (F_B B_s)^+ ((I - F_A) A_s x + B_s u_s)``. The pseudo-inverses are computed in
float64 (``jax.enable_x64`` inside the call). What the target cannot match is
:func:`mismatch`, ``||(I - B_t B_t^+)((A_s - A_t) x + B_s u_s)||``: zero whenever
``B_t`` has full row rank in the directions the source moves.
"""

import jax
import jax.numpy as jnp
from flax import struct

from jaxtransfer import _checks, _linalg
from jaxtransfer._linalg import broadcast_batch, matmul, matvec, matvec_columns
from jaxtransfer.rollout import AnyPolicy, map_action


@struct.dataclass
class Transform:
    """``u_t = S x + M u_s``. Attributes: ``S: (m, n)``, ``M: (m, m)``."""

    S: jax.Array
    M: jax.Array


def pinv(M: jax.Array) -> jax.Array:
    """Moore-Penrose pseudo-inverse of ``M: (..., p, q)``, computed in float64 (a column
    or row in closed form, :func:`jaxtransfer._linalg.pinv`)."""
    with jax.enable_x64(True):
        return _linalg.pinv(jnp.asarray(M, jnp.float64)).astype(jnp.result_type(M))


def _transform_core(A_s, B_s, A_t, B_t):
    """``(S, M)`` in float64; call under ``jax.enable_x64``. For one input (``m = 1``)
    ``B_t^+ = B_t^T / ||B_t||^2`` in closed form and the products are unrolled, so a
    batch of faults needs no LAPACK call."""
    B_t_pinv = _linalg.pinv(B_t)
    return matmul(B_t_pinv, A_s - A_t), matmul(B_t_pinv, B_s)


_transform_batched = jax.jit(
    jnp.vectorize(_transform_core, signature="(n,n),(n,m),(n,n),(n,m)->(m,n),(m,m)")
)


def transform_matrices(A_s, B_s, A_t, B_t) -> Transform:
    """``Transform(S, M)`` with ``S = B_t^+ (A_s - A_t)`` and ``M = B_t^+ B_s``.

    Args:
        A_s, A_t: ``(..., n, n)`` source and target state matrices.
        B_s, B_t: ``(..., n, m)`` source and target input matrices.

    Returns:
        ``Transform`` with ``S: (..., m, n)``, ``M: (..., m, m)``, in the inputs' dtype.

    Examples:
        >>> t = transform_matrices([[-0.1]], [[1.0]], [[-0.05]], [[-0.5]])
        >>> round(float(t.S[0, 0]), 4), round(float(t.M[0, 0]), 4)
        (0.1, -2.0)
    """
    A_s = _checks.array("A_s", A_s, min_ndim=2)
    B_s = _checks.array("B_s", B_s, min_ndim=2)
    A_t = _checks.array("A_t", A_t, min_ndim=2)
    B_t = _checks.array("B_t", B_t, min_ndim=2)
    n, m = A_s.shape[-1], B_s.shape[-1]
    _checks.trailing_shape("A_s", A_s, (n, n))
    _checks.trailing_shape("A_t", A_t, (n, n))
    _checks.trailing_shape("B_s", B_s, (n, m))
    _checks.trailing_shape("B_t", B_t, (n, m))
    dtype = jnp.result_type(A_s, B_s, A_t, B_t)
    with jax.enable_x64(True):
        matrices = (jnp.asarray(v, jnp.float64) for v in (A_s, B_s, A_t, B_t))
        S, M = _transform_batched(*broadcast_batch(*matrices))
        return Transform(S=S.astype(dtype), M=M.astype(dtype))


def transform_from_fault(A_s, B_s, F_A, F_B) -> Transform:
    """:func:`transform_matrices` with ``A_t = F_A A_s`` and ``B_t = F_B B_s``.

    Args:
        A_s: ``(..., n, n)``. B_s: ``(..., n, m)``. F_A, F_B: ``(..., n, n)``.
    """
    F_A = _checks.array("F_A", F_A, min_ndim=2)
    F_B = _checks.array("F_B", F_B, min_ndim=2)
    A_s = _checks.array("A_s", A_s, min_ndim=2)
    B_s = _checks.array("B_s", B_s, min_ndim=2)
    n = A_s.shape[-1]
    _checks.trailing_shape("F_A", F_A, (n, n))
    _checks.trailing_shape("F_B", F_B, (n, n))
    F_A, A_s = broadcast_batch(jnp.asarray(F_A), jnp.asarray(A_s))
    F_B, B_s = broadcast_batch(jnp.asarray(F_B), jnp.asarray(B_s))
    return transform_matrices(A_s, B_s, matmul(F_A, A_s), matmul(F_B, B_s))


def apply(transform: Transform, x: jax.Array, u_s: jax.Array) -> jax.Array:
    """``u_t = S x + M u_s`` for ``x: (n,)``, ``u_s: (m,)`` -> ``(m,)``."""
    return matvec_columns(transform.S, x) + matvec_columns(transform.M, u_s)


def make_transformed_policy(source_policy: AnyPolicy) -> AnyPolicy:
    """Wrap a source policy into ``u_t = S x + M u_s`` with params ``(source_params,
    Transform)``.

    A plain ``source_policy(params, x) -> u_s`` gives a plain policy; a
    :class:`~jaxtransfer.rollout.StatefulPolicy` (MPC) gives one with the same carry
    and period, the transform applied to each step's state ``x``. A batch of
    transforms (one per fault) is one ``vmap`` of the same function.
    """
    return map_action(source_policy, apply)


def mismatch_operator(A_s, B_s, A_t, B_t) -> jax.Array:
    """``(I - B_t B_t^+) [A_s - A_t, B_s]``: ``(..., n, n + m)``.

    Maps ``[x; u_s]`` to the part of the source's state change that no target action
    can produce; zero when ``range([A_s - A_t, B_s])`` lies in ``range(B_t)``.
    """
    n = A_s.shape[-1]
    wanted = jnp.concatenate([A_s - A_t, B_s], axis=-1)
    range_projector = matmul(B_t, pinv(B_t))
    eye = jnp.broadcast_to(jnp.eye(n, dtype=wanted.dtype), range_projector.shape)
    projector = eye - range_projector
    return matmul(projector, wanted)


def mismatch(A_s, B_s, A_t, B_t, x: jax.Array, u_s: jax.Array) -> jax.Array:
    """``||(I - B_t B_t^+)((A_s - A_t) x + B_s u_s)||``: the state change the target
    cannot reproduce with ``u_t = S x + M u_s``. Scalar for ``x: (n,)``, ``u_s: (m,)``."""
    operator = mismatch_operator(A_s, B_s, A_t, B_t)
    return jnp.linalg.norm(matvec(operator, jnp.concatenate([x, u_s], axis=-1)))

"""Small-matrix products written as broadcast multiply-and-sum.

On CPU, ``vmap``-ped ``jnp.matmul`` of tiny (n <= 4) operands lowers to batched dot
kernels that run 25-75x slower than the same product spelled out as an elementwise
multiply and a sum (jax-ml/jax#33004). Every hot-path product in jaxtransfer goes
through these two helpers.
"""

import jax
import jax.numpy as jnp


def matvec(M: jax.Array, v: jax.Array) -> jax.Array:
    """``M @ v`` for ``M: (..., p, q)``, ``v: (..., q)`` -> ``(..., p)``."""
    return jnp.sum(M * v[..., None, :], axis=-1)


def matmul(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for ``A: (..., p, q)``, ``B: (..., q, r)`` -> ``(..., p, r)``."""
    return jnp.sum(A[..., :, :, None] * B[..., None, :, :], axis=-2)


def broadcast_batch(*arrays: jax.Array) -> list[jax.Array]:
    """Broadcast the leading (batch) axes of matrices ``(..., p, q)`` to a common shape.

    Explicit, so that batched solvers work under ``jax_numpy_rank_promotion="raise"``.
    """
    batch = jnp.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    return [jnp.broadcast_to(a, batch + a.shape[-2:]) for a in arrays]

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


def matmul(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for ``A: (..., p, q)``, ``B: (..., q, r)`` -> ``(..., p, r)``."""
    terms = [A[..., :, k, None] * B[..., None, k, :] for k in range(A.shape[-1])]
    return functools.reduce(jnp.add, terms)


def broadcast_batch(*arrays: jax.Array) -> list[jax.Array]:
    """Broadcast the leading (batch) axes of matrices ``(..., p, q)`` to a common shape.

    Explicit, so that batched solvers work under ``jax_numpy_rank_promotion="raise"``.
    """
    batch = jnp.broadcast_shapes(*(a.shape[:-2] for a in arrays))
    return [jnp.broadcast_to(a, batch + a.shape[-2:]) for a in arrays]

"""Minibatch shuffling: ``jax.random.permutation``, bit for bit, from faster sorts.

PPO draws a fresh permutation of its rollout every epoch; on CPU, XLA's stable
key-value sort that ``jax.random.permutation`` uses dominates that cost.
"""

import jax
import jax.numpy as jnp
import numpy as np


def stable_argsort_u32(keys: jax.Array) -> jax.Array:
    """``jnp.argsort(keys, stable=True)`` of ``keys: (..., T)`` uint32, as int32.

    XLA's CPU sort of one uint32 operand is several times faster than its stable
    key-value sort, so the ``(key, index)`` order is built from two single-operand
    sorts of packed words, least significant digit first: with ``b = ceil(log2 T)``,
    sort ``(key_low_b << b) | index`` (the order by ``(key_low, index)``, rank ``r``),
    then ``(key_high << b) | r``: the order by ``(key_high, key_low, index)``, which
    is the stable order of ``key``. Exact for ties; ``T > 65536`` falls back to
    ``jnp.argsort``.
    """
    size = keys.shape[-1]
    bits = max(1, (size - 1).bit_length())
    if 2 * bits > 32:
        return jnp.argsort(keys, axis=-1, stable=True).astype(jnp.int32)
    shift, low = jnp.uint32(bits), jnp.uint32((1 << bits) - 1)
    index = jax.lax.broadcasted_iota(jnp.uint32, keys.shape, keys.ndim - 1)
    sort = lambda words: jax.lax.sort(words, is_stable=False) & low  # unique words
    by_low = sort(((keys & low) << shift) | index).astype(jnp.int32)
    high = jnp.take_along_axis(keys, by_low, axis=-1) >> shift
    by_high = sort((high << shift) | index).astype(jnp.int32)
    return jnp.take_along_axis(by_low, by_high, axis=-1)


def permutation(key: jax.Array, size: int) -> jax.Array:
    """``jax.random.permutation(key, size)``, bit for bit, about 1.5-2x faster on CPU.

    The same algorithm as jax's (``ceil(3 ln(size) / ln(2^32 - 1))`` rounds, each a
    stable sort of ``arange`` by fresh 32-bit random keys drawn with the same key
    splits), with each stable sort done by :func:`stable_argsort_u32`.
    """
    rounds = int(np.ceil(3 * np.log(max(1, size)) / np.log(np.iinfo(np.uint32).max)))
    order = jnp.arange(size, dtype=jnp.int32)
    for _ in range(rounds):
        key, subkey = jax.random.split(key)
        order = order[stable_argsort_u32(jax.random.bits(subkey, (size,), jnp.uint32))]
    return order

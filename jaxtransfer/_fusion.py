"""Steering XLA:CPU's fusion: a value computed once instead of in every consumer.

XLA:CPU makes one loop per value a program keeps (each carried state component, the
return, the bound check) and, for cheap producers, repeats in each loop the part of
the computation it reads. It does not repeat a producer that ends in an expensive
operation, such as a floating-point division or a reduce: that one is computed once
into a buffer, and its consumers read it. ``lax.optimization_barrier`` is no help
here: it is removed before fusion on CPU.
"""

import jax
import numpy as np


def computed_once(value: jax.Array, like: jax.Array) -> jax.Array:
    """``value / (1 + 0 like)``: ``value`` itself wherever ``like`` is finite, ending in
    a division, so that XLA:CPU computes it once (module docstring).

    ``like`` must be computed where ``value`` is: ``0 like`` is not folded away (``0
    inf`` is ``NaN``), but ``value / 1`` is, and with a fault entry as ``like``, the
    same on every step of a rollout's loop, the rollouts ran no faster (XLA then
    treats the division as cheap, or hoists and rewrites it). ``NaN`` where ``like`` is
    not finite. Shapes broadcast.
    """
    return value / (1.0 + 0.0 * like)


def kept_sum(terms: jax.Array, axes: tuple[int, ...]) -> jax.Array:
    """``terms`` summed over ``axes`` as one reduce, which XLA:CPU computes once into
    a buffer: a sum of products by unrolled adds is fused into every consumer instead,
    and recomputed there for each entry the consumer reads (a Riccati stage reads
    each entry of ``Q`` from every entry of ``V``). The reduction adds as ``a - (-b)``,
    exactly ``a + b``, which keeps it off YNNPACK's reduce, slower on these short
    axes."""
    zero = np.zeros((), terms.dtype)
    return jax.lax.reduce(terms, zero, lambda a, b: a - (-b), axes)

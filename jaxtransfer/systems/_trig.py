r"""``sin`` and ``cos`` of float32 angles that vectorise, bit-identical to ``jnp.sin``/``jnp.cos``.

XLA:CPU lowers ``jnp.sin`` and ``jnp.cos`` of float32 to scalar calls of the C
library's ``sinf``/``cosf`` (glibc's, checked bit for bit on this machine), which do
not vectorise: in a pendulum or cart-pole rollout they were most of the step. This
module evaluates the same algorithm as array operations, so XLA fuses and vectorises
it into the step's loop: the double-precision scheme of ARM's optimized-routines
``sinf``/``cosf`` (Szabolcs Nagy, 2018; the one glibc ships since 2.28, worst case
0.56 ulp), re-implemented here from its description, with its published constants:

- ``|x| < pi/4`` (by the top 12 bits of the float): the polynomials directly; below
  ``2^-12``, ``sin x = x`` and ``cos x = 1``;
- ``|x| < 120``: ``n = round(x 2/pi)``, ``r = x - n pi/2`` in double precision;
- otherwise: the quadrant and ``r`` from a 32x96-bit fixed-point product with a table
  of ``4/pi`` (computed here from Machin's formula);

then ``sin r`` and ``cos r`` by short double-precision polynomials, with the
quadrant's swap and sign, and a rounding to float32. Double-precision operations may
be contracted into FMAs differently from the C library's build, which changes the
float32 result only when the double value lies within one double ulp of a rounding
boundary (about 1 in 10^9 evaluations); the tests compare against ``jnp.sin`` on
millions of values. Float64 (and other) inputs use ``jnp.sin``/``jnp.cos``.
Derivatives are those of ``jnp.sin``/``jnp.cos`` (``custom_jvp``), evaluated with
these functions. The ~270 operations are traced once per shape (an inner ``jit``):
the cart-pole calls ``sin``/``cos`` about 200 times in one LQR sweep chunk, and
tracing them each time was two thirds of its lowering (``docs/benchmarks.md``); XLA
inlines the calls, so the compiled program is the same.
"""

import fractions
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer._fusion import computed_once


def _two_over_pi_bits(bits: int) -> int:
    """``floor(2/pi 2^bits)``, from Machin's formula in exact rational arithmetic."""

    def arctan_inverse(k: int, terms: int) -> fractions.Fraction:
        return sum(
            fractions.Fraction((-1) ** i, (2 * i + 1) * k ** (2 * i + 1))
            for i in range(terms)
        )

    terms = bits // 2 + 10  # 1/5^(2i+1) shrinks by > 2^4.6 a term
    pi = 16 * arctan_inverse(5, terms) - 4 * arctan_inverse(239, terms)
    return int(fractions.Fraction(2) / pi * 2**bits)


# Bits 8 (i + 1) - 32 .. 8 (i + 1) of 2/pi after the binary point, as 32-bit words
# (the first ones zero-padded on the left): the 192-bit table of the large reduction
# (4/pi with the binary point one place to the left).
_TWO_OVER_PI = _two_over_pi_bits(8 * 24 + 8)
_TABLE = np.array(
    [(_TWO_OVER_PI >> (8 * 24 + 8 - 8 * (i + 1))) & 0xFFFFFFFF for i in range(24)],
    np.uint64,
)
# The constants of the algorithm (double precision).
_HALF_PI_INV_SCALED = float.fromhex("0x1.45F306DC9C883p+23")  # 2/pi 2^24
_HALF_PI = float.fromhex("0x1.921FB54442D18p0")
_PI63 = float.fromhex("0x1.921FB54442D18p-62")  # 2 pi 2^-64
_COS = tuple(
    float.fromhex(c)
    for c in (
        "0x1p0",
        "-0x1.ffffffd0c621cp-2",
        "0x1.55553e1068f19p-5",
        "-0x1.6c087e89a359dp-10",
        "0x1.99343027bf8c3p-16",
    )
)
_SIN = tuple(
    float.fromhex(c)
    for c in ("-0x1.555545995a603p-3", "0x1.1107605230bc4p-7", "-0x1.994eb3774cf24p-13")
)


def _top12(value: float) -> int:
    """The top 12 bits of a float32 with the sign cleared (the branch tests)."""
    return (int(np.float32(value).view(np.uint32)) >> 20) & 0x7FF


_SMALL, _TINY, _MEDIUM = _top12(np.pi / 4), _top12(2.0**-12), _top12(120.0)


def _polynomial(x, x2, cosine, negate_cosine):
    """``sin`` (odd quadrant: ``cos``) of the reduced ``x`` (double), ``x2 = x^2``."""
    c0, c1, c2, c3, c4 = _COS
    s1, s2, s3 = _SIN
    # sine: x + x^3 s1 + x^7 (s2 + x^2 s3)
    x3 = x * x2
    sine = (x + x3 * s1) + (x3 * x2) * (s2 + x2 * s3)
    # cosine: c0 + x^2 c1 + x^4 c2 + x^6 (c3 + x^2 c4), negated coefficients for the
    # third and fourth quadrants
    sign = jnp.where(negate_cosine, -1.0, 1.0)
    x4 = x2 * x2
    cos = ((sign * c0 + x2 * (sign * c1)) + x4 * (sign * c2)) + (x4 * x2) * (
        sign * c3 + x2 * (sign * c4)
    )
    return jnp.where(cosine, cos, sine)


def _lookup(index, offset: int):
    """``_TABLE[index + offset]`` for ``index`` in ``[0, 16)``, by a tree of selects
    (XLA:CPU's gather would split the step's loop into several)."""
    level = [np.uint64(v) for v in _TABLE[offset : offset + 16]]
    for bit in range(4):
        chosen = ((index >> bit) & 1) == 1
        level = [jnp.where(chosen, hi, lo) for lo, hi in zip(level[::2], level[1::2])]
    return level[0]


def _reduce_large(bits):
    """``(r, n)``: ``|y| = (n + r / (pi/2)) pi/2`` for ``|y| >= 120`` (uint32 bits)."""
    u64 = jnp.uint64
    index = (bits >> 26) & 15
    shift = ((bits >> 23) & 7).astype(u64)
    mantissa = (((bits & 0xFFFFFF) | 0x800000).astype(u64) << shift) & 0xFFFFFFFF
    low = (mantissa * _lookup(index, 0)) & 0xFFFFFFFF  # a 32-bit product
    middle = mantissa * _lookup(index, 4)
    high = mantissa * _lookup(index, 8)
    fixed = ((high >> 32) | (low << 32)) + middle  # 2.62 fixed point, mod 4
    n = (fixed + (u64(1) << 61)) >> 62
    fixed = fixed - (n << 62)
    r = jax.lax.bitcast_convert_type(fixed, jnp.int64).astype(jnp.float64) * _PI63
    return r, n.astype(jnp.int32)


@functools.partial(jax.jit, static_argnums=1)
def _sincos_core(y, want_cos: bool):
    """``sin y`` (or ``cos y``) of float32 ``y``, as the C library's ``sinf``/``cosf``."""
    with jax.enable_x64(True):
        bits = jax.lax.bitcast_convert_type(y, jnp.uint32)
        top = (bits >> 20) & 0x7FF
        sign_bit = (bits >> 31).astype(jnp.int32)
        x = y.astype(jnp.float64)
        # |y| < 120: one multiply-subtract with the quadrant rounded to nearest.
        scaled = x * _HALF_PI_INV_SCALED
        n_fast = (scaled.astype(jnp.int32) + 0x800000) >> 24
        r_fast = x - n_fast.astype(jnp.float64) * _HALF_PI
        r_large, n_large = _reduce_large(bits)
        medium = top < _MEDIUM
        small = top < _SMALL
        r = jnp.where(medium, r_fast, r_large)
        n = jnp.where(medium, n_fast, n_large)
        quadrant = jnp.where(medium, n, n + sign_bit)  # the large case drops the sign
        r = jnp.where(small, x, r)
        n = jnp.where(small, 0, n)
        quadrant = jnp.where(small, 0, quadrant)
        sign = jnp.where((quadrant & 3 == 1) | (quadrant & 3 == 2), -1.0, 1.0)
        parity = (n & 1) == 1
        cosine = ~parity if want_cos else parity
        value = _polynomial(r * sign, r * r, cosine, (quadrant & 2) == 2)
        # Computed once: each ``sin`` is ~60 operations, which XLA:CPU would otherwise
        # repeat in every loop of a step that reads it (jaxtransfer/_fusion.py). ``NaN``
        # where ``y`` is not finite, and ``value`` is ``NaN`` there already.
        value = computed_once(value.astype(jnp.float32), y)
        tiny = top < _TINY
        if want_cos:
            value = jnp.where(tiny, jnp.float32(1.0), value)
        else:
            value = jnp.where(tiny, y, value)
        return jnp.where(top >= 0x7F8, jnp.float32(jnp.nan), value)  # inf, nan


@jax.custom_jvp
def _sin32(y):
    return _sincos_core(y, want_cos=False)


@jax.custom_jvp
def _cos32(y):
    return _sincos_core(y, want_cos=True)


@_sin32.defjvp
def _sin32_jvp(primals, tangents):
    (y,), (dy,) = primals, tangents
    return _sin32(y), dy * _cos32(y)


@_cos32.defjvp
def _cos32_jvp(primals, tangents):
    (y,), (dy,) = primals, tangents
    return _cos32(y), -(dy * _sin32(y))


def sin(y: jax.Array) -> jax.Array:
    """``jnp.sin(y)``, vectorisable for float32 (see the module docstring)."""
    y = jnp.asarray(y)
    return _sin32(y) if y.dtype == jnp.float32 else jnp.sin(y)


def cos(y: jax.Array) -> jax.Array:
    """``jnp.cos(y)``, vectorisable for float32 (see the module docstring)."""
    y = jnp.asarray(y)
    return _cos32(y) if y.dtype == jnp.float32 else jnp.cos(y)

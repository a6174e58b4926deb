r"""Transfer metrics, as pure functions of returns and reward curves.

The paper defines them only in words; these are our definitions. With ``J(pi; P_t)``
the mean evaluation return on the target:

- **jumpstart** ``J(pi_t) - J(pi_s)``: what the transform gains before any learning;
- **normalised jumpstart** ``(J(pi_t) - J(pi_s)) / (J(pi_oracle) - J(pi_s))``: the
  fraction of the gap to the oracle (the controller designed on the target) that the
  transform closes; 1 is oracle-level, 0 no gain, < 0 negative transfer. Undefined
  (NaN) when the gap is below ``tol (1 + |J(pi_s)|)`` (default 1 %), i.e. the fault
  barely hurts ``pi_s`` and the ratio would be noise;
- **positive-transfer rate**: the fraction of faults with jumpstart ``> tol``;
- **asymptotic improvement**: final return of fine-tuning with the transform minus
  final return without it (``pi_s*``);
- **time to threshold**: the first training step at which the evaluation curve reaches
  ``J(pi_s) + 0.9 (J(pi_oracle) - J(pi_s))``; *censored* (``reached = False``, step
  ``inf``) when the curve never does.
"""

import functools

import jax
import jax.numpy as jnp


@jax.jit
def jumpstart(J_transfer: jax.Array, J_source: jax.Array) -> jax.Array:
    """``J(pi_t; P_t) - J(pi_s; P_t)``, elementwise."""
    return J_transfer - J_source


@jax.jit
def normalised_jumpstart(
    J_transfer: jax.Array, J_source: jax.Array, J_oracle: jax.Array, tol: float = 1e-2
) -> jax.Array:
    """``(J_t - J_s) / (J_oracle - J_s)``; NaN where ``|J_oracle - J_s| <= tol (1 +
    |J_s|)``."""
    gap = J_oracle - J_source
    defined = jnp.abs(gap) > tol * (1.0 + jnp.abs(J_source))
    return jnp.where(
        defined, (J_transfer - J_source) / jnp.where(defined, gap, 1.0), jnp.nan
    )


@jax.jit
def positive_transfer_rate(
    J_transfer: jax.Array, J_source: jax.Array, tol: float = 1e-6
) -> jax.Array:
    """Fraction of faults with ``J_t - J_s > tol (1 + |J_s|)``: a scalar in ``[0, 1]``."""
    gain = jumpstart(J_transfer, J_source)
    return jnp.mean(gain > tol * (1.0 + jnp.abs(J_source)))


@jax.jit
def asymptotic_improvement(
    final_with: jax.Array, final_without: jax.Array
) -> jax.Array:
    """Final fine-tuned return with the transform minus without it, elementwise."""
    return final_with - final_without


@functools.partial(jax.jit, static_argnames="fraction")
def time_to_threshold(
    curve: jax.Array,
    steps: jax.Array,
    J_source: jax.Array,
    J_oracle: jax.Array,
    fraction: float = 0.9,
) -> tuple[jax.Array, jax.Array]:
    """First step at which ``curve`` reaches ``J_s + fraction (J_oracle - J_s)``.

    Args:
        curve: ``(..., K)`` evaluation returns at the ``K`` points of ``steps: (K,)``.
        J_source, J_oracle: ``(...)`` the two ends of the gap.

    Returns:
        ``(step, reached)``: ``step: (...)`` float, ``inf`` where censored;
        ``reached: (...)`` bool.
    """
    threshold = J_source + fraction * (J_oracle - J_source)
    hit = curve >= threshold[..., None]
    reached = jnp.any(hit, axis=-1)
    first = jnp.argmax(hit, axis=-1)
    step = jnp.where(reached, jnp.asarray(steps, jnp.float32)[first], jnp.inf)
    return step, reached

"""Fault families: seeded samplers returning a batched :class:`Fault` ``(N, n, n)``.

Every sampler is a pure function of an explicit seed, so a sweep's faults are the same
on every run and resume. The families:

- ``paper``: the authors' one fault per system, repeated ``N`` times.
- ``rotation_scale``: the path the authors' code sweeps, for 2-state systems:
  ``F_A = s_A(t) Rot(theta_A(t))^T``, ``F_B = s_B(t) Rot(theta_B(t))^T`` with
  ``t = i / N`` in ``[0, 1)``, ``theta_A = t pi/4``, ``s_A = 1 - 0.2 t``, ``theta_B =
  t pi``, ``s_B = 1 - 0.5 t`` (identity at ``t = 0``; the paper's fault at ``t -> 1``).
- ``rotation_scale_random``: the same form with ``theta_A ~ U(-pi/4, pi/4)``,
  ``s_A ~ U(0.6, 1.2)``, ``theta_B ~ U(-pi, pi)``, ``s_B ~ U(0.3, 1.2)``; 2-state only.
- ``diagonal``: every system. ``F_A = diag(a)``, ``a_i ~ U(0.5, 1.5)``; ``F_B =
  diag(s_i g_i)`` with polarity ``s_i = -1`` with probability 1/2 (actuator reversal),
  effectiveness ``g_i ~ U(0.1, 1)`` (partial loss of actuation), and ``g_i = 0`` (total
  loss: an uncontrollable target) with probability 0.02.
- a file: ``.npz`` with arrays ``F_A`` and ``F_B`` of shape ``(N, n, n)``.
"""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer.systems.base import Fault, System

FAMILIES = ("paper", "rotation_scale", "rotation_scale_random", "diagonal")


def _rotation_transposes(angle: jax.Array, scale: jax.Array) -> jax.Array:
    """``(N, 2, 2)`` matrices ``scale Rot(angle)^T`` for ``angle, scale: (N,)``."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    rot_t = jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)
    return rot_t * scale[:, None, None]


@functools.partial(jax.jit, static_argnums=(0, 1))
def paper(system: System, num: int) -> Fault:
    """The paper's fault of ``system``, repeated: ``(num, n, n)``."""
    return jax.tree.map(
        lambda a: jnp.broadcast_to(a, (num, *a.shape)), system.paper_fault
    )


@functools.partial(jax.jit, static_argnums=0)
def rotation_scale(num: int) -> Fault:
    """The authors' rotation-and-scale path from the identity, ``t = i/num``."""
    t = jnp.arange(num, dtype=jnp.float32) / num
    return Fault(
        F_A=_rotation_transposes(t * jnp.pi / 4, 1.0 - 0.2 * t),
        F_B=_rotation_transposes(t * jnp.pi, 1.0 - 0.5 * t),
    )


@functools.partial(jax.jit, static_argnums=1)
def rotation_scale_random(key: jax.Array, num: int) -> Fault:
    """Random rotations and scales (ranges in the module docstring): ``(num, 2, 2)``."""
    k_ta, k_sa, k_tb, k_sb = jax.random.split(key, 4)
    u = lambda k, lo, hi: jax.random.uniform(k, (num,), minval=lo, maxval=hi)  # noqa: E731
    return Fault(
        F_A=_rotation_transposes(u(k_ta, -jnp.pi / 4, jnp.pi / 4), u(k_sa, 0.6, 1.2)),
        F_B=_rotation_transposes(u(k_tb, -jnp.pi, jnp.pi), u(k_sb, 0.3, 1.2)),
    )


@functools.partial(jax.jit, static_argnums=(1, 2))
def diagonal(key: jax.Array, num: int, state_dim: int) -> Fault:
    """Diagonal drift and actuator faults (distribution in the module docstring)."""
    # One draw of uniforms (one threefry call compiles ~4x faster than four).
    u_a, u_sign, u_gain, u_loss = jax.random.uniform(key, (4, num, state_dim))
    a = 0.5 + u_a
    sign = jnp.where(u_sign < 0.5, -1.0, 1.0)
    gain = jnp.where(u_loss < 0.02, 0.0, 0.1 + 0.9 * u_gain)
    eye = jnp.eye(state_dim)[None]
    return Fault(F_A=a[:, :, None] * eye, F_B=(sign * gain)[:, :, None] * eye)


def load(path: str | Path, state_dim: int) -> Fault:
    """Faults from an ``.npz`` with ``F_A``, ``F_B`` of shape ``(N, n, n)``.

    Raises:
        ValueError: naming the file and array, for a missing array, a wrong shape or
            non-finite entries.
    """
    path = Path(path)
    try:
        data = np.load(path)
    except (OSError, ValueError) as error:
        raise ValueError(f"cannot read fault file {path}: {error}") from None
    arrays = {}
    for key in ("F_A", "F_B"):
        if key not in data:
            raise ValueError(
                f"fault file {path} has no array {key!r} (has {list(data)})"
            )
        value = np.asarray(data[key], np.float32)
        if value.ndim != 3 or value.shape[1:] != (state_dim, state_dim):
            raise ValueError(
                f"{key} in {path} must have shape (N, {state_dim}, {state_dim}), "
                f"got {value.shape}"
            )
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{key} in {path} contains NaN or inf")
        arrays[key] = value
    if arrays["F_A"].shape[0] != arrays["F_B"].shape[0]:
        raise ValueError(f"F_A and F_B in {path} have different numbers of faults")
    return Fault(F_A=jnp.asarray(arrays["F_A"]), F_B=jnp.asarray(arrays["F_B"]))


def sample(family: str, system: System, num: int, seed: int = 0) -> Fault:
    """``num`` faults of ``family`` for ``system`` (a family name or an ``.npz`` path).

    Raises:
        ValueError: for an unknown family, ``num < 1``, or a rotation family on a
            system that does not have 2 states.
    """
    if num < 1:
        raise ValueError(f"the number of faults must be >= 1, got {num}")
    if family.endswith(".npz"):
        return load(family, system.state_dim)
    if family not in FAMILIES:
        raise ValueError(
            f"unknown fault family {family!r}; choose one of {FAMILIES} or a .npz"
        )
    if family.startswith("rotation_scale") and system.state_dim != 2:
        raise ValueError(
            f"{family} faults need a 2-state system; {system.name} has "
            f"{system.state_dim} states (use 'diagonal')"
        )
    key = jax.random.fold_in(jax.random.key(seed), FAMILIES.index(family))
    if family == "paper":
        return paper(system, num)
    if family == "rotation_scale":
        return rotation_scale(num)
    if family == "rotation_scale_random":
        return rotation_scale_random(key, num)
    return diagonal(key, num, system.state_dim)


@jax.jit
def magnitude(faults: Fault) -> jax.Array:
    """``||F_A - I||_F + ||F_B - I||_F`` per fault: ``(N,)``."""
    eye = jnp.eye(faults.F_A.shape[-1])
    norm = lambda M: jnp.sqrt(
        jnp.sum((M - jnp.broadcast_to(eye, M.shape)) ** 2, axis=(-2, -1))
    )  # noqa: E731
    return norm(faults.F_A) + norm(faults.F_B)

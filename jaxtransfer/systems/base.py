"""Control-affine systems under parametric faults, as pure functions of pytrees.

Every system is ``x_dot = F_A f(x) + F_B g(x) u``: a drift field ``f: (n,)``, an
input field ``g: (n, m)`` and a :class:`~jaxtransfer.faults.Fault` ``(F_A, F_B)``,
both ``(n, n)``. The nominal (source) system is the identity fault. Physical
parameters and faults are ``flax.struct`` pytrees, so a batch of either ``vmap``-s
with ``in_axes=0``.

A system may also give its fields component by component (``drift_components``,
``input_components``: tuples of scalars, structural zeros as ``None``). The rollouts
use them to keep every state component its own array, batch axes outermost: after
``vmap`` an ``(n,)`` state becomes ``n`` contiguous ``(batch,)`` arrays instead of one
``(batch, n)`` array whose minor axis of 1 to 4 leaves XLA's loops mostly idle
(``benchmarks/soa_rollout.py``). The paper's systems define their fields that way and
build the array forms from them; a system with array forms only gets components by
indexing them (:func:`field_components`).
"""

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from jaxtransfer.faults import Fault, no_fault

Params = Any
"""A system's physical parameters: a ``flax.struct`` dataclass of scalar leaves."""


@dataclasses.dataclass(frozen=True, eq=False)
class System:
    """The physics of a control-affine system. Static: closed over, never traced.

    Only physics: the task around it (cost, episodes, initial states, the paper's
    fault) is its :class:`~jaxtransfer.tasks.Settings`.

    Attributes:
        name: registry name.
        state_dim: ``n``.
        action_dim: ``m``.
        drift: ``f(params, x: (n,)) -> (n,)``.
        input_field: ``g(params, x: (n,)) -> (n, m)``.
        angle_index: index of the state component that is an angle, or ``None``.
        nominal_params: the nominal physical parameters (a ``flax.struct`` pytree).
        drift_components: optional ``f(params, xs) -> fs``: ``xs`` and ``fs`` tuples
            of ``n`` arrays of one shape (any batch shape), the components of
            ``drift``.
        input_components: optional ``g(params, xs) -> rows``: ``n`` tuples of ``m``
            entries of ``input_field``, each an array, a Python number or ``None``
            (a structural zero, skipped).
        actuator_states: the state index of each input's first-order actuator (an
            input ``u_j`` that drives only state ``actuator_states[j]``, e.g. a
            thrust lag), for the ``actuators`` fault family; empty if the inputs act
            on the plant directly.
    """

    name: str
    state_dim: int
    action_dim: int
    drift: Callable[[Params, jax.Array], jax.Array]
    input_field: Callable[[Params, jax.Array], jax.Array]
    angle_index: int | None
    nominal_params: Params
    drift_components: Callable[[Params, tuple], tuple] | None = None
    input_components: Callable[[Params, tuple], tuple] | None = None
    actuator_states: tuple[int, ...] = ()


Components = tuple
"""A vector as a tuple of its components, each an array of the batch shape."""


def split(x: jax.Array) -> Components:
    """``x: (..., n)`` as ``n`` arrays ``(...)``."""
    return tuple(x[..., i] for i in range(x.shape[-1]))


def join(xs: Components) -> jax.Array:
    """The inverse of :func:`split`: ``n`` arrays ``(...)`` as ``(..., n)``."""
    return jnp.stack(xs, -1)


def field_components(
    system: System, params: Params, xs: Components
) -> tuple[Components, tuple]:
    """``(f(x), g(x))`` as components: ``n`` drift entries and ``n`` rows of ``m``
    input-field entries (``None`` for a structural zero).

    The array forms of a system without component functions are written for one
    ``x: (n,)`` and its own params, so they are mapped over the components' batch
    shape, and over the params' leaves too where those carry the batch axes after
    their own (the iLQR's batch-last models).
    """
    n, m = system.state_dim, system.action_dim
    if system.drift_components is not None:
        drift = tuple(system.drift_components(params, xs))
    else:
        drift = split(_per_state(system, params, xs, system.drift, (n,)))
    if system.input_components is not None:
        field = tuple(tuple(row) for row in system.input_components(params, xs))
    else:
        input_field = lambda p, x: jnp.broadcast_to(system.input_field(p, x), (n, m))  # noqa: E731
        g = _per_state(system, params, xs, input_field, (n, m))
        field = tuple(tuple(g[..., i, j] for j in range(m)) for i in range(n))
    return drift, field


def _per_state(system: System, params: Params, xs: Components, fn, shape) -> jax.Array:
    """``fn(params, x: (n,)) -> shape`` over the batch: ``(*batch, *shape)``."""
    x = join(jnp.broadcast_arrays(*xs))
    batch = x.shape[:-1]
    leaves, tree = jax.tree.flatten(params)
    own = [jnp.ndim(leaf) for leaf in jax.tree.leaves(system.nominal_params)]
    if all(jnp.ndim(leaf) == k for leaf, k in zip(leaves, own, strict=True)):
        core = "(" + ",".join(f"d{i}" for i in range(len(shape))) + ")"
        mapped = jnp.vectorize(lambda x: fn(params, x), signature=f"(n)->{core}")
        return mapped(x)
    # Leaves (*own, *batch): broadcast, flatten the batch, map one axis.
    flat = [
        jnp.broadcast_to(leaf, jnp.shape(leaf)[:k] + batch).reshape(
            jnp.shape(leaf)[:k] + (-1,)
        )
        for leaf, k in zip(leaves, own, strict=True)
    ]
    one = lambda x, *leaves: fn(tree.unflatten(leaves), x)  # noqa: E731
    out = jax.vmap(one, (0, *(-1,) * len(flat)))(x.reshape(-1, x.shape[-1]), *flat)
    return out.reshape(batch + shape)


def as_arrays(
    drift_components: Callable[[Params, tuple], tuple],
    input_components: Callable[[Params, tuple], tuple],
) -> tuple[Callable, Callable]:
    """The array forms ``(drift, input_field)`` of component-wise fields.

    ``drift(params, x: (..., n)) -> (..., n)`` and ``input_field(params, x) -> (...,
    n, m)``, structural zeros filled in: one formula for both forms.
    """

    def drift(params: Params, x: jax.Array) -> jax.Array:
        """The drift field ``f(x)``: ``(..., n)``."""
        return join(drift_components(params, split(x)))

    def input_field(params: Params, x: jax.Array) -> jax.Array:
        """The input field ``g(x)``: ``(..., n, m)``."""
        zero = jnp.zeros(x.shape[:-1], x.dtype)
        rows = input_components(params, split(x))
        entry = lambda e: zero if e is None else e + zero  # noqa: E731
        return jnp.stack([join([entry(e) for e in row]) for row in rows], -2)

    return drift, input_field


def _dot(coefficients, values):
    """``sum_j c_j v_j`` in order, skipping ``None`` factors; ``None`` if all are.

    Skipping a structural zero leaves every sum bit-identical (``y + 0 = y``)."""
    total = None
    for c, v in zip(coefficients, values, strict=True):
        if c is None or v is None:
            continue
        total = c * v if total is None else total + c * v
    return total


def vector_field_components(
    system: System,
    params: Params,
    F_A: tuple,
    F_B: tuple,
    xs: Components,
    us: Components,
) -> Components:
    """``x_dot = F_A f(x) + F_B g(x) u`` component by component.

    Args:
        system: the physics. params: its parameters.
        F_A, F_B: ``n`` rows of ``n`` fault entries (arrays broadcasting against
            the components).
        xs: ``n`` state components. us: ``m`` action components.

    Returns:
        ``n`` components of ``x_dot``, summed in the order of :func:`vector_field`
        (``F_A f`` row by row, then ``F_B (g u)``), so the two agree bit for bit.
    """
    drift, field = field_components(system, params, xs)
    push = [_dot(row, us) for row in field]
    out = []
    for row_A, row_B in zip(F_A, F_B, strict=True):
        total, acted = _dot(row_A, drift), _dot(row_B, push)
        if total is None:
            total = jnp.zeros_like(xs[0])
        out.append(total if acted is None else total + acted)
    return tuple(out)


def fault_entries(fault: Fault) -> tuple[tuple, tuple]:
    """``(F_A, F_B)`` of ``fault`` as ``n`` rows of ``n`` entries each."""
    n = fault.F_A.shape[-1]
    rows = lambda F: tuple(tuple(F[..., i, j] for j in range(n)) for i in range(n))  # noqa: E731
    return rows(fault.F_A), rows(fault.F_B)


def vector_field(
    system: System, params: Params, fault: Fault, x: jax.Array, u: jax.Array
) -> jax.Array:
    """``x_dot = F_A f(x) + F_B g(x) u`` for ``x: (n,)``, ``u: (m,)`` -> ``(n,)``."""
    F_A, F_B = fault_entries(fault)
    return join(vector_field_components(system, params, F_A, F_B, split(x), split(u)))


def linearize(
    system: System,
    params: Params | None = None,
    fault: Fault | None = None,
    x: jax.Array | None = None,
    u: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Continuous-time linearisation ``(A, B)`` of the vector field, by ``jax.jacfwd``.

    About the origin by default; with a fault, ``A = F_A df/dx + ...`` so at the
    origin ``A_t = F_A A_s`` and ``B_t = F_B B_s`` exactly.

    Returns:
        ``A: (n, n)`` and ``B: (n, m)``.
    """
    params = system.nominal_params if params is None else params
    fault = no_fault(system.state_dim) if fault is None else fault
    x = jnp.zeros(system.state_dim, jnp.float32) if x is None else x
    u = jnp.zeros(system.action_dim, jnp.float32) if u is None else u
    return _jacobians(system, params, fault, x, u)


@functools.partial(jax.jit, static_argnums=0)
def _jacobians(system, params, fault, x, u):
    field = lambda x, u: vector_field(system, params, fault, x, u)  # noqa: E731
    return jax.jacfwd(field, argnums=(0, 1))(x, u)

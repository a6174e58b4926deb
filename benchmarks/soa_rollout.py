"""Hand-written structure-of-arrays (SoA) evaluation rollouts, in JAX and in NumPy.

The baseline of issue 11's target 1, written before the library is optimised. The task
is the library's evaluation rollout: clipped linear feedback ``u = clip(-K x, -1, 1)``
on the faulted system ``x_dot = F_A f(x) + F_B g(x) u`` (full ``(n, n)`` faults), the
preset's integrator (``paper``: lagged trapezoid ``x' = x + dt/2 (f_prev + f)``, angle
wrap ``sign(th)(|th| mod 2 pi)`` after the reward; ``clean``: RK4 with the action held,
wrap to ``[-pi, pi)`` before the reward), the state clipped to ``+-state_bound`` before
the reward, reward ``-x'^T Q x'`` or ``+1`` per step (cartpole, the failing step
included), cartpole's termination freezing the episode and masking later rewards,
``episode_length`` steps, and the divergence flag (any ``|x| >= state_bound``).

Layout: one array per state component (and per derivative for the lagged trapezoid),
each ``(episodes, faults)``, faults innermost and contiguous; the fault entries
``F_A[:, i, j]`` are ``(faults,)`` arrays broadcast over the rows, and every product of
the ``n <= 4`` components is written out (no vmap, no ``(batch, n)`` arrays, no
matmul). :func:`soa_jax` runs the steps as one jitted ``lax.scan`` whose carry is a
tuple of such arrays; :func:`soa_numpy` runs the same :func:`soa_step` (generic over
the array module, in place where NumPy allows) in a Python loop over steps, and
:func:`spring_paper_numpy` is the issue's reference pair written out by hand with
preallocated buffers. Structural zeros of ``g(x)`` and ``Q`` are skipped and constant
factors folded, which changes only the rounding. The step reads an :class:`EnvSpec`, a
plain snapshot of the env's settings, so ``numpy_sweep.py``'s NumPy worker needs
neither JAX nor jaxtransfer; JAX is imported only inside the functions that use it.

Timed, per system x preset, on the same faults, gain and initial states: (a)
``soa_jax``, (b) ``soa_numpy`` (and ``soa_numpy_by_hand`` for spring/paper), (c) the
library path ``jit(vmap over faults of jaxtransfer.rollout.episode_returns)``.
``compile_s`` is the first call minus the warm median; the warm median is over
``--repeats`` calls; ``msteps_per_s`` is ``faults * episodes * episode_length / warm``.
The gain is the source LQR gain ``lqr(A_s, B_s, Q, R)`` of ``linearize(env.system)``,
the initial states ``initial_states(env, episodes, seed)``, the faults
``jaxtransfer.faults.sample(--family)`` (default ``diagonal``, valid on every system).
Checks against the library, per pair: returns within rtol 1e-4 and equal divergence
flags (a) on the timed inputs; (b) with a gentle gain (LQR with ``R = 1``, rarely
saturated) on random dense faults (:func:`dense_faults`, every entry of ``F_A`` and
``F_B`` nonzero); and (c) the library against itself with every initial state moved
by one float32 ulp: the agreement that chaos alone leaves, since the LQR gain (``R =
1e-5``) is bang-bang near the origin and one ulp can change the chattering. The load
average is recorded before and after each timing; a figure with either above 1.5 is
marked ``loaded``.

Compiled HLO of ``soa_jax`` (jax 0.10.2, CPU; ``--hlo`` prints it): a step is NOT one
fused loop. XLA:CPU makes one loop fusion per carried output and recomputes in each
the part of the step it reads. Spring, clean: 4 fusions a step (``x_0'``, ``x_1'``, the
return, the peak; each recomputes the RK4 chain) and 2 copies of carried states;
spring, paper (unrolled 2x): 8 fusions and 4 copies per 2 steps; cartpole, paper: 24
fusions and 9 copies per 2 steps. ``lax.optimization_barrier`` is removed before fusion
on CPU, and stacking the carry into one ``(k, episodes, faults)`` array gave a single
concatenate fusion that ran slower (242 against 282 M env-steps/s, spring, paper).
Trigonometric functions dominate pendulum and cartpole: ``jnp.sin`` of 40960 float32
took ~280 us against ~36 us for NumPy's SIMD ``np.sin`` (load ~3), and a cubic stand-in
for ``sin`` ran the pendulum, clean, 9x faster. The angle wrap uses :func:`mod_2pi`
instead of ``mod`` (an ``fmod``: ~6x slower in XLA, ~40x in NumPy). NumPy computes
subnormal floats exactly and slowly where XLA flushes them to zero, so the NumPy loops
flush the state's subnormals (:func:`flush_subnormals`).

    python benchmarks/soa_rollout.py --faults 4096 --episodes 10 --repeats 5 \\
        --out results/benchmarks/soa_rollout.json
"""

import argparse
import dataclasses
import json
import os
import sys
import time
import types
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, provenance  # noqa: E402

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole")
PRESETS = ("paper", "clean")
FLUSH_EVERY = 16
"""NumPy loops call :func:`flush_subnormals` once per this many steps."""
UNROLL = {"lagged_trapezoid": 2, "rk4": 1}
"""``lax.scan`` unroll per integrator (4096 faults, this machine: 2 steps per loop
iteration ran the lagged trapezoid 1.4-1.5x faster, by dropping the copies of the
carried derivative; RK4 gained nothing, and 4 or 8 were slower for both)."""


@dataclasses.dataclass(frozen=True, eq=False)
class EnvSpec:
    """The settings a rollout step reads, copied from a jaxtransfer ``Env``.

    Attributes:
        name: the system's name (a key of :data:`FIELDS`).
        params: the nominal physical parameters, as attributes (floats).
        dt, episode_length, integrator, angle_wrap, reward, state_bound,
            action_limit, termination_bounds: as the ``Env``'s.
        angle_index: the angle's state index, or ``None``.
        Q: ``(n, n)`` state weight, nested tuples of floats.
        R: ``(m, m)`` LQR control weight, nested tuples of floats.
    """

    name: str
    params: types.SimpleNamespace
    dt: float
    episode_length: int
    integrator: str
    angle_wrap: str
    angle_index: int | None
    reward: str
    state_bound: float
    action_limit: float
    termination_bounds: tuple[tuple[int, float], ...]
    Q: tuple[tuple[float, ...], ...]
    R: tuple[tuple[float, ...], ...]

    @classmethod
    def from_env(cls, env) -> "EnvSpec":
        """The spec of a jaxtransfer ``Env``."""
        params = env.system.nominal_params
        names = [f.name for f in dataclasses.fields(params)]
        matrix = lambda M: tuple(
            tuple(float(v) for v in row) for row in np.atleast_2d(M)
        )
        return cls(
            name=env.system.name,
            params=types.SimpleNamespace(
                **{k: float(getattr(params, k)) for k in names}
            ),
            dt=float(env.dt),
            episode_length=int(env.episode_length),
            integrator=env.integrator,
            angle_wrap=env.angle_wrap,
            angle_index=env.system.angle_index,
            reward=env.reward,
            state_bound=float(env.state_bound),
            action_limit=float(env.action_limit),
            termination_bounds=tuple(
                (int(i), float(b)) for i, b in env.termination_bounds
            ),
            Q=matrix(env.Q),
            R=matrix(env.R),
        )

    def to_json(self) -> dict:
        return dataclasses.asdict(self) | {"params": vars(self.params)}

    @classmethod
    def from_json(cls, data: dict) -> "EnvSpec":
        data = dict(data)
        data["params"] = types.SimpleNamespace(**data["params"])
        data["termination_bounds"] = tuple(map(tuple, data["termination_bounds"]))
        data["Q"] = tuple(map(tuple, data["Q"]))
        data["R"] = tuple(map(tuple, data["R"]))
        return cls(**data)

    @property
    def state_dim(self) -> int:
        return len(self.Q)


# --------------------------------------------------------------------------------------
# Physics, component by component: ``fields(p, xp, x) -> (drift, input_field)``, each
# a tuple of ``n`` components; ``None`` marks a structural zero of ``g(x)``. The
# physics is the library's (jaxtransfer/systems/*.py) with constant factors folded
# (``-(k p + k_f v)/m`` as ``(-k/m) p - (k_f/m) v``), which saves NumPy passes and
# changes only the rounding.
# --------------------------------------------------------------------------------------


def temperature_fields(p, xp, x):
    """``f = a x``, ``g = b``."""
    del xp
    return (p.a * x[0],), (p.b,)


def spring_mass_fields(p, xp, x):
    """``f = [v, -(k p + k_f v)/m]``, ``g = [0, 1/m]``."""
    del xp
    pos, vel = x
    return (vel, (-p.k / p.m) * pos - (p.k_f / p.m) * vel), (None, 1.0 / p.m)


def pendulum_fields(p, xp, x):
    """``f = [w, -(g/l) sin th - k_f w/(m l^2)]``, ``g = [0, 1/(m l^2)]``."""
    theta, omega = x
    inertia = p.m * p.l**2
    drift = (omega, (-p.g / p.l) * xp.sin(theta) - (p.k_f / inertia) * omega)
    return drift, (None, 1.0 / inertia)


def cartpole_fields(p, xp, x):
    """The authors' cart-pole, ``x = [th, w, pos, v]`` (jaxtransfer/systems/cartpole.py)."""
    theta, omega, _, vel = x
    cos, sin = xp.cos(theta), xp.sin(theta)
    den = p.m_c + p.m_p - p.m_p * cos**2
    push = p.m_p * sin * (p.g * cos - p.l * omega**2)
    omega_dot = (
        (p.g / p.l) * sin
        - (p.k_f / (p.m_p * p.l**2)) * omega
        + cos * push / (p.l * den)
    )
    return (omega, omega_dot, vel, push / den), (
        None,
        cos / (p.l * den),
        None,
        1.0 / den,
    )


FIELDS = {
    "temperature": temperature_fields,
    "spring_mass": spring_mass_fields,
    "pendulum": pendulum_fields,
    "cartpole": cartpole_fields,
}


def _dot(coefficients, values):
    """``sum_j c_j v_j`` in order, skipping terms with a ``None``; ``None`` if all are.

    The result is a fresh array (NumPy accumulates into it in place).
    """
    total = None
    for c, v in zip(coefficients, values, strict=True):
        if c is not None and v is not None:
            if total is None:
                total = c * v
            else:
                total += c * v
    return total


def _clip(xp, a, bound):
    """``clip(a, -bound, bound)``, in place for NumPy (``a`` must be fresh)."""
    return np.clip(a, -bound, bound, out=a) if xp is np else xp.clip(a, -bound, bound)


def mod_2pi(xp, y):
    """``y mod 2 pi`` in ``[0, 2 pi)``; equal to ``xp.mod(y, 2 pi)`` for ``|y| < 4 pi``.

    ``y - 2 pi floor(y / 2 pi)`` with the quotient's rounding corrected (the
    subtraction is then exact, as ``fmod``'s is, by Sterbenz's lemma).
    """
    two_pi = np.float32(2 * np.pi)
    r = y - two_pi * xp.floor(y / two_pi)
    r = xp.where(r < 0, r + two_pi, r)
    return xp.where(r >= two_pi, r - two_pi, r)


def vector_field(spec, xp, F_A, F_B, x, u):
    """``F_A f(x) + F_B g(x) u`` as a tuple of ``n`` fresh components.

    Args:
        spec: the :class:`EnvSpec`. xp: ``numpy`` or ``jax.numpy``.
        F_A, F_B: ``n`` rows of ``n`` per-fault coefficients ``(F,)``.
        x: ``n`` components ``(E, F)``. u: ``(E, F)``.
    """
    drift, field = FIELDS[spec.name](spec.params, xp, x)
    # A constant g_j joins the per-fault coefficient, (F_B[i, j] g_j) u; a
    # state-dependent one is multiplied into u once.
    constant = [isinstance(g, float) for g in field]
    push = [None if g is None else u if c else g * u for g, c in zip(field, constant)]
    out = []
    for row_A, row_B in zip(F_A, F_B, strict=True):
        gains = [b * g if c else b for b, g, c in zip(row_B, field, constant)]
        component, acted = _dot(row_A, drift), _dot(gains, push)
        if acted is not None:
            component += acted
        out.append(component)
    return tuple(out)


def _integrate(spec, xp, F_A, F_B, x, f_prev, u):
    """``(x_next, f_next)`` of the preset's integrator, before clipping."""
    dt = spec.dt
    field = lambda z: vector_field(spec, xp, F_A, F_B, z, u)
    if spec.integrator == "lagged_trapezoid":
        f = field(x)
        x_next = []
        for xi, fp, fi in zip(x, f_prev, f, strict=True):
            step = fp + fi
            step *= 0.5 * dt
            step += xi
            x_next.append(step)
        return x_next, f

    def shifted(k, scale):
        out = []
        for xi, ki in zip(x, k, strict=True):
            z = ki * scale
            z += xi
            out.append(z)
        return tuple(out)

    k1 = field(x)
    k2 = field(shifted(k1, 0.5 * dt))
    k3 = field(shifted(k2, 0.5 * dt))
    k4 = field(shifted(k3, dt))
    x_next = []
    for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True):
        step = 2.0 * b
        step += a
        step += 2.0 * c
        step += d
        step *= dt / 6.0
        step += xi
        x_next.append(step)
    return x_next, f_prev


def _weigh(row, x):
    """``sum_j q_j x_j`` for a row of ``Q``; a unit row ``e_i`` is ``x_i`` itself."""
    nonzero = [j for j, q in enumerate(row) if q != 0]
    if len(nonzero) == 1 and row[nonzero[0]] == 1.0:
        return x[nonzero[0]]
    return _dot([q or None for q in row], x)


def action(spec, xp, K, x):
    """``clip(-K x, -limit, limit)`` from negated gain entries ``K: n x (F,)`` or scalars."""
    return _clip(xp, _dot(K, x), spec.action_limit)


def env_step(spec, xp, F_A, F_B, carry, u):
    """One env step of the whole batch under action ``u: (E, F)``, masked once done.

    Args:
        spec: the :class:`EnvSpec`. xp: ``numpy`` or ``jax.numpy``.
        F_A, F_B: ``n x n`` per-fault coefficients ``(F,)``.
        carry: ``(x, f_prev, done, total, peak)``: ``x`` and ``f_prev`` tuples of ``n``
            arrays ``(E, F)`` (``f_prev`` empty for RK4), ``done`` ``(E, F)`` bool or
            ``None`` (no termination), ``total`` the return so far and ``peak`` the
            largest ``|x_i|`` so far, ``(E, F)`` float32. With NumPy, ``total`` and
            ``peak`` are updated in place; ``x`` and ``f_prev`` are left untouched.

    Returns:
        The next carry.
    """
    x, f_prev, done, total, peak = carry
    x_next, f_next = _integrate(spec, xp, F_A, F_B, x, f_prev, u)
    x_next = [_clip(xp, xi, spec.state_bound) for xi in x_next]
    i = spec.angle_index
    wrap_first = spec.angle_wrap == "pi"
    if i is not None and wrap_first:
        x_next[i] = mod_2pi(xp, x_next[i] + np.pi) - np.pi
    if spec.reward == "alive":
        cost = None
    else:
        cost = _dot(x_next, [_weigh(row, x_next) for row in spec.Q])
    if i is not None and not wrap_first:
        x_next[i] = xp.sign(x_next[i]) * mod_2pi(xp, xp.abs(x_next[i]))
    if done is None:
        total -= cost
    else:
        x_next = [xp.where(done, a, b) for a, b in zip(x, x_next, strict=True)]
        f_next = tuple(
            xp.where(done, a, b) for a, b in zip(f_prev, f_next, strict=True)
        )
        total += ~done if cost is None else xp.where(done, 0.0, -cost)
        for index, limit in spec.termination_bounds:
            done = done | (xp.abs(x_next[index]) > limit)
    for xi in x_next:
        if xp is np:
            np.maximum(peak, np.abs(xi), out=peak)
        else:
            peak = xp.maximum(peak, xp.abs(xi))
    return tuple(x_next), f_next, done, total, peak


def flush_subnormals(carry):
    """NumPy: zero the state's subnormal (denormal) entries, in place.

    XLA:CPU flushes subnormals to zero; NumPy computes them exactly, through x86
    microcode assists: temperature's decaying states left ~8 % of the batch subnormal
    after 1000 steps and made a step 5x slower. Called every :data:`FLUSH_EVERY` steps.
    """
    tiny = np.finfo(np.float32).tiny
    for a in (*carry[0], *carry[1]):
        a *= np.abs(a) >= tiny


def soa_step(spec, xp, K, F_A, F_B, carry):
    """:func:`env_step` under the clipped linear feedback of negated gain entries ``K``."""
    return env_step(spec, xp, F_A, F_B, carry, action(spec, xp, K, carry[0]))


def layout(xp, F_A, F_B, x0s):
    """Per-fault coefficients and initial components in the SoA layout.

    Args:
        xp: ``numpy`` or ``jax.numpy``. F_A, F_B: ``(F, n, n)``. x0s: ``(E, n)``.

    Returns:
        ``F_A``, ``F_B`` as ``n x n`` nested lists of contiguous ``(F,)`` arrays and
        ``x0`` as ``n`` arrays ``(E, F)``.
    """
    faults, n = F_A.shape[0], x0s.shape[1]
    F_A = [[F_A[:, i, j].copy() for j in range(n)] for i in range(n)]
    F_B = [[F_B[:, i, j].copy() for j in range(n)] for i in range(n)]
    zeros = xp.zeros((x0s.shape[0], faults), xp.float32)
    return F_A, F_B, tuple(x0s[:, i, None] + zeros for i in range(n))


def initial_carry(spec, xp, x0):
    """The carry at reset from ``x0``: ``n`` arrays ``(E, F)``; distinct fresh arrays."""
    zeros = lambda: xp.zeros(x0[0].shape, xp.float32)
    f_prev = tuple(zeros() for _ in x0) if spec.integrator == "lagged_trapezoid" else ()
    done = xp.zeros(x0[0].shape, bool) if spec.termination_bounds else None
    return x0, f_prev, done, zeros(), zeros()


def soa_jax(spec, K, F_A, F_B, x0s):
    """Structure-of-arrays rollout as one ``lax.scan``; jit it with ``spec`` closed over.

    Args:
        spec: the :class:`EnvSpec`. K: ``(1, n)`` gain. F_A, F_B: ``(F, n, n)``.
        x0s: ``(E, n)`` initial states, the same for every fault.

    Returns:
        ``(returns, diverged)``, both ``(F, E)``; float32 and bool.
    """
    import jax
    import jax.numpy as jnp

    F_A, F_B, x0 = layout(jnp, F_A, F_B, x0s)
    K = [-K[0, j] for j in range(K.shape[1])]
    body = lambda carry, _: (soa_step(spec, jnp, K, F_A, F_B, carry), None)
    init = initial_carry(spec, jnp, x0)
    steps, unroll = spec.episode_length, UNROLL[spec.integrator]
    carry, _ = jax.lax.scan(body, init, length=steps, unroll=unroll)
    return carry[3].T, (carry[4] >= spec.state_bound).T


def soa_numpy(spec, K, F_A, F_B, x0s):
    """:func:`soa_jax` in plain NumPy: a Python loop over steps, vectorised over the batch.

    Same arguments (NumPy float32) and results.
    """
    F_A, F_B, x0 = layout(np, F_A, F_B, np.asarray(x0s, np.float32))
    K = [-float(k) for k in np.asarray(K, np.float32)[0]]
    carry = initial_carry(spec, np, x0)
    for t in range(spec.episode_length):
        carry = soa_step(spec, np, K, F_A, F_B, carry)
        if t % FLUSH_EVERY == FLUSH_EVERY - 1:
            flush_subnormals(carry)
    return carry[3].T, (carry[4] >= spec.state_bound).T


def spring_paper_numpy(spec, K, F_A, F_B, x0s):
    """:func:`soa_numpy` specialised by hand to the spring under the paper preset.

    Every operation writes into one of eleven preallocated ``(E, F)`` buffers
    (``out=`` and in-place updates), which keeps the working set in L2; the generic
    loop allocates ~17 arrays a step and ran ~25 % slower. The issue's reference pair.
    """
    F_A, F_B, (x0, x1) = layout(np, F_A, F_B, np.asarray(x0s, np.float32))
    p, K = spec.params, np.asarray(K, np.float32)
    a0, a1 = -float(K[0, 0]), -float(K[0, 1])
    c0, c1 = -p.k / p.m, -p.k_f / p.m
    (A00, A01), (A10, A11) = F_A
    B01, B11 = F_B[0][1] * (1.0 / p.m), F_B[1][1] * (1.0 / p.m)
    f0, f1, fp0, fp1, total, peak, u, d1, t = (np.zeros_like(x0) for _ in range(9))
    h, bound, limit = 0.5 * spec.dt, spec.state_bound, spec.action_limit
    for step in range(spec.episode_length):
        np.multiply(x0, a0, out=u)
        u += np.multiply(x1, a1, out=t)
        np.clip(u, -limit, limit, out=u)
        np.multiply(x0, c0, out=d1)
        d1 += np.multiply(x1, c1, out=t)
        for f, A0, A1, B in ((f0, A00, A01, B01), (f1, A10, A11, B11)):
            np.multiply(A0, x1, out=f)
            f += np.multiply(A1, d1, out=t)
            f += np.multiply(B, u, out=t)
        for x, fp, f in ((x0, fp0, f0), (x1, fp1, f1)):
            fp += f  # fp becomes the increment, then f's buffer the next f_prev
            fp *= h
            x += fp
            np.clip(x, -bound, bound, out=x)
            total -= np.multiply(x, x, out=t)
            np.maximum(peak, np.abs(x, out=t), out=peak)
        fp0, f0, fp1, f1 = f0, fp0, f1, fp1
        if step % FLUSH_EVERY == FLUSH_EVERY - 1:
            flush_subnormals(((x0, x1), (fp0, fp1)))
    return total.T, (peak >= bound).T


# --------------------------------------------------------------------------------------
# The library side, inputs, provenance, timing
# --------------------------------------------------------------------------------------


def library_returns(env, K, F_A, F_B, x0s):
    """The library path: ``vmap`` over faults of ``episode_returns``: ``(F, E)``."""
    import jax

    import jaxtransfer
    from jaxtransfer.rollout import episode_returns

    per_fault = lambda a, b: episode_returns(
        env, jaxtransfer.linear_feedback, K, jaxtransfer.Fault(a, b), x0s
    )
    return jax.vmap(per_fault)(F_A, F_B)


def library_diverged(env, K, F_A, F_B, x0s):
    """The library's divergence flags ``(F, E)`` (``episode_return``'s second output)."""
    import jax

    import jaxtransfer
    from jaxtransfer.rollout import episode_return

    per_episode = lambda a, b, x0: episode_return(
        env, jaxtransfer.linear_feedback, K, jaxtransfer.Fault(a, b), x0
    )[1]
    per_fault = lambda a, b: jax.vmap(lambda x0: per_episode(a, b, x0))(x0s)
    return jax.vmap(per_fault)(F_A, F_B)


def sample_faults(family, env, num, seed):
    """``jaxtransfer.faults.sample`` as float32 NumPy ``(F_A, F_B)``, ``(num, n, n)``."""
    from jaxtransfer import faults

    sampled = faults.sample(
        family, env.system.state_dim, num, seed, paper_fault=env.paper_fault
    )
    return np.asarray(sampled.F_A, np.float32), np.asarray(sampled.F_B, np.float32)


def dense_faults(n, num, seed):
    """Random full faults ``F = I + 0.3 N(0, 1)`` (every entry nonzero): ``(num, n, n)``."""
    rng = np.random.default_rng(seed)
    draw = lambda: (np.eye(n) + 0.3 * rng.standard_normal((num, n, n))).astype(
        np.float32
    )
    return draw(), draw()


def source_gain(env, R=None):
    """``(1, n)`` float32 LQR gain on the nominal linearisation (``R``: the env's)."""
    import jaxtransfer

    A_s, B_s = jaxtransfer.linearize(env.system)
    R = env.R if R is None else R
    return np.asarray(jaxtransfer.lqr(A_s, B_s, env.Q, R)[0], np.float32)


def initial_states(env, episodes, seed):
    """``(E, n)`` float32 ``jaxtransfer.initial_states``."""
    import jaxtransfer

    return np.asarray(jaxtransfer.initial_states(env, episodes, seed), np.float32)


def timed(fn, args, repeats):
    """``(first_call_s, warm_median_s, load_start, load_end, output)`` of ``fn(*args)``."""
    import jax

    load_start = os.getloadavg()[0]
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - start)
    return first, float(np.median(runs)), load_start, os.getloadavg()[0], out


def timed_pair(fns, args, repeats):
    """:func:`timed` of several functions with their repeats interleaved:
    ``{label: (first_s, warm_median_s, warm_best_s, load_start, load_end, output)}``."""
    import jax

    load_start = os.getloadavg()[0]
    firsts, outputs, runs = {}, {}, {k: [] for k in fns}
    for label, fn in fns.items():
        start = time.perf_counter()
        outputs[label] = jax.block_until_ready(fn(*args))
        firsts[label] = time.perf_counter() - start
    for _ in range(repeats):
        for label, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*args))
            runs[label].append(time.perf_counter() - start)
    load_end = os.getloadavg()[0]
    return {
        k: (
            firsts[k],
            float(np.median(runs[k])),
            float(np.min(runs[k])),
            load_start,
            load_end,
            outputs[k],
        )
        for k in fns
    }


def loop_shapes(compiled_text):
    """Per ``while`` loop of a compiled program: its trip count, fusions and copies
    (a step is ``fusions / steps_per_trip`` loops over the batch)."""
    import re

    loops = []
    for match in re.finditer(r"body=%?([\w.\-]+)", compiled_text):
        head = compiled_text.index("\n%" + match.group(1) + " ")
        body = compiled_text[head : compiled_text.index("\n}\n", head)]
        line = compiled_text[
            compiled_text.rfind("\n", 0, match.start()) : compiled_text.find(
                "\n", match.end()
            )
        ]
        trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
        loops.append(
            {
                "trip_count": int(trips.group(1)) if trips else None,
                "fusions": len(re.findall(r"= \S+ fusion\(", body)),
                "copies": len(re.findall(r"= \S+ copy\(", body)),
            }
        )
    return loops


def figure(first, warm, load_start, load_end, steps):
    """One timing's JSON entry."""
    return {
        "compile_s": round(max(first - warm, 0.0), 3),
        "warm_s_median": round(warm, 5),
        "msteps_per_s": round(steps / warm / 1e6, 1),
        "load_start": round(load_start, 2),
        "load_end": round(load_end, 2),
        "loaded": max(load_start, load_end) > LOADED,
    }


def agreement(ours, reference):
    """Agreement of ``(returns, diverged)`` pairs ``(F, E)``: fractions and worst case."""
    returns, flags = (np.asarray(a) for a in ours)
    ref_returns, ref_flags = (np.asarray(a) for a in reference)
    close = np.isclose(returns, ref_returns, rtol=1e-4, atol=1e-6)
    rel = np.abs(returns - ref_returns) / np.maximum(np.abs(ref_returns), 1e-6)
    return {
        "returns_within_rtol_1e-4": float(close.mean()),
        "episodes_outside": int((~close).sum()),
        "of_which_diverged": int((~close & ref_flags).sum()),
        "max_rel_diff": float(rel.max()),
        "diverged_flags_equal": float((flags == ref_flags).mean()),
        "diverged_episodes": int(ref_flags.sum()),
    }


def benchmark(name, preset, args):
    """Times and checks one system x preset; returns its JSON entry."""
    import jax

    import jaxtransfer

    env = jaxtransfer.make(name, preset)
    spec = EnvSpec.from_env(env)
    K = source_gain(env)
    F_A, F_B = sample_faults(args.family, env, args.faults, args.seed)
    x0s = initial_states(env, args.episodes, args.seed)
    inputs = (K, F_A, F_B, x0s)
    steps = args.faults * args.episodes * spec.episode_length
    runs = {
        "soa_jax": jax.jit(lambda *a: soa_jax(spec, *a)),
        "soa_numpy": lambda *a: soa_numpy(spec, *a),
        "library": jax.jit(lambda *a: library_returns(env, *a)),
    }
    if (name, preset) == ("spring_mass", "paper"):
        runs["soa_numpy_by_hand"] = lambda *a: spring_paper_numpy(spec, *a)
    flags = jax.jit(lambda *a: library_diverged(env, *a))
    entry = {"episode_length": spec.episode_length, "env_steps": steps}
    outputs = {}
    for label, fn in runs.items():
        if label in ("soa_jax", "library"):
            continue
        first, warm, load0, load1, outputs[label] = timed(fn, inputs, args.repeats)
        entry[label] = figure(first, warm, load0, load1, steps)
    # The two JAX rollouts of the target's ratio are timed alternately, so that a
    # change of the machine's load hits both; the ratio uses their medians.
    pair = {k: runs[k] for k in ("soa_jax", "library")}
    for label, (first, warm, best, load0, load1, out) in timed_pair(
        pair, inputs, args.repeats
    ).items():
        outputs[label] = out
        entry[label] = figure(first, warm, load0, load1, steps)
        entry[label]["best_s"] = round(best, 5)
        compiled = jax.jit(pair[label]).lower(*inputs).compile().as_text()
        entry[label]["loops"] = loop_shapes(compiled)
    speed = {k: entry[k]["msteps_per_s"] for k in runs}
    entry["library_fraction_of_soa_jax"] = round(speed["library"] / speed["soa_jax"], 3)
    entry["library_fraction_of_soa_jax_best"] = round(
        entry["soa_jax"]["best_s"] / entry["library"]["best_s"], 3
    )
    entry["soa_jax_over_library"] = round(speed["soa_jax"] / speed["library"], 2)
    entry["soa_numpy_over_library"] = round(speed["soa_numpy"] / speed["library"], 2)

    library = (outputs["library"], flags(*inputs))
    ours = [k for k in runs if k != "library"]
    checks = {"timed_inputs": {k: agreement(outputs[k], library) for k in ours}}
    dense = dense_faults(spec.state_dim, args.faults, args.seed)
    gentle = (source_gain(env, R=1.0), *dense, x0s)
    gentle_library = (runs["library"](*gentle), flags(*gentle))
    checks["gentle_gain_dense_faults"] = {
        k: agreement(runs[k](*gentle), gentle_library) for k in ours
    }
    nudged = (K, F_A, F_B, np.nextafter(x0s, np.float32(np.inf)))
    checks["library_vs_itself_x0_plus_1ulp"] = agreement(
        (runs["library"](*nudged), flags(*nudged)), library
    )
    entry["check"] = checks
    return entry


def print_hlo(name, preset, args):
    """Prints the optimised HLO of :func:`soa_jax` for one system x preset."""
    import jax

    import jaxtransfer

    env = jaxtransfer.make(name, preset)
    spec = EnvSpec.from_env(env)
    F_A, F_B = sample_faults(args.family, env, args.faults, args.seed)
    inputs = (source_gain(env), F_A, F_B, initial_states(env, args.episodes, args.seed))
    print(jax.jit(lambda *a: soa_jax(spec, *a)).lower(*inputs).compile().as_text())


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--family",
        default="diagonal",
        help="a jaxtransfer.faults family valid for every chosen system",
    )
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--presets", default=",".join(PRESETS))
    parser.add_argument(
        "--hlo", action="store_true", help="print the compiled HLO of the first pair"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/soa_rollout.json")
    )
    args = parser.parse_args()
    systems, presets = args.systems.split(","), args.presets.split(",")
    if args.hlo:
        print_hlo(systems[0], presets[0], args)
        return
    result = provenance() | {
        "faults": args.faults,
        "episodes": args.episodes,
        "repeats": args.repeats,
        "family": args.family,
        "seed": args.seed,
        "soa_jax_scan_unroll": UNROLL,
        "results": {},
    }
    for name in systems:
        for preset in presets:
            entry = benchmark(name, preset, args)
            result["results"][f"{name}/{preset}"] = entry
            print(
                f"{name}/{preset}: M env-steps/s soa_jax "
                f"{entry['soa_jax']['msteps_per_s']}, soa_numpy "
                f"{entry['soa_numpy']['msteps_per_s']}, library "
                f"{entry['library']['msteps_per_s']}",
                file=sys.stderr,
                flush=True,
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(finish(result), indent=1) + "\n")


if __name__ == "__main__":
    main()

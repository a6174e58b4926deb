"""Episodes as one ``lax.scan`` over steps, with termination handled by masking.

This is the only place that scans over environment steps. A policy is either a plain
function ``policy(params, x) -> u`` or a :class:`StatefulPolicy` whose ``act(params,
carry, state) -> (u, carry)`` keeps memory across steps (the paper's MPC, which
executes a whole plan before re-planning, is one).
"""

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from jaxtransfer.env import Env, EnvState, reset, step_components
from jaxtransfer.faults import Fault
from jaxtransfer.systems.base import Params, fault_entries, join, split

UNROLL = {"lagged_trapezoid": 2, "rk4": 1}
"""Steps per loop iteration of the scan, by integrator. Two lagged-trapezoid steps per
iteration drop the copies of the carried derivative that XLA:CPU makes at a loop's
back edge (1.4-1.5x on 4096 spring faults, ``benchmarks/soa_rollout.py``); RK4
gained nothing."""

STAGES_ONCE_FROM = 3
"""The smallest state dimension whose rollouts compute each evaluation of the vector
field once (``stages_once`` of :func:`~jaxtransfer.env.step_components`). XLA:CPU
otherwise repeats the integrator's stages in each loop of a step, once per state
component, return and bound check. Measured on 4096 diagonal faults x 10 episodes
(``python benchmarks/stages_once.py``, results/benchmarks/stages_once.json), once over
repeated: cart-pole 3.1x (both presets), spacecraft 10.3x (RK4) and 0.99x (the lagged
trapezoid); below 3 states pendulum 1.43x / 0.98x (RK4 / lagged), spring 0.93x /
1.06x, temperature 0.54x / 1.01x."""

PolicyParams = Any
Policy = Callable[[PolicyParams, jax.Array], jax.Array]
"""``policy(policy_params, x: (n,)) -> u: (m,)``; the raw action, before clipping."""


class StatefulPolicy(NamedTuple):
    """A policy with memory.

    Attributes:
        init: ``init(params, state: EnvState) -> carry`` at the episode's start.
        act: ``act(params, carry, state: EnvState) -> (u: (m,), carry)``. It sees the
            simulator's whole state (``x`` and the integrator's ``f_prev``).
        period: actions are committed in blocks of this many steps: the episode can
            end only after a block (a termination inside a block counts only if it
            still holds at the block's last step), and it runs to the next multiple of
            ``period`` steps. 1 for an ordinary policy; the horizon for MPC that
            executes whole plans, as the authors' ``learn_mpc`` loop did.

    The carry is never frozen after the episode ends (the state is), so a carry that
    does not depend on batched values, such as a step counter, stays unbatched under
    ``vmap`` and a ``lax.cond`` on it remains a branch.
    """

    init: Callable[[PolicyParams, EnvState], Any]
    act: Callable[[PolicyParams, Any, EnvState], tuple[jax.Array, Any]]
    period: int = 1


AnyPolicy = Policy | StatefulPolicy


def as_stateful(policy: AnyPolicy) -> StatefulPolicy:
    """``policy`` as a :class:`StatefulPolicy` (a plain policy gets an empty carry)."""
    if isinstance(policy, StatefulPolicy):
        return policy
    return StatefulPolicy(
        init=lambda params, state: (),
        act=lambda params, carry, state: (policy(params, state.x), carry),
    )


def map_action(source_policy: AnyPolicy, fn: Callable) -> AnyPolicy:
    """The policy ``u = fn(extra, x, u_s)`` on top of ``u_s`` of ``source_policy``,
    with params ``(source_params, extra)``. A plain source gives a plain policy, marked
    :func:`batch_last` where the source is (so ``fn`` must be elementwise in ``x`` and
    ``extra`` too, as every ``fn`` of the library is: closed forms and unrolled
    solves); a :class:`StatefulPolicy` (MPC) one with the same carry and period,
    ``fn`` applied to each step's ``x``."""
    if isinstance(source_policy, StatefulPolicy):

        def act(policy_params, carry, state):
            source_params, extra = policy_params
            u_s, carry = source_policy.act(source_params, carry, state)
            return fn(extra, state.x, u_s), carry

        return StatefulPolicy(
            init=lambda policy_params, state: source_policy.init(
                policy_params[0], state
            ),
            act=act,
            period=source_policy.period,
        )

    def policy(policy_params, x):
        source_params, extra = policy_params
        return fn(extra, x, source_policy(source_params, x))

    if getattr(source_policy, "batch_last", False):
        batch_last(policy)
    return policy


def episode_steps(env: Env, policy: AnyPolicy) -> int:
    """Steps of a scanned episode: ``episode_length`` rounded up to whole periods."""
    period = as_stateful(policy).period
    return -(-env.episode_length // period) * period


class Trajectory(NamedTuple):
    """One episode of ``T = episode_steps(env, policy)`` steps.

    Attributes:
        x: ``(T, n)`` state before each step (as measured, under sensor noise).
        u: ``(T, m)`` action applied (after clipping, if any).
        x_next: ``(T, n)`` state after each step (as measured).
        reward: ``(T,)``; zero on steps after the episode ended.
        valid: ``(T,)`` bool, the step happened (the episode had not ended before it).
    """

    x: jax.Array
    u: jax.Array
    x_next: jax.Array
    reward: jax.Array
    valid: jax.Array


class StepSum(NamedTuple):
    """A per-step quantity summed over an episode in the scan's carry, instead of
    recorded as ``(T, ...)`` rows (e.g. a fit's
    :class:`~jaxtransfer.identify.NormalEquations`).

    Attributes:
        zeros: ``zeros(shape)`` the sum of no steps, its entries of the batch shape.
        add: ``add(total, xs, us, xs_next, valid)`` the total with one step added;
            ``xs``, ``us``, ``xs_next`` are tuples of components (arrays of the batch
            shape) of what :class:`Trajectory` records, ``valid`` bool. Elementwise.
    """

    zeros: Callable[[tuple], Any]
    add: Callable[..., Any]


def _gaussian(key, index, scales):
    """``scales[i] * N(0, 1)`` components of step ``index``, drawn from ``key``."""
    z = jax.random.normal(jax.random.fold_in(key, index), (len(scales),))
    return tuple(float(s) * z[i] for i, s in enumerate(scales))


def _episode_loop(
    env, act, memory, params, F_A, F_B, xs, period, clip, record, key=None, summed=None
):
    """The episode loop on components: ``(final carry, per-step outputs)`` of one scan.

    The state is carried as its components (:func:`~jaxtransfer.env.step_components`),
    each an array of one batch shape (``()`` for one episode under ``vmap``), and the
    fault's entries are split out once, before the scan. ``act(memory, ys, fs) -> (us,
    memory)`` is the policy on components of the measured state ``ys``;
    ``record(ys, us, ys_next, reward, valid)`` gives each step's output, and a
    :class:`StepSum` ``summed`` adds each step to a sum in the carry. The carry is
    ``(xs, fs, ys, done, memory, return, hit_bound, sum)``, with ``fs`` the lagged
    trapezoid's ``f_prev`` (empty for RK4), ``ys`` the current measurement (empty
    without sensor noise) and ``done`` frozen at ``False`` where the task cannot
    terminate and ``sum`` empty without ``summed``. ``F_A``, ``F_B``: the fault's entries
    (:func:`~jaxtransfer.systems.base.fault_entries`). ``key``: the episode's noise
    key where the preset has noise (:func:`noise_keys`), else ``None``.

    With noise, step ``t`` adds process noise ``w_t`` to the integrated state (before
    the state bound and the angle wrap) and the policy sees ``y_t = x_t + v_t``;
    ``w_t`` and ``v_t`` are the ``t``-th draws of two streams of ``key``, so every
    policy run with the same key meets the same noise (common random numbers).
    """
    lagged = env.integrator == "lagged_trapezoid"
    terminates = bool(env.termination_bounds)
    bound = env.state_bound
    process, sensor = env.process_noise_std, env.sensor_noise_std
    disturbed, sensed = bool(process.any()), bool(sensor.any())
    stages_once = env.system.state_dim >= STAGES_ONCE_FROM
    if env.noisy:
        process_key, sensor_key = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)

    def measure(xs, index):  # y_t = x_t + v_t
        vs = _gaussian(sensor_key, index, sensor)
        return tuple(x + v for x, v in zip(xs, vs, strict=True))

    def one_step(carry, index):
        xs, fs, ys, done, memory, total, hit, sums = carry
        ys = ys if sensed else xs
        f_prev = fs if lagged else None
        us, memory = act(memory, ys, f_prev)
        if clip:
            us = tuple(jnp.clip(u, -env.action_limit, env.action_limit) for u in us)
        ws = _gaussian(process_key, index, process) if disturbed else None
        xs_next, fs_next, reward, terminated = step_components(
            env, params, F_A, F_B, xs, f_prev, us, ws, stages_once=stages_once
        )
        fs_next = fs_next if lagged else ()
        if terminates:  # frozen once done; without a termination nothing ends early
            keep = lambda a, b: jnp.where(done, a, b)  # noqa: E731
            xs_next = tuple(map(keep, xs, xs_next))
            fs_next = tuple(map(keep, fs, fs_next))
            if period > 1:  # the episode may end only at the end of a block
                terminated = terminated & ((index + 1) % period == 0)
            valid = ~done
            reward = jnp.where(valid, reward, 0.0)
            done = done | terminated
        else:
            valid = jnp.ones(shape, bool)
        out_of_bounds = [~(jnp.abs(c) < bound) for c in xs_next]  # NaN included
        hit = functools.reduce(jnp.logical_or, out_of_bounds, hit)
        ys_next = measure(xs_next, index + 1) if sensed else xs_next
        carry = (xs_next, fs_next, ys_next if sensed else (), done, memory)
        if summed is not None:
            sums = summed.add(sums, ys, us, ys_next, valid)
        carry = (*carry, total + reward, hit, sums)
        return carry, record(ys, us, ys_next, reward, valid)

    shape = jnp.shape(xs[0])
    false = jnp.zeros(shape, bool)
    fs = tuple(jnp.zeros_like(x) for x in xs) if lagged else ()
    ys = measure(xs, 0) if sensed else ()
    sums = () if summed is None else summed.zeros(shape)
    init = (xs, fs, ys, false, memory, jnp.zeros(shape, jnp.float32), false, sums)
    steps = -(-env.episode_length // period) * period
    unroll = UNROLL.get(env.integrator, 1)
    return jax.lax.scan(one_step, init, jnp.arange(steps), unroll=unroll)


def _scan_episode(
    env, policy, policy_params, params, fault, x0, clip, record, key, summed=None
):
    """One episode (``x0: (n,)``) through :func:`_episode_loop`; ``vmap`` it.

    A plain policy marked :func:`batch_last` takes :func:`_batch_last_episode`, which
    lays the batch out the other way round under ``vmap`` (noise-free presets only).

    Raises:
        ValueError: for a preset with noise and no ``key``.
    """
    if env.noisy and key is None:
        raise ValueError(
            f"the {env.preset.name!r} preset has noise: pass key= (one per episode, "
            "jaxtransfer.rollout.noise_keys)"
        )
    key = key if env.noisy else None
    if getattr(policy, "batch_last", False) and params is None and key is None:
        episode = _batch_last_episode(env, policy, clip, record, summed)
        return episode(policy_params, fault, x0)
    policy = as_stateful(policy)
    params = env.system.nominal_params if params is None else params
    start = reset(env, x0)

    def act(memory, xs, fs):
        x = join(xs)
        f_prev = jnp.zeros_like(x) if fs is None else join(fs)
        u, memory = policy.act(policy_params, memory, EnvState(x=x, f_prev=f_prev))
        return split(u), memory

    memory = policy.init(policy_params, start)
    F_A, F_B = fault_entries(fault)
    xs = split(start.x)
    return _episode_loop(
        env, act, memory, params, F_A, F_B, xs, policy.period, clip, record, key, summed
    )


def batch_last(policy: Policy) -> Policy:
    """Mark a plain policy as elementwise in the state and params (e.g. ``u = -K x``):
    under ``vmap`` the rollouts then lay the batch out with its axes last.

    ``vmap`` puts its axis first, so an episode ``vmap``-ped over episodes, then over
    policies, then over faults carries every state component as an ``(F, P, E)``
    array: XLA's loops over a step run innermost over the 10 episodes, with the
    fault's entries broadcast along them, and ran 3-5x slower than over the faults
    (``benchmarks/soa_rollout.py``). For a marked policy the episode is a
    :func:`jax.custom_batching.custom_vmap` whose rule moves each ``vmap`` axis to the
    end instead: the loop runs on ``(E, P, F)`` arrays, faults innermost and
    contiguous, with the policy ``vmap``-ped over the trailing axes inside it (for an
    elementwise policy that costs nothing). The arithmetic is the ordinary path's, in
    the same order (XLA may contract a different set of multiply-adds into FMAs, so
    the two agree to float32 round-off). Returns ``policy`` itself, marked. (``custom_vmap`` has no reverse-mode
    derivative: do not ``grad`` through such a rollout.)
    """
    policy.batch_last = True
    return policy


def _move_last(x, batched):
    """A leaf with this ``vmap`` level's axis last (size 1 where it is not batched)."""
    x = jnp.asarray(x)
    return jnp.moveaxis(x, 0, -1) if batched else x[..., None]


@functools.cache
def _batch_last_episode(env, policy, clip, record, summed, levels=()):
    """The episode of a :func:`batch_last` policy with ``levels`` ``vmap`` axes laid
    out last: a ``custom_vmap`` of ``(policy_params, fault, x0)``.

    Every leaf carries one trailing axis per level (innermost ``vmap`` first, size 1
    where the leaf is not batched there); ``levels[i]`` holds the leaves' batched
    flags at level ``i``. The rule of level ``k`` moves its axis last and calls the
    same function with ``k + 1`` levels.
    """
    count = len(levels)

    def episode(policy_params, fault, x0):
        leaves, tree = jax.tree.flatten(policy_params)
        # The policy sees its own shapes: squeeze the unbatched levels' axes, then map
        # the trailing axes one level at a time (the last axis is the outermost level).
        positions = range(len(leaves))
        squeezed = [
            jnp.squeeze(
                leaf, tuple(-count + i for i in range(count) if not levels[i][j])
            )
            for j, leaf in zip(positions, leaves, strict=True)
        ]
        params_in = jax.tree.unflatten(tree, squeezed)
        call = policy
        for level in levels:
            axes = jax.tree.unflatten(
                tree, [-1 if b else None for b in level[: len(leaves)]]
            )
            call = jax.vmap(call, in_axes=(axes, -1), out_axes=-1)
        shape = jnp.broadcast_shapes(
            *(
                jnp.shape(a)[a.ndim - count :]
                for a in jax.tree.leaves((policy_params, fault, x0))
            )
        )

        def act(memory, xs, fs):
            del fs
            u = call(params_in, jnp.stack(xs, 0))
            return tuple(u[j] for j in range(u.shape[0])), memory

        x0 = jnp.asarray(x0, jnp.float32)
        n = x0.shape[0]
        xs = tuple(jnp.broadcast_to(x0[i], shape) for i in range(n))
        entries = lambda F: tuple(tuple(F[i, j] for j in range(n)) for i in range(n))  # noqa: E731
        F_A, F_B = entries(fault.F_A), entries(fault.F_B)
        params = env.system.nominal_params
        return _episode_loop(
            env, act, (), params, F_A, F_B, xs, 1, clip, record, summed=summed
        )

    batched = jax.custom_batching.custom_vmap(episode)

    @batched.def_vmap
    def rule(axis_size, in_batched, policy_params, fault, x0):
        leaves, tree = jax.tree.flatten((policy_params, fault, x0))
        flags = tuple(jax.tree.leaves(in_batched))
        moved = tree.unflatten(map(_move_last, leaves, flags))
        deeper = _batch_last_episode(
            env, policy, clip, record, summed, (*levels, flags)
        )
        out = deeper(*moved)
        out = jax.tree.map(lambda y: jnp.moveaxis(y, -1, 0), out)
        return out, jax.tree.map(lambda _: True, out)

    return batched


def _record_steps(xs, us, xs_next, reward, valid):
    return xs, us, xs_next, reward, valid


def _record_nothing(*_):
    return None


def rollout(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
    key: jax.Array | None = None,
) -> Trajectory:
    """Run one episode of ``policy`` on the faulted system from ``x0: (n,)``.

    After the episode ends the state is frozen and rewards are masked to zero, so the
    scan has a static length and the return is ``trajectory.reward.sum()``. Under a
    preset with noise, ``key`` is the episode's noise key (:func:`noise_keys`) and
    ``x``, ``x_next`` are the measured states, what a controller would record.
    """

    _, (xs, us, xs_next, reward, valid) = _scan_episode(
        env, policy, policy_params, params, fault, x0, clip, _record_steps, key
    )
    return Trajectory(join(xs), join(us), join(xs_next), reward, valid)


def rollout_with_sum(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0: jax.Array,
    summed: StepSum,
    params: Params | None = None,
    *,
    clip: bool = True,
    key: jax.Array | None = None,
) -> tuple[Trajectory, Any]:
    """``(trajectory, sum)``: :func:`rollout`'s episode, and ``summed`` added over its
    steps in the scan's carry. Where only the sum is used, XLA drops the recorded
    trajectory, and nothing of ``(T, ...)`` is written."""
    carry, (xs, us, xs_next, reward, valid) = _scan_episode(
        env, policy, policy_params, params, fault, x0, clip, _record_steps, key, summed
    )
    return Trajectory(join(xs), join(us), join(xs_next), reward, valid), carry[-1]


# Deliberately the same arguments as rollout(): the two public ways to run an episode,
# one keeping the trajectory and one only its return.
def episode_return(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
    key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """``(return, diverged)`` of one episode, accumulated in the scan's carry.

    The same episode as :func:`rollout`, without materialising the ``(T, ...)``
    trajectory: what evaluation over thousands of faults needs. ``diverged`` says the
    state hit ``env.state_bound`` (an unstable closed loop) or became NaN.
    """
    (*_, total, hit, _), _ = _scan_episode(
        env, policy, policy_params, params, fault, x0, clip, _record_nothing, key
    )
    return total, hit


def flatten_episodes(trajectories: Trajectory):
    """Rows for identification from ``(E, T, ...)`` episodes: ``(x, u, x_next, valid)``
    of shapes ``(E T, n)``, ``(E T, m)``, ``(E T, n)``, ``(E T,)``."""
    rows = lambda a: a.reshape((-1, *a.shape[2:]))  # noqa: E731
    t = trajectories
    return rows(t.x), rows(t.u), rows(t.x_next), rows(t.valid)


def diverged(env: Env, trajectory: Trajectory) -> jax.Array:
    """Whether the episode hit ``env.state_bound`` (an unstable closed loop) or left
    the numbers (a NaN state). Bool."""
    return jnp.any(~(jnp.abs(trajectory.x_next) < env.state_bound))


def episode_returns(
    env: Env,
    policy: AnyPolicy,
    policy_params: PolicyParams,
    fault: Fault,
    x0s: jax.Array,
    params: Params | None = None,
    *,
    clip: bool = True,
    keys: jax.Array | None = None,
) -> jax.Array:
    """Undiscounted returns ``(N,)`` of episodes from each of ``x0s: (N, n)``
    (``keys: (N,)``, one per episode, under a preset with noise)."""
    run = lambda x0, key: episode_return(  # noqa: E731
        env, policy, policy_params, fault, x0, params, clip=clip, key=key
    )
    return jax.vmap(run)(x0s, keys)[0]


evaluate = jax.jit(episode_returns, static_argnums=(0, 1), static_argnames=("clip",))
"""Jitted :func:`episode_returns`; ``vmap`` it over a batch of faults for sweeps."""


NOISE_STREAMS = {"evaluation": 0, "buffer": 1, "source": 2, "forecast": 3, "refine": 4}
"""The noise streams of a sweep: each set of episodes draws from its own."""


def episode_keys(
    seed: int, stream: int, count: int, index: jax.Array | int = 0
) -> jax.Array:
    """``(count,)`` keys of fault ``index``'s episodes in key stream ``stream``:
    episode ``e``'s is ``fold_in(fold_in(fold_in(key(seed), stream), index), e)``."""
    base = jax.random.fold_in(jax.random.key(seed), stream)
    base = jax.random.fold_in(base, index)
    return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.arange(count))


def noise_keys(
    env: Env, seed: int, stream: str, count: int, index: jax.Array | int = 0
) -> jax.Array | None:
    """``(count,)`` episode noise keys of ``stream`` for fault ``index`` (``None`` for a
    noise-free preset, which needs none).

    Episode ``e`` of fault ``i`` gets ``fold_in(fold_in(fold_in(key(seed), 100 + s),
    i), e)`` with ``s = NOISE_STREAMS[stream]``, apart from the streams of the faults,
    the initial states and PPO (``fold_in`` 0 to 4). Every policy evaluated on the same fault and episode meets the
    same noise, so their returns compare paired.
    """
    if not env.noisy:
        return None
    return episode_keys(seed, 100 + NOISE_STREAMS[stream], count, index)

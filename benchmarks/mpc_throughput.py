"""MPC throughput: episodes per second of ``jit(vmap)`` over faults vs a NumPy loop.

For each system, ``--faults`` diagonal faults (``jaxtransfer.faults``) each run one
MPC episode planned on its own target model (the ``pi_mpc`` row) from its own initial
state. Ours: ``jax.jit(jax.vmap(episode))`` compiled once (``compile_s``), then timed
``--repeats`` times with ``jax.block_until_ready`` (median). Baseline: the same
algorithm (box-constrained iLQR with the same model state, cost, line search,
best-plan rule and execution mode) in NumPy, looped per fault, timed on
``--numpy-faults`` faults and extrapolated per episode. NumPy has no ``jacfwd``, so
its Jacobians are central differences in float64; ``numpy_vs_jax_return_rel`` is the
largest relative difference of its returns from ours on those faults. The loop stops
early (converged plans, the first accepted step size, a fallen cartpole) where the
batched program does the fixed worst-case work, so the ratio favours NumPy there.

    python benchmarks/mpc_throughput.py --faults 4096 --numpy-faults 3 --repeats 1 \
        --out results/benchmarks/mpc_throughput.json
"""

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np

from jaxtransfer import faults as fault_families
from jaxtransfer import make
from jaxtransfer._io import write_atomic
from jaxtransfer.control.ilqr import BEST_COST_EPS, CONVERGENCE_EPS, NOT_IMPROVED_LIMIT
from jaxtransfer.control.mpc import cost_matrix, mpc_config, mpc_returns
from jaxtransfer.env import initial_states
from jaxtransfer.systems import NAMES

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, provenance  # noqa: E402

# ---------------------------------------------------------------------------------
# The baseline: the four systems and the planner in NumPy (float64).


def _fields(name: str, p):
    """``(drift(x) -> (n,), input_field(x) -> (n, m))`` of system ``name``."""
    if name == "temperature":
        return (lambda x: p.a * x), (lambda x: np.array([[p.b]]))
    if name == "spring_mass":
        return (
            lambda x: np.array([x[1], -(p.k * x[0] + p.k_f * x[1]) / p.m]),
            lambda x: np.array([[0.0], [1.0 / p.m]]),
        )
    if name == "pendulum":
        inertia = p.m * p.l**2
        return (
            lambda x: np.array(
                [x[1], -(p.g / p.l) * np.sin(x[0]) - p.k_f * x[1] / inertia]
            ),
            lambda x: np.array([[0.0], [1.0 / inertia]]),
        )

    def drift(x):
        theta, omega, v = x[0], x[1], x[3]
        den = p.m_c + p.m_p - p.m_p * np.cos(theta) ** 2
        push = p.m_p * np.sin(theta) * (p.g * np.cos(theta) - p.l * omega**2)
        omega_dot = (
            (p.g / p.l) * np.sin(theta)
            - p.k_f * omega / (p.m_p * p.l**2)
            + np.cos(theta) * push / (p.l * den)
        )
        return np.array([omega, omega_dot, v, push / den])

    def input_field(x):
        den = p.m_c + p.m_p - p.m_p * np.cos(x[0]) ** 2
        return np.array([[0.0], [np.cos(x[0]) / (p.l * den)], [0.0], [1.0 / den]])

    return drift, input_field


class NumpyEnv:
    """``jaxtransfer.env.step`` of one env and fault, on ``z = [x, f_prev]``."""

    def __init__(self, env, F_A, F_B):
        self.env, self.F_A, self.F_B = env, np.asarray(F_A), np.asarray(F_B)
        self.drift, self.input_field = _fields(env.name, env.system.nominal_params)
        self.n = env.system.state_dim
        self.lagged = env.integrator == "lagged_trapezoid"
        self.Q = np.asarray(env.Q, np.float64)

    def field(self, x, u):
        return self.F_A @ self.drift(x) + self.F_B @ (self.input_field(x) @ u)

    def wrap(self, x):
        i = self.env.system.angle_index
        if i is None:
            return x
        x = x.copy()
        if self.env.angle_wrap == "signed_mod_2pi":
            x[i] = np.sign(x[i]) * np.mod(np.abs(x[i]), 2 * np.pi)
        else:
            x[i] = np.mod(x[i] + np.pi, 2 * np.pi) - np.pi
        return x

    def step(self, z, u):
        """``(z_next, reward, terminated)``."""
        env, dt, n = self.env, self.env.dt, self.n
        x = z[:n]
        if self.lagged:
            f = self.field(x, u)
            x_next, f_prev = x + 0.5 * dt * (z[n:] + f), f
        else:
            k1 = self.field(x, u)
            k2 = self.field(x + 0.5 * dt * k1, u)
            k3 = self.field(x + 0.5 * dt * k2, u)
            k4 = self.field(x + dt * k3, u)
            x_next, f_prev = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None
        x_next = np.clip(x_next, -env.state_bound, env.state_bound)
        wrap_first = env.angle_wrap != "signed_mod_2pi"
        x_next = self.wrap(x_next) if wrap_first else x_next
        reward = 1.0 if env.reward == "alive" else -float(x_next @ self.Q @ x_next)
        x_next = x_next if wrap_first else self.wrap(x_next)
        terminated = any(abs(x_next[i]) > b for i, b in env.termination_bounds)
        z_next = x_next if f_prev is None else np.concatenate([x_next, f_prev])
        return z_next, reward, terminated

    def model(self, z, u):
        return self.step(z, u)[0]


def _cost(C, z, u):
    tau = np.concatenate([z, u], 1)
    return 0.5 * float(np.einsum("ti,ij,tj->", tau, C, tau))


def _jacobian(model, z, u, eps=1e-6):
    """Central differences ``[dz'/dz, dz'/du]``: ``(nz, nz + m)``."""
    point = np.concatenate([z, u])
    nz = len(z)
    columns = []
    for i in range(len(point)):
        step = np.zeros_like(point)
        step[i] = eps
        plus, minus = point + step, point - step
        columns.append(
            (model(plus[:nz], plus[nz:]) - model(minus[:nz], minus[nz:])) / (2 * eps)
        )
    return np.stack(columns, 1)


def numpy_plan(model, C, z0, config, m):
    """The iLQR of :func:`jaxtransfer.control.ilqr.ilqr` for one control, in NumPy."""
    T, limit, nz = config.horizon, config.solver.action_limit, len(z0)
    u = np.zeros((T, m))

    def rollout(u):
        z = [z0]
        for t in range(T - 1):
            z.append(model(z[t], u[t]))
        return np.stack(z)

    best_u, best_cost, stale = u, math.inf, 0
    for index in range(config.solver.iterations):
        z = rollout(u)
        F = [_jacobian(model, z[t], u[t]) for t in range(T - 1)]
        F.append(np.zeros((nz, nz + m)))
        V, v = np.zeros((nz, nz)), np.zeros(nz)
        K, k = [None] * T, [None] * T
        for t in reversed(range(T)):
            tau = np.concatenate([z[t], u[t]])
            Q = C + F[t].T @ V @ F[t]
            q = C @ tau + F[t].T @ v
            Q_xx, Q_xu, Q_ux, Q_uu = Q[:nz, :nz], Q[:nz, nz:], Q[nz:, :nz], Q[nz:, nz:]
            q_x, q_u = q[:nz], q[nz:]
            low, high = -limit - u[t], limit - u[t]
            k[t] = np.clip(-q_u / Q_uu[0, 0], low, high)
            g = Q_uu @ k[t] + q_u
            clamped = ((k[t] <= low) & (g > 0)) | ((k[t] >= high) & (g < 0))
            K[t] = np.where(clamped[:, None], 0.0, -Q_ux / Q_uu[0, 0])
            V = Q_xx + Q_xu @ K[t] + K[t].T @ Q_ux + K[t].T @ Q_uu @ K[t]
            v = q_x + Q_xu @ k[t] + K[t].T @ q_u + K[t].T @ Q_uu @ k[t]
        old = _cost(C, z, u)
        for j in range(config.solver.line_search_steps):
            alpha = config.solver.line_search_decay**j
            z_new, u_new = [z0], []
            for t in range(T):
                du = alpha * k[t] + K[t] @ (z_new[t] - z[t])
                u_new.append(np.clip(u[t] + du, -limit, limit))
                if t < T - 1:
                    z_new.append(model(z_new[t], u_new[t]))
            u_new = np.stack(u_new)
            cost = _cost(C, np.stack(z_new), u_new)
            if j == 0:
                full_step = float(np.linalg.norm(u_new - u))
            if cost <= old:
                break
        improved = index == 0 or cost <= best_cost + BEST_COST_EPS
        stale = 0 if improved and index > 0 else stale + 1
        if improved:
            best_u, best_cost = u_new, cost
        u = u_new
        if full_step < CONVERGENCE_EPS or stale > NOT_IMPROVED_LIMIT:
            break
    return best_u


def _embed(C, n, m):
    """``C`` on ``[x; u]`` embedded in ``[x; f_prev; u]`` (zero on ``f_prev``)."""
    index = np.concatenate([np.arange(n), 2 * n + np.arange(m)])
    out = np.zeros((2 * n + m, 2 * n + m))
    out[np.ix_(index, index)] = C
    return out


def numpy_episode_return(env, config, F_A, F_B, x0) -> float:
    """One ``pi_mpc`` episode (plan on the target model, act on it) in NumPy."""
    plant = NumpyEnv(env, F_A, F_B)
    n, m = env.system.state_dim, env.system.action_dim
    C = np.asarray(cost_matrix(env), np.float64)
    z = np.asarray(x0, np.float64)
    if plant.lagged:
        C, z = _embed(C, n, m), np.concatenate([z, np.zeros(n)])
    total, steps = 0.0, 0
    while steps < env.episode_length:
        start = z
        if plant.lagged and config.f_prev == "zero":
            start = np.concatenate([z[:n], np.zeros(n)])
        actions = numpy_plan(plant.model, C, start, config, m)
        for u in actions if config.mode == "plan" else actions[:1]:
            if config.clip:
                u = np.clip(u, -env.action_limit, env.action_limit)
            z, reward, terminated = plant.step(z, u)
            total, steps = total + reward, steps + 1
            if config.mode == "first" and terminated:
                return total
        # The plan mode reads the end of the episode once per plan, as the authors.
        if terminated:
            return total
    return total


# ---------------------------------------------------------------------------------
# Timing.


class BatchedMPC(NamedTuple):
    """A system's MPC episodes on diagonal faults, compiled: ``compiled(faults, x0s)``
    gives the ``(F,)`` returns of one episode per fault (planning on the true target
    model, the sweep's oracle); ``compile_s`` is its compile time."""

    env: Any
    config: Any
    faults: Any
    x0s: Any
    compiled: Any
    compile_s: float


def mpc_inputs(name, preset, num_faults, seed):
    """``(env, config, faults, x0s)``: ``name``'s env and MPC settings, ``num_faults``
    diagonal faults of ``seed`` and one evaluation start state each."""
    env = make(name, preset)
    faults = fault_families.sample("diagonal", env.system.state_dim, num_faults, seed)
    return env, mpc_config(env), faults, initial_states(env, num_faults, seed)


def plan_actions(env, config):
    """``(fault, x0: (n,)) -> u: (T, m)``: the MPC plan from ``x0`` on the model of
    ``fault`` (one plan of ``pi_mpc``), to ``vmap`` over faults."""
    from jaxtransfer.control.mpc import mpc_model, plan
    from jaxtransfer.env import reset

    def one_plan(fault, x0):
        return plan(env, mpc_model(env, fault), reset(env, x0), config).u

    return one_plan


def batched_mpc(name, preset, num_faults, seed) -> BatchedMPC:
    """:class:`BatchedMPC` of ``name`` on ``num_faults`` diagonal faults of ``seed``."""
    env, config, faults, x0s = mpc_inputs(name, preset, num_faults, seed)

    def episode_return(fault, x0):
        return mpc_returns(env, fault, fault, x0[None], config=config)[0]

    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(episode_return)).lower(faults, x0s).compile()
    return BatchedMPC(env, config, faults, x0s, compiled, time.perf_counter() - start)


def time_system(name, preset, num_faults, numpy_faults, repeats, seed) -> dict:
    """Compile and run times of ``num_faults`` vmapped episodes, and the NumPy loop."""
    env, config, faults, x0s, compiled, compile_s = batched_mpc(
        name, preset, num_faults, seed
    )
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        returns = jax.block_until_ready(compiled(faults, x0s))
        runs.append(time.perf_counter() - start)
    run_s = statistics.median(runs)

    numpy_runs, numpy_returns = [], []
    for i in range(numpy_faults):
        start = time.perf_counter()
        numpy_returns.append(
            numpy_episode_return(env, config, faults.F_A[i], faults.F_B[i], x0s[i])
        )
        numpy_runs.append(time.perf_counter() - start)
    numpy_s = statistics.median(numpy_runs)
    ours = np.asarray(returns[:numpy_faults], np.float64)
    rel = np.abs(np.asarray(numpy_returns) - ours) / np.maximum(np.abs(ours), 1e-9)
    return {
        "system": name,
        "horizon": config.horizon,
        "mode": config.mode,
        "iterations": config.solver.iterations,
        "faults": num_faults,
        "compile_s": round(compile_s, 3),
        "run_s_median": round(run_s, 3),
        "run_s_all": [round(r, 3) for r in runs],
        "episodes_per_s": round(num_faults / run_s, 1),
        "numpy_faults": numpy_faults,
        "numpy_s_per_episode_median": round(numpy_s, 4),
        "numpy_s_per_episode_all": [round(r, 4) for r in numpy_runs],
        "numpy_episodes_per_s": round(1 / numpy_s, 3),
        "speedup": round(numpy_s * num_faults / run_s, 1),
        "numpy_vs_jax_return_rel": float(rel.max()),
        "mean_return": float(np.mean(np.asarray(returns))),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(NAMES), choices=NAMES)
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--numpy-faults", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/mpc_throughput.json")
    )
    args = parser.parse_args(argv)
    if args.faults < 1 or not 1 <= args.numpy_faults <= args.faults:
        parser.error("need --faults >= 1 and 1 <= --numpy-faults <= --faults")
    record = provenance(None if argv is None else [__file__, *argv])
    rows = []
    for name in args.systems:
        rows.append(
            time_system(
                name,
                args.preset,
                args.faults,
                args.numpy_faults,
                args.repeats,
                args.seed,
            )
        )
        row = rows[-1]
        print(
            f"{name:12s} compile {row['compile_s']:7.2f} s | jax "
            f"{row['run_s_median']:8.3f} s = {row['episodes_per_s']:9.1f} ep/s | numpy "
            f"{row['numpy_episodes_per_s']:7.3f} ep/s | x{row['speedup']:.0f}"
            f" | returns rel diff {row['numpy_vs_jax_return_rel']:.1e}",
            flush=True,
        )
    result = record | {
        "benchmark": "mpc_throughput",
        "preset": args.preset,
        "fault_family": "diagonal",
        "row": "pi_mpc (plan on the target model, act on it)",
        "systems": rows,
    }
    write_atomic(args.out, json.dumps(finish(result), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""MPC episodes: ``jit(vmap)`` over faults against NumPy batched over the same faults.

Issue 11's target 5. For each system, ``--faults`` diagonal faults each run one MPC
episode planned on its own target model (the ``pi_mpc`` row: the sweep's oracle) from
its own initial state, with the preset's planner (box-constrained iLQR, ``"exact"``
Jacobians) and execution mode. Three sides, on the same faults and states:

- ``jax``: the library, ``jit(vmap(mpc_returns))`` compiled once (``compile_s``), then
  timed ``--repeats`` times (median);
- ``numpy_batched``: the same algorithm written in NumPy (float64) over all faults at
  once, the way a careful user would batch it: the model's Jacobians in closed form
  (each system's ``df/dx`` and ``dg/dx``, through the integrator: the lagged
  trapezoid's ``[x, f_prev]`` model or RK4's four stages), the Riccati backward pass
  on ``(F, nz, nz)`` stacks with ``einsum``, all line-search step sizes rolled out at
  once, and the iterations of faults that converged frozen by masks (as the JAX
  planner freezes them); every step of the episode advances all faults;
- ``numpy_per_fault_fd``: the second, labelled baseline,
  ``benchmarks/mpc_throughput.py``'s per-fault loop with central finite differences,
  timed on ``--loop-faults`` faults and extrapolated.

Cross-check: the NumPy returns against the library's (median and largest relative
difference; float64 against float32, so the box-constrained plans can part ways where
a constraint is nearly active).

    python benchmarks/mpc_numpy.py --faults 4096 --out results/benchmarks/mpc_numpy.json
"""

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import figure, finish, load, provenance  # noqa: E402

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole")


# ---------------------------------------------------------------------------------
# Closed-form fields and Jacobians, batched: x (F, n), u (F, m), faults (F, n, n).


def fields(name, p, x):
    """``(f(x): (F, n), df/dx: (F, n, n), g(x): (F, n, m), d(g u)/dx`` as a function of
    ``u``: ``(F, n, m, n)``), the system's own formulas."""
    F, n = x.shape
    zero = np.zeros(F)
    if name == "temperature":
        f = p.a * x
        J = np.full((F, 1, 1), p.a)
        g = np.full((F, 1, 1), p.b)
        dg = np.zeros((F, 1, 1, 1))
    elif name == "spring_mass":
        f = np.stack([x[:, 1], -(p.k * x[:, 0] + p.k_f * x[:, 1]) / p.m], 1)
        J = np.broadcast_to(
            np.array([[0.0, 1.0], [-p.k / p.m, -p.k_f / p.m]]), (F, 2, 2)
        )
        g = np.broadcast_to(np.array([[0.0], [1.0 / p.m]]), (F, 2, 1))
        dg = np.zeros((F, 2, 1, 2))
    elif name == "pendulum":
        theta, omega = x[:, 0], x[:, 1]
        inertia = p.m * p.l**2
        f = np.stack([omega, -(p.g / p.l) * np.sin(theta) - p.k_f * omega / inertia], 1)
        J = np.zeros((F, 2, 2))
        J[:, 0, 1] = 1.0
        J[:, 1, 0] = -(p.g / p.l) * np.cos(theta)
        J[:, 1, 1] = -p.k_f / inertia
        g = np.broadcast_to(np.array([[0.0], [1.0 / inertia]]), (F, 2, 1))
        dg = np.zeros((F, 2, 1, 2))
    else:  # the authors' cart-pole, x = [theta, omega, position, velocity]
        theta, omega, v = x[:, 0], x[:, 1], x[:, 3]
        c, s = np.cos(theta), np.sin(theta)
        den = p.m_c + p.m_p - p.m_p * c**2
        d_den = 2 * p.m_p * c * s
        N = p.m_p * s * (p.g * c - p.l * omega**2)
        dN_dtheta = p.m_p * (p.g * (c**2 - s**2) - p.l * omega**2 * c)
        dN_domega = -2 * p.m_p * p.l * s * omega
        omega_dot = (
            (p.g / p.l) * s - p.k_f * omega / (p.m_p * p.l**2) + c * N / (p.l * den)
        )
        f = np.stack([omega, omega_dot, v, N / den], 1)
        J = np.zeros((F, 4, 4))
        J[:, 0, 1] = 1.0
        J[:, 1, 0] = (p.g / p.l) * c + (
            (-s * N + c * dN_dtheta) * den - c * N * d_den
        ) / (p.l * den**2)
        J[:, 1, 1] = -p.k_f / (p.m_p * p.l**2) + c * dN_domega / (p.l * den)
        J[:, 2, 3] = 1.0
        J[:, 3, 0] = (dN_dtheta * den - N * d_den) / den**2
        J[:, 3, 1] = dN_domega / den
        g = np.stack([zero, c / (p.l * den), zero, 1.0 / den], 1)[:, :, None]
        dg = np.zeros((F, 4, 1, 4))
        dg[:, 1, 0, 0] = (-s * den - c * d_den) / (p.l * den**2)
        dg[:, 3, 0, 0] = -d_den / den**2
    return f, J, g, dg


class BatchedModel:
    """The env's step on all faults: ``z = [x, f_prev]`` (lagged trapezoid) or ``x``
    (RK4), float64, with closed-form Jacobians."""

    def __init__(self, env, F_A, F_B):
        self.env, self.name = env, env.system.name
        self.p = env.system.nominal_params
        self.F_A, self.F_B = np.asarray(F_A, np.float64), np.asarray(F_B, np.float64)
        self.n, self.m = env.system.state_dim, env.system.action_dim
        self.lagged = env.integrator == "lagged_trapezoid"
        self.nz = 2 * self.n if self.lagged else self.n
        self.Q = np.asarray(env.Q, np.float64)

    def tiled(self, copies: int) -> "BatchedModel":
        """The same model with every fault repeated ``copies`` times (cached)."""
        cache = self.__dict__.setdefault("_tiled", {})
        if copies not in cache:
            other = object.__new__(BatchedModel)
            other.__dict__.update(self.__dict__)
            other.F_A = np.tile(self.F_A, (copies, 1, 1))
            other.F_B = np.tile(self.F_B, (copies, 1, 1))
            other.__dict__["_tiled"] = {}
            cache[copies] = other
        return cache[copies]

    def field(self, x, u, jacobians=False):
        """``F_A f + F_B g u`` and, with ``jacobians``, its ``d/dx`` and ``d/du``."""
        f, J, g, dg = fields(self.name, self.p, x)
        gu = np.einsum("fij,fj->fi", g, u)
        out = np.einsum("fij,fj->fi", self.F_A, f) + np.einsum(
            "fij,fj->fi", self.F_B, gu
        )
        if not jacobians:
            return out
        dgu = np.einsum("fijk,fj->fik", dg, u)
        J_x = self.F_A @ J + self.F_B @ dgu
        J_u = self.F_B @ g
        return out, J_x, J_u

    def wrap(self, x):
        i = self.env.system.angle_index
        if i is None:
            return x
        x = x.copy()
        if self.env.angle_wrap == "signed_mod_2pi":
            x[:, i] = np.sign(x[:, i]) * np.mod(np.abs(x[:, i]), 2 * np.pi)
        else:
            x[:, i] = np.mod(x[:, i] + np.pi, 2 * np.pi) - np.pi
        return x

    def step(self, z, u, jacobians=False):
        """``z_next`` (and ``dz'/dz: (F, nz, nz)``, ``dz'/du: (F, nz, m)``)."""
        env, n, dt = self.env, self.n, self.env.dt
        x = z[:, :n]
        bound = env.state_bound
        if self.lagged:
            f, J_x, J_u = (
                self.field(x, u, True) if jacobians else (self.field(x, u), 0, 0)
            )
            pre = x + 0.5 * dt * (z[:, n:] + f)
            x_next = self.wrap(np.clip(pre, -bound, bound))
            z_next = np.concatenate([x_next, f], 1)
            if not jacobians:
                return z_next
            inside = (np.abs(pre) < bound)[:, :, None]
            eye = np.eye(n)
            Fz = np.zeros((len(z), 2 * n, 2 * n))
            Fz[:, :n, :n] = inside * (eye + 0.5 * dt * J_x)
            Fz[:, :n, n:] = inside * (0.5 * dt * eye)
            Fz[:, n:, :n] = J_x
            Fu = np.concatenate([inside * (0.5 * dt * J_u), J_u], 1)
            return z_next, Fz, Fu
        h = dt
        stages, points = [], [x]
        for scale in (0.5, 0.5, 1.0, None):
            k = self.field(points[-1], u, jacobians)
            stages.append(k)
            if scale is not None:
                points.append(x + scale * h * (k[0] if jacobians else k))
        ks = [k[0] for k in stages] if jacobians else stages
        pre = x + (h / 6) * (ks[0] + 2 * ks[1] + 2 * ks[2] + ks[3])
        x_next = self.wrap(np.clip(pre, -bound, bound))
        if not jacobians:
            return x_next
        eye = np.broadcast_to(np.eye(n), (len(z), n, n))
        dk_dx, dk_du = [], []
        for i, (scale, (_, J_x, J_u)) in enumerate(
            zip((0.0, 0.5, 0.5, 1.0), stages, strict=True)
        ):
            if i == 0:
                dk_dx.append(J_x)
                dk_du.append(J_u)
            else:  # k_i = f(x + scale h k_{i-1}, u)
                dk_dx.append(J_x @ (eye + scale * h * dk_dx[-1]))
                dk_du.append(J_u + scale * h * (J_x @ dk_du[-1]))
        inside = (np.abs(pre) < bound)[:, :, None]
        combine = lambda d: d[0] + 2 * d[1] + 2 * d[2] + d[3]  # noqa: E731
        Fz = inside * (eye + (h / 6) * combine(dk_dx))
        Fu = inside * ((h / 6) * combine(dk_du))
        return x_next, Fz, Fu

    def reward(self, x_next):
        if self.env.reward == "alive":
            return np.ones(len(x_next))
        return -np.einsum("fi,ij,fj->f", x_next, self.Q, x_next)


def _cost(C, z, u):
    """``sum_t 0.5 tau^T C tau``: ``(..., T, nz)``, ``(..., T, m)`` -> ``(...)``."""
    tau = np.concatenate([z, u], -1)
    return 0.5 * np.einsum("...ti,ij,...tj->...", tau, C, tau)


def batched_plan(model, C, z0, config):
    """``ilqr`` (``jaxtransfer.control.ilqr``) from ``z0: (F, nz)`` for one control:
    the best ``u: (F, T, 1)``. Every fault runs the same number of iterations; those
    that stopped (converged or stale) are frozen, as in the JAX planner."""
    from jaxtransfer.control.ilqr import (
        BEST_COST_EPS,
        CONVERGENCE_EPS,
        NOT_IMPROVED_LIMIT,
    )

    T, solver = config.horizon, config.solver
    limit, F, nz = solver.action_limit, len(z0), model.nz
    alphas = solver.line_search_decay ** np.arange(solver.line_search_steps)

    def rollout(u):
        z = [z0]
        for t in range(T - 1):
            z.append(model.step(z[t], u[:, t]))
        return np.stack(z, 1)

    u = np.zeros((F, T, 1))
    z = rollout(u)
    cost = _cost(C, z, u)
    best_u, best_cost = u.copy(), np.full(F, np.inf)
    stale, done = np.zeros(F, int), np.zeros(F, bool)
    C_xx, C_ux, C_uu = C[:nz, :nz], C[nz:, :nz], C[nz:, nz:]
    for index in range(solver.iterations):
        Fz, Fu = np.zeros((F, T, nz, nz)), np.zeros((F, T, nz, 1))
        for t in range(T - 1):
            _, Fz[:, t], Fu[:, t] = model.step(z[:, t], u[:, t], jacobians=True)
        V, v = np.zeros((F, nz, nz)), np.zeros((F, nz))
        K, k = np.zeros((F, T, 1, nz)), np.zeros((F, T, 1))
        for t in reversed(range(T)):
            A, B = Fz[:, t], Fu[:, t]
            VA, VB = V @ A, V @ B
            Q_xx = C_xx + np.swapaxes(A, 1, 2) @ VA
            Q_ux = C_ux + np.swapaxes(B, 1, 2) @ VA
            Q_uu = C_uu + np.swapaxes(B, 1, 2) @ VB
            tau = np.concatenate([z[:, t], u[:, t]], 1)
            q = tau @ C.T
            q_x = q[:, :nz] + np.einsum("fji,fj->fi", A, v)
            q_u = q[:, nz:] + np.einsum("fji,fj->fi", B, v)
            H = Q_uu[:, 0, 0]
            low, high = -limit - u[:, t, 0], limit - u[:, t, 0]
            k_t = np.clip(-q_u[:, 0] / H, low, high)
            grad = H * k_t + q_u[:, 0]
            clamped = ((k_t <= low) & (grad > 0)) | ((k_t >= high) & (grad < 0))
            K_t = np.where(clamped[:, None, None], 0.0, -Q_ux / H[:, None, None])
            Q_xu = np.swapaxes(Q_ux, 1, 2)
            K_T = np.swapaxes(K_t, 1, 2)
            V = Q_xx + Q_xu @ K_t + K_T @ Q_ux + K_T @ Q_uu @ K_t
            k_col = k_t[:, None, None]
            v = (
                q_x
                + (Q_xu @ k_col)[:, :, 0]
                + (K_T @ q_u[:, :, None])[:, :, 0]
                + (K_T @ Q_uu @ k_col)[:, :, 0]
            )
            K[:, t], k[:, t, 0] = K_t, k_t
        # All step sizes at once: (S, F, ...).
        S = len(alphas)
        z_new = np.empty((S, F, T, nz))
        u_new = np.empty((S, F, T, 1))
        z_new[:, :, 0] = z0
        for t in range(T):
            dz = z_new[:, :, t] - z[None, :, t]
            du = alphas[:, None] * k[None, :, t, 0] + np.einsum(
                "fj,sfj->sf", K[:, t, 0], dz
            )
            u_new[:, :, t, 0] = np.clip(u[None, :, t, 0] + du, -limit, limit)
            if t < T - 1:  # one batched model call for every step size and fault
                z_new[:, :, t + 1] = (
                    model.tiled(S)
                    .step(
                        z_new[:, :, t].reshape(S * F, nz),
                        u_new[:, :, t].reshape(S * F, 1),
                    )
                    .reshape(S, F, nz)
                )
        costs = _cost(C, z_new, u_new)  # (S, F)
        accepted = costs <= cost[None]
        pick = np.where(accepted.any(0), accepted.argmax(0), S - 1)
        lanes = np.arange(F)
        u_pick, z_pick, c_pick = (
            u_new[pick, lanes],
            z_new[pick, lanes],
            costs[pick, lanes],
        )
        full_step = np.sqrt(np.sum((u_new[0] - u) ** 2, axis=(1, 2)))
        improved = (index == 0) | (c_pick <= best_cost + BEST_COST_EPS)
        new_stale = np.where(improved & (index > 0), 0, stale + 1)
        keep = ~done
        best_u = np.where((keep & improved)[:, None, None], u_pick, best_u)
        best_cost = np.where(keep & improved, c_pick, best_cost)
        u = np.where(keep[:, None, None], u_pick, u)
        z = np.where(keep[:, None, None], z_pick, z)
        cost = np.where(keep, c_pick, cost)
        stale = np.where(keep, new_stale, stale)
        done = done | (
            keep & ((full_step < CONVERGENCE_EPS) | (new_stale > NOT_IMPROVED_LIMIT))
        )
        if done.all():
            break
    return best_u


def numpy_episodes(env, config, F_A, F_B, x0s):
    """``pi_mpc`` episodes (plan on the target model, act on it) on every fault:
    ``returns: (F,)``, float64."""
    from jaxtransfer.control.mpc import cost_matrix

    model = BatchedModel(env, F_A, F_B)
    n, m, nz = model.n, model.m, model.nz
    C = np.asarray(cost_matrix(env), np.float64)
    if model.lagged:  # C on [x; u] inside [x; f_prev; u]
        index = np.concatenate([np.arange(n), 2 * n + np.arange(m)])
        full = np.zeros((nz + m, nz + m))
        full[np.ix_(index, index)] = C
        C = full
    z = np.asarray(x0s, np.float64)
    if model.lagged:
        z = np.concatenate([z, np.zeros_like(z)], 1)
    F = len(z)
    total, done = np.zeros(F), np.zeros(F, bool)
    T = config.horizon
    period = T if config.mode == "plan" else 1
    steps = -(-env.episode_length // period) * period
    t = 0
    while t < steps and not done.all():
        start = z.copy()
        if model.lagged and config.f_prev == "zero":
            start[:, n:] = 0.0
        plan = batched_plan(model, C, start, config)
        for j in range(period):
            u = plan[:, j]
            if config.clip:
                u = np.clip(u, -env.action_limit, env.action_limit)
            z_next = model.step(z, u)
            reward = model.reward(z_next[:, :n])
            total += np.where(done, 0.0, reward)
            terminated = np.zeros(F, bool)
            for i, bound in env.termination_bounds:
                terminated |= np.abs(z_next[:, i]) > bound
            z = np.where(done[:, None], z, z_next)
            t += 1
            if j == period - 1 or period == 1:
                done |= terminated
    return total


def plan_profile(env, config, batch, x0s) -> dict:
    """Where a plan's time goes in the library: one plan from every initial state,
    against the model calls it makes (its line-search trials, ``iterations x steps x
    (T - 1)`` steps of :func:`jaxtransfer.env.step`, and its ``iterations x (T - 1)``
    Jacobians by ``jax.jacfwd``), each ``jit(vmap)``-ed over the faults."""
    import jax
    import jax.numpy as jnp
    import mpc_throughput

    from jaxtransfer.env import reset, step

    T, solver = config.horizon, config.solver
    calls = solver.iterations * solver.line_search_steps * (T - 1)
    u = jnp.full((env.system.action_dim,), 0.1, jnp.float32)
    params = env.system.nominal_params

    one_plan = mpc_throughput.plan_actions(env, config)

    def trial_steps(fault, x0):
        def body(state, _):
            return step(env, params, fault, state, u)[0], None

        return jax.lax.scan(body, reset(env, x0), length=calls)[0].x

    def jacobians(fault, x0):
        def field(x):
            state = reset(env, x)
            return step(env, params, fault, state, u)[0].x

        xs = jnp.broadcast_to(x0, (solver.iterations * (T - 1), x0.shape[0]))
        return jax.vmap(jax.jacfwd(field))(xs)

    out = {
        "model_calls_per_plan": calls,
        "jacobians_per_plan": solver.iterations * (T - 1),
    }
    for label, fn in (
        ("plan", one_plan),
        ("trial_steps", trial_steps),
        ("jacobians", jacobians),
    ):
        compiled = jax.jit(jax.vmap(fn)).lower(batch, x0s).compile()
        jax.block_until_ready(compiled(batch, x0s))
        start = time.perf_counter()
        jax.block_until_ready(compiled(batch, x0s))
        out[f"{label}_s"] = round(time.perf_counter() - start, 4)
    out["model_share_of_a_plan"] = round(
        (out["trial_steps_s"] + out["jacobians_s"]) / out["plan_s"], 3
    )
    return out


def time_system(name, preset, faults, loop_faults, repeats, seed) -> dict:
    import jax

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import mpc_throughput

    load_start = load()
    env, config, batch, x0s, compiled, compile_s = mpc_throughput.batched_mpc(
        name, preset, faults, seed
    )
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        returns = np.asarray(jax.block_until_ready(compiled(batch, x0s)), np.float64)
        runs.append(time.perf_counter() - start)
    jax_s = statistics.median(runs)
    jax_figure = figure(jax_s, load_start, load(), compile_s=round(compile_s, 3))

    load_start = load()
    start = time.perf_counter()
    numpy_returns = numpy_episodes(
        env, config, np.asarray(batch.F_A), np.asarray(batch.F_B), np.asarray(x0s)
    )
    numpy_s = time.perf_counter() - start
    numpy_figure = figure(numpy_s, load_start, load())

    load_start = load()
    loop = []
    for i in range(loop_faults):
        start = time.perf_counter()
        mpc_throughput.numpy_episode_return(
            env, config, batch.F_A[i], batch.F_B[i], x0s[i]
        )
        loop.append(time.perf_counter() - start)
    loop_s = statistics.median(loop) * faults
    loop_figure = figure(loop_s, load_start, load(), timed_faults=loop_faults)
    loop_figure["label"] = (
        "second baseline: benchmarks/mpc_throughput.py's per-fault loop with finite "
        "differences, timed on --loop-faults faults and extrapolated"
    )
    rel = np.abs(numpy_returns - returns) / np.maximum(np.abs(returns), 1e-9)
    profile = plan_profile(env, config, batch, x0s)
    return {
        "plan_profile": profile,
        "system": name,
        "preset": preset,
        "faults": faults,
        "horizon": config.horizon,
        "mode": config.mode,
        "iterations": config.solver.iterations,
        "jax": jax_figure,
        "numpy_batched": numpy_figure,
        "numpy_per_fault_fd": loop_figure,
        "jax_over_numpy_batched": round(numpy_s / jax_s, 2),
        "jax_over_per_fault_fd": round(loop_s / jax_s, 1),
        "returns_rel_diff_median": float(np.median(rel)),
        "returns_rel_diff_max": float(rel.max()),
        "returns_within_1pct": float(np.mean(rel < 0.01)),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", default=",".join(SYSTEMS))
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument("--faults", type=int, default=4096)
    parser.add_argument("--loop-faults", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/mpc_numpy.json")
    )
    args = parser.parse_args()
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    result = provenance() | {"preset": args.preset, "systems": {}}
    for name in args.systems.split(","):
        row = time_system(
            name, args.preset, args.faults, args.loop_faults, args.repeats, args.seed
        )
        result["systems"][name] = row
        print(
            f"{name}: jax {row['jax']['s']} s, numpy batched {row['numpy_batched']['s']}"
            f" s (x{row['jax_over_numpy_batched']}), per-fault FD x"
            f"{row['jax_over_per_fault_fd']}, returns within 1 % "
            f"{row['returns_within_1pct']:.0%}",
            flush=True,
        )
    finish(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()

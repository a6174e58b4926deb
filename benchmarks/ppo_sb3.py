"""Our PPO against Stable-Baselines3 at the paper's budgets (issue 11, target 8).

One training run per system, the authors' SB3 settings (``sb3_config(system,
"paper")``: the paper preset and each system's full budget), compile included:

- **ours**: ``make_train(config)`` on ``P_s`` from a fresh init, in a fresh child
  process per measurement: **cold** (an empty persistent compilation cache: lower,
  compile and run, timed from the first trace to the trained parameters), then
  **cached** (a second child on the cache the first one filled) and, in that child,
  **warm** (the same compiled function called again).
- **SB3**: ``stable_baselines3.PPO("MlpPolicy", ...)`` with the same settings on a
  gymnasium port of the system in NumPy (the paper preset's integrator, angle wrap,
  reward, termination and state clip; checked against ``jaxtransfer.env.step`` for
  200 random steps before timing), torch on ``--torch-threads`` threads; model
  construction plus ``learn``. ``--sb3-budget-scale s < 1`` trains SB3 on ``s`` of the
  budget and scales its ``learn`` time by ``1/s`` (SB3 has no compile and its cost per
  step is flat; the JSON marks such figures ``"extrapolated"``).

The ratio is SB3's time over ours, per system (target: >= 30x, compile included).

    python benchmarks/ppo_sb3.py --systems temperature spring_mass pendulum cartpole \\
        --out results/benchmarks/ppo_sb3.json
"""

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxtransfer._io import load_average, write_atomic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, provenance  # noqa: E402

SYSTEMS = ("temperature", "spring_mass", "pendulum", "cartpole")


# ---------------------------------------------------------------------------------
# Ours, in a child process.


def child(system: str, cache: str, label: str) -> dict:
    """A cold or cached (``label``: the state of ``cache``) run, then a warm one."""
    import jax

    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    from jaxtransfer import no_fault
    from jaxtransfer.rl import config_networks, make_train, sb3_config

    config = sb3_config(system, "paper")
    params = config_networks(config).init(jax.random.key(0))
    key, fault = jax.random.key(1), no_fault(config.env.system.state_dim)
    start = time.perf_counter()
    compiled = make_train(config).lower(key, fault, params).compile()
    compile_s = time.perf_counter() - start
    result = jax.block_until_ready(compiled(key, fault, params))
    total_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(compiled(key, fault, params))
    warm_s = time.perf_counter() - start
    return {
        "cache": label,
        "env_steps": config.num_updates * config.rollout_size,
        "compile_s": round(compile_s, 3),
        "total_s": round(total_s, 3),
        "warm_s": round(warm_s, 3),
        "final_ep_rew_mean": float(result.metrics.ep_rew_mean[-1]),
    }


def time_ours(system: str) -> dict:
    """Cold, then cached and warm, each in a fresh process."""
    with tempfile.TemporaryDirectory() as cache:
        runs = {}
        for label in ("cold", "cached"):  # the first child fills the cache
            out = subprocess.run(
                [sys.executable, __file__, "--child", system, "--cache", cache]
                + ["--label", label],
                capture_output=True,
                text=True,
                check=True,
            )
            row = json.loads(out.stdout.strip().splitlines()[-1])
            runs[row["cache"]] = row
    return runs


# ---------------------------------------------------------------------------------
# SB3 on a NumPy port.


def numpy_fields(env):
    """``(f(x), g(x))`` of ``env``'s system in NumPy float32 (nominal parameters)."""
    from jaxtransfer import linearize

    name, p = env.system.name, env.system.nominal_params
    if name in ("temperature", "spring_mass"):
        A, B = (np.asarray(M, np.float32) for M in linearize(env.system))
        return (lambda x: A @ x), (lambda x: B)
    if name == "pendulum":
        inertia = np.float32(p.m * p.l**2)

        def drift(x):
            theta, omega = x
            return np.array(
                [omega, -(p.g / p.l) * np.sin(theta) - p.k_f * omega / inertia],
                np.float32,
            )

        return drift, (lambda x: np.array([[0.0], [1.0 / inertia]], np.float32))
    if name == "cartpole":

        def den(theta):
            return p.m_c + p.m_p - p.m_p * np.cos(theta) ** 2

        def drift(x):
            theta, omega, _, v = x
            push = p.m_p * np.sin(theta) * (p.g * np.cos(theta) - p.l * omega**2)
            omega_dot = (
                (p.g / p.l) * np.sin(theta)
                - p.k_f * omega / (p.m_p * p.l**2)
                + np.cos(theta) * push / (p.l * den(theta))
            )
            return np.array([omega, omega_dot, v, push / den(theta)], np.float32)

        def field(x):
            d = den(x[0])
            return np.array([[0.0], [np.cos(x[0]) / (p.l * d)], [0.0], [1.0 / d]])

        return drift, (lambda x: field(x).astype(np.float32))
    raise ValueError(f"no NumPy port of {name!r}")


def make_gym_env(config):
    """A gymnasium env of the system under the paper preset's rules, in NumPy."""
    import gymnasium

    env = config.env
    if env.integrator != "lagged_trapezoid" or env.angle_wrap != "signed_mod_2pi":
        raise ValueError("the port follows the paper preset only")
    drift, field = numpy_fields(env)
    Q = np.asarray(env.Q, np.float32)
    low = np.asarray(env.x0_low, np.float32)
    high = np.asarray(env.x0_high, np.float32)
    dt, limit, bound = np.float32(env.dt), env.action_limit, env.state_bound
    n, m, angle = env.system.state_dim, env.system.action_dim, env.system.angle_index

    class SystemEnv(gymnasium.Env):
        """The paper preset's step: lagged trapezoid, clip, reward, wrap, bounds."""

        def __init__(self):
            self.observation_space = gymnasium.spaces.Box(
                -bound, bound, (n,), np.float32
            )
            self.action_space = gymnasium.spaces.Box(-limit, limit, (m,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.x = self.np_random.uniform(low, high).astype(np.float32)
            self.f_prev, self.t = np.zeros(n, np.float32), 0
            return self.x.copy(), {}

        def step(self, action):
            u = np.clip(np.asarray(action, np.float32), -limit, limit)
            f = (drift(self.x) + field(self.x) @ u).astype(np.float32)
            x = np.clip(self.x + 0.5 * dt * (self.f_prev + f), -bound, bound)
            self.f_prev = f
            reward = 1.0 if env.reward == "alive" else -float(x @ Q @ x)
            if angle is not None:  # signed_mod_2pi, after the reward
                x[angle] = np.sign(x[angle]) * np.mod(abs(x[angle]), 2 * np.pi)
            self.x = x.astype(np.float32)
            self.t += 1
            failed = any(abs(self.x[i]) > b for i, b in env.termination_bounds)
            # The authors' envs had no TimeLimit: the fixed end is terminal too.
            return (
                self.x.copy(),
                reward,
                failed or self.t >= env.episode_length,
                False,
                {},
            )

    return SystemEnv()


def check_port(config, steps: int = 200) -> float:
    """Largest deviation of the port from ``jaxtransfer.env.step`` (raises if > 1e-4)."""
    import jax.numpy as jnp

    from jaxtransfer import no_fault
    from jaxtransfer.env import reset, step

    env, gym_env = config.env, make_gym_env(config)
    x0, _ = gym_env.reset(seed=0)
    state = reset(env, jnp.asarray(x0))
    fault = no_fault(env.system.state_dim)
    worst = 0.0
    rng = np.random.default_rng(0)
    for _ in range(steps):
        u = rng.uniform(-1, 1, env.system.action_dim).astype(np.float32)
        x, reward, done, _, _ = gym_env.step(u)
        state, ref_reward, _ = step(env, env.system.nominal_params, fault, state, u)
        np.testing.assert_allclose(x, state.x, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(reward, ref_reward, rtol=1e-4, atol=1e-5)
        worst = max(worst, float(np.abs(x - np.asarray(state.x)).max()))
        if done:
            x0, _ = gym_env.reset()
            state = reset(env, jnp.asarray(x0))
    return worst


def time_sb3(config, scale: float, torch_threads: int) -> dict | str:
    """Model construction plus ``learn`` on ``scale`` of the budget."""
    if not all(
        importlib.util.find_spec(m) for m in ("stable_baselines3", "torch", "gymnasium")
    ):
        return "not installed"
    import stable_baselines3
    import torch

    torch.set_num_threads(torch_threads)
    steps = config.num_updates * config.rollout_size
    run_steps = max(
        config.n_steps, config.n_steps * round(steps * scale / config.n_steps)
    )
    deviation = check_port(config)
    start = time.perf_counter()
    model = stable_baselines3.PPO(
        "MlpPolicy",
        make_gym_env(config),
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        seed=0,
        device="cpu",
    )
    construct_s = time.perf_counter() - start
    start = time.perf_counter()
    model.learn(total_timesteps=run_steps)
    run_s = time.perf_counter() - start
    return {
        "env_steps_run": run_steps,
        "construct_s": round(construct_s, 2),
        "learn_s": round(run_s, 2),
        "full_budget_s": round(construct_s + run_s * steps / run_steps, 1),
        "extrapolated": run_steps < steps,
        "env_steps_per_s": round(run_steps / run_s, 1),
        "port_max_deviation": deviation,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    parser.add_argument(
        "--sb3-budget-scale",
        type=float,
        default=1.0,
        help="SB3 trains on this fraction of the budget, its time scaled up (1: the "
        "full budget, no extrapolation)",
    )
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--cache", help=argparse.SUPPRESS)
    parser.add_argument("--label", help=argparse.SUPPRESS)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/ppo_sb3.json")
    )
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.cache, args.label)))
        return 0
    if not 0 < args.sb3_budget_scale <= 1:
        parser.error("--sb3-budget-scale must be in (0, 1]")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    record = provenance(None if argv is None else [__file__, *argv])
    from jaxtransfer.rl import sb3_config

    rows = {}
    for system in args.systems:
        config = sb3_config(system, "paper")
        load_start = load_average()
        ours = time_ours(system)
        sb3 = time_sb3(config, args.sb3_budget_scale, args.torch_threads)
        row = {
            "env_steps": config.num_updates * config.rollout_size,
            "ours": ours,
            "sb3": sb3,
            "loadavg_start": load_start,
            "loadavg_end": load_average(),
        }
        row["loaded"] = any(
            v[:1] and v[0] > LOADED for v in (load_start, row["loadavg_end"])
        )
        if isinstance(sb3, dict):
            sb3_s = sb3["full_budget_s"]
            row["ratio_cold"] = round(sb3_s / ours["cold"]["total_s"], 1)
            row["ratio_cached"] = round(sb3_s / ours["cached"]["total_s"], 1)
            row["ratio_warm"] = round(sb3_s / ours["cached"]["warm_s"], 1)
        rows[system] = row
        print(system, json.dumps({k: v for k, v in row.items() if "ratio" in k}))
    result = {
        "benchmark": "ppo_sb3",
        "target": "issue 11 target 8: SB3 time / ours >= 30, compile included, one "
        "run per system at the paper's budget",
        "preset": "paper",
        "systems": rows,
        "min_ratio_cold": min(
            (r["ratio_cold"] for r in rows.values() if "ratio_cold" in r),
            default=math.nan,
        ),
    }
    write_atomic(args.out, json.dumps(finish(record | result), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

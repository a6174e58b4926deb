"""PPO training throughput against its peers: ours, Stable-Baselines3 and brax.

All three train PPO on the same system (temperature or spring-mass, source dynamics)
with the authors' SB3 settings (``sb3_config``) on a reduced budget, in one process:

- **ours**: ``jax.jit(jax.vmap(make_train(config)))`` over 1 and 5 seeds; compile
  timed apart (``compile_s``), then the median of ``--repeats`` calls.
- **SB3**: ``stable_baselines3.PPO`` (torch, CPU) on the library's gymnasium adapter
  (``jaxtransfer.adapters.gymnasium``, one jitted ``env.step`` per call), as an SB3
  user would train. One timed ``learn`` call; ``"not installed"`` without
  ``stable_baselines3``/``gymnasium``. The adapter's own rate is measured alone
  (``adapter_env_steps_per_s``) and ``env_share_of_run`` is the share of SB3's time
  it accounts for, so the ratio can be read without it (``ppo_sb3.py`` gives SB3 a
  NumPy port of the paper preset instead, the cheapest env it could have).
- **brax**: ``brax.training.agents.ppo.train`` on ``jaxtransfer.adapters.brax``
  with ``ppo_kwargs(config, num_envs)`` (the same rollout and minibatch sizes), at
  ``num_envs = 1`` and a vectorised setting. brax's ``training/sps`` of each
  training epoch: the first includes compilation, the median of the rest is
  reported. ``"not installed"`` without brax. Against each brax setting ours runs
  with the same ``num_envs`` (``PPOConfig.num_envs``: ``n_steps / num_envs`` steps of
  each env per update, the same transitions per update), one seed, in
  ``ours_num_envs`` (issue 11, target 9: ours / brax >= 1.5 at 1 and 50 envs), each
  with its ``update_breakdown`` (below), what bounds the ratio.

It also counts the FLOPs of our PPO update (XLA ``cost_analysis`` of one SGD step,
one environment step and the GAE pass, which count loop bodies once, so the pieces
are multiplied out by hand; plus a by-hand count of the MLP products) and compares
the achieved rate with a 512x512 float32 matmul measured here; and it probes why
vmapping seeds barely speeds ours up: the SGD and the rest of an update timed apart
at 1 and 5 seeds (``update_breakdown``), and in subprocesses ours pinned to one
core, with XLA's intra-op threading off, and 4 seeds sharded over two XLA host
devices (``PROBES``). SB3's torch runs on
``--torch-threads`` (default 1: beside another busy process, 2 threads ran 10x
slower).

    python benchmarks/ppo_peers.py --system temperature --timesteps 20000 \
        --out results/benchmarks/ppo_peers.json
"""

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import no_fault
from jaxtransfer._io import write_atomic
from jaxtransfer.env import reset
from jaxtransfer.rl import config_networks, make_train, sb3_config
from jaxtransfer.rl.ppo import (
    EPISODE_WINDOW,
    EpisodeStats,
    RolloutCarry,
    make_env_step,
    make_optimizer,
    make_sgd_step,
)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, provenance  # noqa: E402

LINEAR_SYSTEMS = ("temperature", "spring_mass")


def _median_time(fn, repeats: int) -> tuple[float, list[float]]:
    """Median wall time of ``repeats`` calls of ``fn`` (blocked until ready)."""
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(time.perf_counter() - start)
    return statistics.median(runs), runs


def _flops(compiled) -> float:
    """XLA's FLOP count of a compiled function (loop bodies counted once)."""
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):  # older jax: one dict per computation
        analysis = analysis[0]
    return float(analysis["flops"])


def matmul_rate(size: int = 512, repeats: int = 50) -> dict:
    """GFLOP/s of a jitted ``size x size`` float32 matmul (``2 size^3`` FLOPs)."""
    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    matmul = jax.jit(jnp.matmul).lower(a, a).compile()
    jax.block_until_ready(matmul(a, a))
    run_s, _ = _median_time(lambda: matmul(a, a), repeats)
    return {"size": size, "median_s": run_s, "gflops": 2 * size**3 / run_s / 1e9}


# ---------------------------------------------------------------------------------
# Ours.


def time_ours(config, seeds: int, repeats: int, devices: int = 1) -> dict:
    """Compile and run times of ``seeds`` vmapped runs, sharded over ``devices``."""
    networks = config_networks(config)
    keys = jax.random.split(jax.random.key(0), seeds)
    init = jax.vmap(networks.init)(keys)
    fault = no_fault(config.env.system.state_dim)
    if devices > 1:
        mesh = jax.sharding.Mesh(
            np.array(jax.devices()[:devices]),
            ("seeds",),
            axis_types=(jax.sharding.AxisType.Auto,),
        )
        spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seeds"))
        keys, init = jax.device_put((keys, init), spec)
    train = jax.jit(jax.vmap(make_train(config), in_axes=(0, None, 0)))
    start = time.perf_counter()
    compiled = train.lower(keys, fault, init).compile()
    compile_s = time.perf_counter() - start
    run_s, runs = _median_time(lambda: compiled(keys, fault, init), repeats)
    steps = config.num_updates * config.rollout_size * seeds
    return {
        "seeds": seeds,
        "devices": devices,
        "env_steps": steps,
        "compile_s": round(compile_s, 3),
        "run_s_median": round(run_s, 4),
        "run_s_all": [round(r, 4) for r in runs],
        "env_steps_per_s": round(steps / run_s, 1),
    }


def _sgd_step(config):
    """One minibatch step of ``make_train``: the library's :func:`make_sgd_step`."""
    networks = config_networks(config)
    return make_sgd_step(config, networks, make_optimizer(config))


def _rollout_carry(config, params):
    """A fresh :class:`RolloutCarry` for one environment step of ``make_train``
    (states, episode steps and running returns ``(num_envs,)``-batched if > 1)."""
    n = config.env.system.state_dim
    shape = (config.num_envs,) if config.num_envs > 1 else ()
    stats = EpisodeStats(
        returns=jnp.zeros((EPISODE_WINDOW,), jnp.float32),
        count=jnp.zeros((), jnp.int32),
        current=jnp.zeros(shape, jnp.float32),
    )
    state = reset(config.env, jnp.zeros((*shape, n), jnp.float32))
    return RolloutCarry(
        params, state, jnp.zeros(shape, jnp.int32), stats, jax.random.key(0)
    )


def _fake_batch(config, leading: tuple[int, ...]):
    """A zero minibatch ``(obs, action, old_log_prob, advantages, returns)``."""
    n, m = config.env.system.state_dim, config.env.system.action_dim
    zeros = lambda *shape: jnp.zeros(leading + shape, jnp.float32)  # noqa: E731
    return (zeros(n), zeros(m), zeros(), zeros(), zeros())


def update_flops(config) -> dict:
    """FLOPs of one PPO update (rollout + GAE + SGD), by XLA and by hand."""
    env, networks = config.env, config_networks(config)
    n, m = env.system.state_dim, env.system.action_dim
    params = networks.init(jax.random.key(0))
    opt_state = make_optimizer(config).init(params)
    sgd = jax.jit(_sgd_step(config)).lower(
        (params, opt_state), _fake_batch(config, (config.batch_size,))
    )
    env_step = make_env_step(config, networks, no_fault(n))
    act = jax.jit(env_step).lower(_rollout_carry(config, params), None)
    obs = jnp.zeros((config.rollout_size, n), jnp.float32)
    gae = jax.jit(lambda p, o: (networks.value(p, o), networks.value(p, o + 1.0)))
    flops_sgd = _flops(sgd.compile())
    flops_act = _flops(act.compile())
    flops_gae = _flops(gae.lower(params, obs).compile())
    grad_steps = config.n_epochs * config.num_minibatches
    xla = config.n_steps * flops_act + flops_gae + grad_steps * flops_sgd
    # By hand: the dense products only, 2 in out per sample forward; a gradient step
    # costs about 3 forwards (forward, input and weight gradients).
    sizes = (n, *config.hidden_sizes)
    hidden = sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    actor, critic = hidden + 2 * sizes[-1] * m, hidden + 2 * sizes[-1]
    by_hand = config.rollout_size * (
        actor + 2 * critic + 3 * config.n_epochs * (actor + critic)
    )
    return {
        "xla_sgd_step": flops_sgd,
        "xla_env_step": flops_act,
        "xla_gae_values": flops_gae,
        "xla_per_update": xla,
        "by_hand_mlp_per_update": float(by_hand),
        "sgd_share_xla": grad_steps * flops_sgd / xla,
        "note": "XLA cost_analysis counts a loop body once, so each piece is compiled "
        "alone and multiplied by its trip count",
    }


def update_breakdown(config, ours: list[dict], repeats: int, flops: dict) -> list[dict]:
    """Where an update's time goes, per entry of ``ours`` (one per seed count).

    ``make_train`` is timed again with ``n_epochs = 1``: the difference from the full
    run over ``n_epochs - 1`` is one epoch of minibatch SGD (its shuffle included),
    and what is left of an update is the rollout, GAE and bookkeeping (a difference
    of two timings: noisy). The SGD steps are also timed alone (``sgd_alone_ms``: one
    ``lax.scan`` over the update's ``n_epochs * num_minibatches`` steps on a fixed
    batch), a direct figure, and for their FLOP rate.
    """
    networks, tx, sgd_step = (
        config_networks(config),
        make_optimizer(config),
        _sgd_step(config),
    )
    grad_steps = config.n_epochs * config.num_minibatches
    one_epoch = dataclasses.replace(config, n_epochs=1)

    def sgd(params, batch):
        return jax.lax.scan(sgd_step, (params, tx.init(params)), batch)

    rows = []
    for entry in ours:
        seeds = entry["seeds"]
        full = entry["run_s_median"] / config.num_updates
        short = (
            time_ours(one_epoch, seeds, repeats)["run_s_median"] / config.num_updates
        )
        sgd_s = config.n_epochs * (full - short) / (config.n_epochs - 1)
        keys = jax.random.split(jax.random.key(0), seeds)
        args = (
            jax.vmap(networks.init)(keys),
            _fake_batch(config, (seeds, grad_steps, config.batch_size)),
        )
        alone = jax.jit(jax.vmap(sgd)).lower(*args).compile()
        alone_s, _ = _median_time(lambda c=alone, a=args: c(*a), repeats)
        rows.append(
            {
                "seeds": seeds,
                "update_ms": round(1e3 * full, 2),
                "sgd_ms": round(1e3 * sgd_s, 2),
                "rollout_gae_rest_ms": round(1e3 * (full - sgd_s), 2),
                "sgd_share": round(sgd_s / full, 3),
                "grad_steps": grad_steps,
                "sgd_alone_ms": round(1e3 * alone_s, 2),
                "sgd_alone_ms_per_grad_step": round(1e3 * alone_s / grad_steps, 4),
                "sgd_alone_gflops": round(
                    seeds * grad_steps * flops["xla_sgd_step"] / alone_s / 1e9, 2
                ),
            }
        )
    return rows


# ---------------------------------------------------------------------------------
# Stable-Baselines3 on a gymnasium port.


def make_gym_env(config):
    """The library's gymnasium adapter on the config's system and preset (source
    dynamics): what an SB3 user trains on (``jaxtransfer.adapters.gymnasium``)."""
    from jaxtransfer.adapters.gymnasium import GymnasiumEnv

    return GymnasiumEnv(config.system, config.preset)


def adapter_step_rate(config, steps: int = 4000) -> float:
    """Env steps/s of the adapter alone (random actions, resets included, warm): the
    part of SB3's time that is the environment, not SB3."""
    env = make_gym_env(config)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, *env.action_space.shape))
    env.reset(seed=0)
    env.step(actions[0])  # compile
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def time_sb3(config, torch_threads: int) -> dict | str:
    """One ``PPO.learn`` of the config's budget on the gymnasium port, with torch on
    ``torch_threads`` threads."""
    if not all(
        importlib.util.find_spec(m) for m in ("stable_baselines3", "torch", "gymnasium")
    ):
        return "not installed"
    import stable_baselines3
    import torch

    torch.set_num_threads(torch_threads)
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
    steps = config.num_updates * config.n_steps
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    run_s = time.perf_counter() - start
    adapter = adapter_step_rate(config)
    return {
        "env_steps": steps,
        "run_s": round(run_s, 3),
        "env_steps_per_s": round(steps / run_s, 1),
        "adapter_env_steps_per_s": round(adapter, 1),
        "env_share_of_run": round(steps / adapter / run_s, 3),
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


# ---------------------------------------------------------------------------------
# brax.

BRAX_DEFAULTS_NOTE = (
    "brax's own train() defaults differ from SB3's: unroll_length 10, batch_size 32, "
    "num_minibatches 16, num_updates_per_batch 2, learning_rate 1e-4, discounting "
    "0.9, no gradient clipping, policy MLP 4x32 and value MLP 5x256 (swish), a "
    "tanh-squashed Gaussian, and in its examples thousands of envs; here "
    "ppo_kwargs() maps our config instead"
)


def default_brax_envs(config) -> list[int]:
    """``num_envs`` 1 and the widest <= 64 that ``ppo_kwargs(config)`` accepts."""
    if importlib.util.find_spec("brax") is None:
        return [1]
    from jaxtransfer.adapters.brax import ppo_kwargs

    unrolls = config.rollout_size // ppo_kwargs(config)["unroll_length"]
    return sorted({1, max(d for d in range(1, 65) if unrolls % d == 0)})


def time_brax(config, num_envs: int, repeats: int) -> dict | str:
    """brax PPO's steady ``training/sps`` over ``repeats`` epochs of the budget."""
    if importlib.util.find_spec("brax") is None:
        return "not installed"
    from jaxtransfer.adapters import brax as jbrax

    kwargs = jbrax.ppo_kwargs(config, num_envs)
    per_epoch = kwargs["num_timesteps"]
    kwargs["num_timesteps"] = per_epoch * (repeats + 1)
    epochs = []
    start = time.perf_counter()
    jbrax.train_brax_ppo(
        config.system,
        config.preset,
        **kwargs,
        num_evals=repeats + 2,
        run_evals=False,
        seed=0,
        progress_fn=lambda step, metrics: epochs.append(
            (float(metrics["training/sps"]), float(metrics["training/walltime"]))
        ),
    )
    total_s = time.perf_counter() - start
    steady = statistics.median(sps for sps, _ in epochs[1:])
    first_s = epochs[0][1]
    settings = {k: v for k, v in kwargs.items() if k != "network_factory"}
    return {
        "num_envs": num_envs,
        "settings": {**settings, "num_timesteps_per_epoch": per_epoch},
        "epoch_sps": [round(sps, 1) for sps, _ in epochs],
        "compile_s_estimate": round(first_s - per_epoch / steady, 3),
        "train_call_s": round(total_s, 3),
        "env_steps_per_s": round(steady, 1),
    }


# ---------------------------------------------------------------------------------
# Probes in subprocesses (fresh XLA runtimes).


PROBES = {
    "one-core": "ours pinned to one core (taskset -c 0)",
    "one-thread": "ours with XLA's intra-op threading off "
    "(--xla_cpu_multi_thread_eigen=false)",
    "two-devices": "4 seeds on one XLA host device vs sharded over two "
    "(--xla_force_host_platform_device_count=2)",
}


def probe_child(args) -> dict:
    """What a probe subprocess measures and prints (``--probe``)."""
    config = sb3_config(args.system, args.preset, total_timesteps=args.timesteps)
    if args.probe == "two-devices":
        return {
            "devices": [str(d) for d in jax.devices()],
            "ours": [time_ours(config, 4, args.repeats, devices=d) for d in (1, 2)],
        }
    return {
        "affinity": sorted(os.sched_getaffinity(0)),
        "matmul_512": matmul_rate(),
        "ours": [time_ours(config, s, args.repeats) for s in args.seeds],
    }


def run_probe(args, probe: str) -> dict:
    """Run this script as a ``--probe`` subprocess and parse its JSON."""
    command = [sys.executable, __file__, "--probe", probe, "--system", args.system]
    command += ["--preset", args.preset, "--timesteps", str(args.timesteps)]
    command += ["--repeats", str(args.repeats), "--seeds", *map(str, args.seeds)]
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    if probe == "one-core":
        if shutil.which("taskset") is None:
            return {"what": PROBES[probe], "skipped": "taskset not found"}
        command = ["taskset", "-c", str(min(os.sched_getaffinity(0))), *command]
    elif probe == "one-thread":
        env["XLA_FLAGS"] = f"{flags} --xla_cpu_multi_thread_eigen=false"
    else:
        env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=2"
    out = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return {"what": PROBES[probe], **json.loads(out.stdout.strip().splitlines()[-1])}


def _rate(entry) -> float:
    return entry["env_steps_per_s"] if isinstance(entry, dict) else math.nan


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", default="temperature", choices=LINEAR_SYSTEMS)
    parser.add_argument("--preset", default="paper", choices=("paper", "clean"))
    parser.add_argument(
        "--timesteps",
        type=int,
        default=20_000,
        help="training budget (rounded up to whole rollouts)",
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 5])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--brax-envs",
        type=int,
        nargs="+",
        default=None,
        help="brax num_envs settings (default: 1 and the largest divisor <= 64 of "
        "the unrolls per update)",
    )
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=1,
        help="torch threads for SB3 (2 ran 10x slower beside another busy process)",
    )
    parser.add_argument(
        "--no-probes", action="store_true", help="skip the subprocesses"
    )
    parser.add_argument("--probe", choices=tuple(PROBES), help=argparse.SUPPRESS)
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/ppo_peers.json")
    )
    args = parser.parse_args(argv)
    if args.timesteps < 1:
        parser.error(f"--timesteps must be positive, got {args.timesteps}")
    if args.probe:
        print(json.dumps(probe_child(args)))
        return 0
    record = provenance(None if argv is None else [__file__, *argv])

    config = sb3_config(args.system, args.preset, total_timesteps=args.timesteps)
    load_start = os.getloadavg()
    matmul = matmul_rate()
    ours = [time_ours(config, seeds, args.repeats) for seeds in args.seeds]
    flops = update_flops(config)
    for entry in ours:
        rate = entry["seeds"] * config.num_updates * flops["xla_per_update"]
        entry["gflops"] = round(rate / entry["run_s_median"] / 1e9, 2)
        entry["fraction_of_matmul_rate"] = round(entry["gflops"] / matmul["gflops"], 4)
    breakdown = update_breakdown(config, ours, args.repeats, flops)
    sb3 = time_sb3(config, args.torch_threads)
    if args.brax_envs is None:
        args.brax_envs = default_brax_envs(config)
    brax, ours_envs = [], []
    for envs in args.brax_envs:
        # Ours on the same envs: n_steps / envs steps of each, per update.
        wide = dataclasses.replace(
            config, n_steps=config.rollout_size // envs, num_envs=envs
        )
        mine = time_ours(wide, 1, args.repeats) | {"num_envs": envs}
        (mine["update_breakdown"],) = update_breakdown(
            wide, [mine], args.repeats, update_flops(wide)
        )
        ours_envs.append(mine)
        brax.append(time_brax(wide, envs, args.repeats))
    probes = {}
    if not args.no_probes:
        probes = {p: run_probe(args, p) for p in PROBES}

    one_seed = next((e for e in ours if e["seeds"] == 1), ours[0])
    ratios = {"ours_1seed_over_sb3": _rate(one_seed) / _rate(sb3)}
    for mine, entry in zip(ours_envs, brax, strict=True):
        if isinstance(entry, dict):
            ratios[f"ours_{mine['num_envs']}env_over_brax_{entry['num_envs']}env"] = (
                _rate(mine) / _rate(entry)
            )
            ratios[f"ours_1seed_over_brax_{entry['num_envs']}env"] = _rate(
                one_seed
            ) / _rate(entry)
            for mine in ours:
                if mine["seeds"] > 1:
                    key = f"ours_{mine['seeds']}seeds_over_brax_{entry['num_envs']}env"
                    ratios[key] = _rate(mine) / _rate(entry)
    result = {
        "benchmark": "ppo_peers",
        "system": args.system,
        "preset": args.preset,
        "config": {k: v for k, v in vars(config).items() if not k.startswith("_")},
        "env_steps_per_run": config.num_updates * config.n_steps,
        "matmul_512": matmul,
        "ours": ours,
        "flops_per_update": flops,
        "update_breakdown": breakdown,
        "sb3": sb3,
        "brax": brax,
        "ours_num_envs": ours_envs,
        "brax_defaults_note": BRAX_DEFAULTS_NOTE,
        "probes": probes,
        "ratios": {k: round(v, 3) for k, v in ratios.items()},
        "machine": record["machine"]
        | {
            "affinity": sorted(os.sched_getaffinity(0)),
            "loadavg_start": load_start,
            "loadavg_end": os.getloadavg(),
        },
    }
    write_atomic(args.out, json.dumps(finish(record | result), indent=1) + "\n")
    summary = {
        "ours": [(e["seeds"], e["env_steps_per_s"], e["gflops"]) for e in ours],
        "sb3": _rate(sb3),
        "brax": [(e["num_envs"], _rate(e)) for e in brax if isinstance(e, dict)],
        "matmul_gflops": round(matmul["gflops"], 1),
        "ratios": result["ratios"],
    }
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

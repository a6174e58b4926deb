"""Our PPO against rejax's on CartPole, same machine and settings (issue 11, target 10).

rejax (``pip install -e ".[peers]"``: rejax 0.1.3 with gymnax < 1) is run from the
installed package. The settings are the issue's CartPole config for both: 4 envs x
128 steps per update, 4 epochs of 4 minibatches (batch 128), 200k steps, 64-64 tanh
MLPs, learning rate 7.5e-4 (rejax's ``configs/cartpole.yaml`` value), gamma 0.99,
GAE lambda 0.95, clip 0.2, entropy 0.01, value coefficient 0.5, gradient clip 0.5.
(rejax's own yaml has 5 envs x 100 steps, 5 epochs, 5 minibatches and 100k steps;
``--rejax-yaml`` runs that too.)

**CartPole in our library.** ``cartpole_v1`` is registered here (``jaxtransfer.
register``, as a user's plugin system): gymnax's CartPole-v1 equations of motion
written control-affine in the force (``x = [p, v, theta, omega]``, force ``10 u``),
+1 per step with the failing step included, termination at ``|p| > 2.4`` or ``|theta|
> 12 deg``, 500 steps, ``x0 ~ U(-0.05, 0.05)``, ``dt = 0.02``. Our library's own
``cartpole`` is a different task (the authors' factoring, ``[theta, omega, p, v]``,
other masses and friction, an 11x weaker input), so it is not used. What still
differs, and how:

- **integrator**: ours integrates the same field with the clean preset's RK4 (4
  field evaluations a step); gymnax uses explicit Euler (1). This costs us.
- **actions**: gymnax's CartPole-v1 is discrete (force +-10, a categorical policy);
  ours is continuous (a Gaussian ``u``, clipped to ``[-1, 1]``: force in
  ``[-10, 10]``). So the like-for-like row is **rejax on our** ``cartpole_v1``
  through a gymnax-0.0.9 wrapper (the same env, rejax's Gaussian policy); rejax on
  its own discrete CartPole-v1 is reported beside it.
- **time limit**: rejax treats the 500-step end as terminal; ours (clean preset)
  bootstraps it.
- **loss**: rejax clips the value loss, updates actor and critic with two Adam
  optimisers (eps 1e-8), clips gradients elementwise and normalises advantages
  with the biased std; ours is SB3's (one loss, global-norm clip, Adam eps 1e-5).

Each library's trainer is jitted whole: compile timed apart, then the median of
``--repeats`` warm calls; env-steps/s counts training steps only. The final return is
each library's own evaluation of its final policy (rejax: the mean return of 128
episodes of its policy; ours: the deterministic policy on 128 episodes). What bounds
the ratio: our update's time split into SGD and the rest (rollout, GAE, bookkeeping)
by ``ppo_peers.py``'s ``update_breakdown``, against rejax's whole update.

    python benchmarks/ppo_rejax.py --out results/benchmarks/ppo_rejax.json
"""

import argparse
import importlib.metadata
import importlib.util
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import jaxtransfer
from jaxtransfer import Settings, System, no_fault
from jaxtransfer._io import load_average, write_atomic
from jaxtransfer.env import EnvState, sample_initial_states, step
from jaxtransfer.rl import PPOConfig, config_networks, make_train
from jaxtransfer.rollout import episode_returns

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import LOADED, finish, provenance  # noqa: E402
from ppo_peers import time_ours, update_breakdown, update_flops  # noqa: E402

NAME = "cartpole_v1"
SETTINGS = {  # the CartPole config (both libraries)
    "num_envs": 4,
    "num_steps": 128,
    "num_epochs": 4,
    "num_minibatches": 4,
    "total_timesteps": 200_000,
    "learning_rate": 7.5e-4,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_eps": 0.2,
    "ent_coef": 0.01,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
}
REJAX_YAML = {  # rejax's configs/cartpole.yaml (ppo)
    **SETTINGS,
    "num_envs": 5,
    "num_steps": 100,
    "num_epochs": 5,
    "num_minibatches": 5,
    "total_timesteps": 100_000,
}


@struct.dataclass
class CartPoleV1Params:
    """gymnax's ``EnvParams`` of CartPole-v1 (the physical ones)."""

    gravity: float = 9.8
    masspole: float = 0.1
    total_mass: float = 1.1
    length: float = 0.5
    force_mag: float = 10.0


def _parts(p: CartPoleV1Params, x: jax.Array):
    theta, omega = x[2], x[3]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    pml = p.masspole * p.length
    den = p.length * (4.0 / 3.0 - p.masspole * cos**2 / p.total_mass)
    return cos, sin, omega, pml, den


def drift(p: CartPoleV1Params, x: jax.Array) -> jax.Array:
    """gymnax's accelerations at zero force: ``(4,)``."""
    cos, sin, omega, pml, den = _parts(p, x)
    temp = pml * omega**2 * sin / p.total_mass
    theta_acc = (p.gravity * sin - cos * temp) / den
    x_acc = temp - pml * theta_acc * cos / p.total_mass
    return jnp.stack([x[1], x_acc, omega, theta_acc])


def input_field(p: CartPoleV1Params, x: jax.Array) -> jax.Array:
    """Their derivative in ``u`` (force ``force_mag u``): ``(4, 1)``."""
    cos, _, _, pml, den = _parts(p, x)
    temp = p.force_mag / p.total_mass
    theta_acc = -cos * temp / den
    x_acc = temp - pml * theta_acc * cos / p.total_mass
    zero = jnp.zeros((), x.dtype)
    return jnp.stack([zero, x_acc, zero, theta_acc])[:, None]


SYSTEM = System(NAME, 4, 1, drift, input_field, None, CartPoleV1Params())


def register() -> None:
    """Register ``cartpole_v1`` (idempotent)."""
    if NAME not in jaxtransfer.tasks.names():
        jaxtransfer.register(
            SYSTEM,
            Settings(
                Q=np.eye(4, dtype=np.float32),
                episode_length=500,
                x0_low=(-0.05,) * 4,
                x0_high=(0.05,) * 4,
                dt=0.02,
                reward="alive",
                termination_bounds=((0, 2.4), (2, 12 * 2 * np.pi / 360)),
                title="CartPole-v1 (gymnax equations)",
            ),
        )


def our_config(settings: dict) -> PPOConfig:
    size = settings["num_envs"] * settings["num_steps"]
    return PPOConfig(
        system=NAME,
        preset="clean",
        total_timesteps=settings["total_timesteps"],
        learning_rate=settings["learning_rate"],
        n_steps=settings["num_steps"],
        num_envs=settings["num_envs"],
        batch_size=size // settings["num_minibatches"],
        n_epochs=settings["num_epochs"],
        gamma=settings["gamma"],
        gae_lambda=settings["gae_lambda"],
        clip_range=settings["clip_eps"],
        ent_coef=settings["ent_coef"],
        vf_coef=settings["vf_coef"],
        max_grad_norm=settings["max_grad_norm"],
    )


def _timed(fn, args, repeats: int) -> dict:
    load_start = load_average()
    start = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args))
    first_s = time.perf_counter() - start
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - start)
    return out, {
        "compile_s": round(compile_s, 3),
        "cold_s": round(compile_s + first_s, 3),
        "warm_s_median": round(statistics.median(runs), 4),
        "warm_s_all": [round(r, 4) for r in runs],
        "loadavg_start": load_start,
        "loadavg_end": load_average(),
    }


def run_ours(settings: dict, repeats: int, seed: int = 0) -> dict:
    config = our_config(settings)
    networks = config_networks(config)
    key = jax.random.key(seed)
    init = networks.init(jax.random.fold_in(key, 1))
    fault = no_fault(4)
    result, timing = _timed(make_train(config), (key, fault, init), repeats)
    x0s = sample_initial_states(config.env, jax.random.key(123), (128,))
    returns = episode_returns(config.env, networks.mean, result.params, fault, x0s)
    steps = config.num_updates * config.rollout_size
    return {
        "library": "jaxtransfer",
        "env": f"{NAME} (RK4, continuous force)",
        "env_steps": steps,
        **timing,
        "env_steps_per_s": round(steps / timing["warm_s_median"]),
        "final_return": float(jnp.mean(returns)),
        "final_ep_rew_mean": float(result.metrics.ep_rew_mean[-1]),
    }


def breakdown(settings: dict, repeats: int) -> dict:
    """Where our update's time goes on these settings: ``ppo_peers.update_breakdown``
    (SGD against rollout, GAE and the rest) of one seed, with ``rollout_size``, the
    transitions of an update."""
    config = our_config(settings)
    seed = time_ours(config, 1, repeats)
    (row,) = update_breakdown(config, [seed], repeats, update_flops(config))
    return row | {"rollout_size": config.rollout_size}


class OurCartPoleGymnax:
    """``cartpole_v1`` as a gymnax-0.0.9 ``Environment`` (rejax's interface)."""

    def __new__(cls):
        from gymnax.environments import environment, spaces

        env = jaxtransfer.make(NAME, "clean")
        params_env = env.system.nominal_params
        fault = no_fault(4)

        @struct.dataclass
        class State(environment.EnvState):
            x: jax.Array
            f_prev: jax.Array
            time: int

        @struct.dataclass
        class Params(environment.EnvParams):
            max_steps_in_episode: int = env.episode_length

        class Env(environment.Environment):
            @property
            def default_params(self):
                return Params()

            def step_env(self, key, state, action, params):
                u = jnp.clip(jnp.reshape(action, (1,)), -1.0, 1.0)
                sim = EnvState(x=state.x, f_prev=state.f_prev)
                nxt, reward, failed = step(env, params_env, fault, sim, u)
                state = State(x=nxt.x, f_prev=nxt.f_prev, time=state.time + 1)
                done = failed | (state.time >= params.max_steps_in_episode)
                return nxt.x, state, reward, done, {}

            def reset_env(self, key, params):
                x0 = sample_initial_states(env, key)
                return x0, State(x=x0, f_prev=jnp.zeros_like(x0), time=0)

            def get_obs(self, state, params=None, key=None):
                return state.x

            @property
            def name(self):
                return NAME

            @property
            def num_actions(self):
                return 1

            def action_space(self, params=None):
                return spaces.Box(-1.0, 1.0, (1,), jnp.float32)

            def observation_space(self, params):
                return spaces.Box(-jnp.inf, jnp.inf, (4,), jnp.float32)

        return Env()


def run_rejax(settings: dict, repeats: int, env_name: str, seed: int = 0) -> dict | str:
    if importlib.util.find_spec("rejax") is None:
        return "not installed (pip install -e '.[peers]')"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import rejax

    env = env_name if env_name == "CartPole-v1" else OurCartPoleGymnax()
    algo = rejax.PPO.create(
        env=env,
        agent_kwargs={"activation": "tanh", "hidden_layer_sizes": (64, 64)},
        eval_freq=settings["total_timesteps"],
        skip_initial_evaluation=True,
        **settings,
    )
    (_, evaluation), timing = _timed(algo.train, (jax.random.key(seed),), repeats)
    steps = settings["total_timesteps"]
    return {
        "library": f"rejax {importlib.metadata.version('rejax')}",
        "env": "gymnax CartPole-v1 (Euler, discrete +-10 N)"
        if env_name == "CartPole-v1"
        else f"{NAME} (RK4, continuous force) via a gymnax wrapper",
        "env_steps": steps,
        **timing,
        "env_steps_per_s": round(steps / timing["warm_s_median"]),
        "final_return": float(jnp.mean(evaluation[1][-1])),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rejax-yaml", action="store_true")
    parser.add_argument(
        "--out", type=Path, default=Path("results/benchmarks/ppo_rejax.json")
    )
    args = parser.parse_args(argv)
    record = provenance(None if argv is None else [__file__, *argv])
    register()
    configs = {"issue": SETTINGS} | (
        {"rejax_yaml": REJAX_YAML} if args.rejax_yaml else {}
    )
    rows = {}
    for label, settings in configs.items():
        ours = run_ours(settings, args.repeats)
        ours["update_breakdown"] = breakdown(settings, args.repeats)
        same_env = run_rejax(settings, args.repeats, NAME)
        own_env = run_rejax(settings, args.repeats, "CartPole-v1")
        row = {"settings": settings, "ours": ours, "rejax_same_env": same_env,
               "rejax_own_env": own_env}  # fmt: skip
        for key, peer in (("same_env", same_env), ("own_env", own_env)):
            if isinstance(peer, dict):
                row[f"ratio_warm_{key}"] = round(
                    ours["env_steps_per_s"] / peer["env_steps_per_s"], 2
                )
                row[f"ratio_cold_{key}"] = round(peer["cold_s"] / ours["cold_s"], 2)
        rows[label] = row
        print(label, json.dumps({k: v for k, v in row.items() if "ratio" in k}))
        print(" returns:", ours["final_return"],
              *(p["final_return"] for p in (same_env, own_env) if isinstance(p, dict)))  # fmt: skip
    loads = [r["ours"]["loadavg_start"][:1] for r in rows.values()]
    result = record | {
        "benchmark": "ppo_rejax",
        "target": "issue 11 target 10: ours / rejax >= 1.5x env-steps/s at the same "
        "final return (500)",
        "configs": rows,
        "loaded": any(v and v[0] > LOADED for v in loads),
    }
    write_atomic(args.out, json.dumps(finish(result), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

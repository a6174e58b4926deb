"""The RL experiment: PPO fine-tuning with and without the transform, per fault.

``source_seeds`` source policies ``pi_s`` are trained on ``P_s`` at
``source_budget_scale`` of the system's budget (the sweep saves them beside its
results, ``source_policy.msgpack`` with the settings that made them in
``source_policy.json``, and reuses them only under the same settings); fault ``i``
adapts seed ``i mod source_seeds``. Per fault: ``pi_s`` and the transformed ``pi_t``
(known and estimated fault) are evaluated on ``P_t``, as is the oracle, the LQR
designed on the true target linearisation; ``pi_s*``, ``pi_t^-`` and ``pi_t^+`` (known
fault; also from the estimate with ``finetune_identified``) are fine-tuned on ``P_t``
at ``finetune_budget_scale``, and after every PPO update their deterministic policy is
evaluated on the same fixed states that give ``J``: their evaluation curves, whose
first point (step 0) is the policy before fine-tuning and whose last is the final
evaluation. The safe-adaptation strategies of ``pi_t`` (all but ``ce``) run beside
them (:mod:`~jaxtransfer.experiments.candidates`). Table II is this ``per_fault`` on the paper's fault with
``source_seeds`` = the training seeds and fault index = seed.
"""

import dataclasses
import functools
import json
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import _io, metrics
from jaxtransfer.control import linear_feedback, lqr
from jaxtransfer.env import Env
from jaxtransfer.experiments import candidates, gate, progress, safety
from jaxtransfer.experiments.adaptation import adapt, source_model, start_states
from jaxtransfer.experiments.base import Experiment
from jaxtransfer.experiments.config import RESULTS_VERSION
from jaxtransfer.experiments.summary import describe
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.rl.config import PPOConfig, config_networks, sb3_config
from jaxtransfer.rl.policies import PolicyParams
from jaxtransfer.rl.ppo import TrainResult, make_train
from jaxtransfer.rollout import episode_return

SOURCE_FILE = "source_policy.msgpack"
SOURCE_META = "source_policy.json"
POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "pi_s_star",
    "pi_t_minus",
    "pi_t_plus",
)
FINE_TUNES = ("pi_s_star", "pi_t_minus", "pi_t_plus")


def ppo_config(env: Env, scale: float) -> PPOConfig:
    """The system's PPO settings at ``scale`` of its budget."""
    return sb3_config(env.name, env.preset.name, budget_scale=scale)


def seed_keys(seed: int, stream: int, count: int) -> jax.Array:
    """``(count,)`` keys ``fold_in(fold_in(key(seed), stream), i)``: seed ``i``'s key
    does not depend on how many seeds run. Streams: 0 initialisation, 1 source
    training, 2 fine-tuning."""
    base = jax.random.fold_in(jax.random.key(seed), stream)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(count))


def init_sources(env: Env, config) -> PolicyParams:
    """``source_seeds`` fresh policies (``S = 0``, ``M = I``), batched over seeds.

    Kept out of :func:`train_sources`'s program: jitted together, XLA rewrites the
    initialiser's scalings across the first products, and the trained policies
    change in their last bits.
    """
    networks = config_networks(ppo_config(env, config.source_budget_scale))
    return jax.vmap(networks.init)(seed_keys(config.seed, 0, config.source_seeds))


@functools.partial(jax.jit, static_argnums=(0, 1))
def train_sources(env: Env, config, init_params: PolicyParams) -> TrainResult:
    """``pi_s`` per seed: PPO on ``P_s`` from ``init_params`` (batched over seeds)."""
    train = make_train(ppo_config(env, config.source_budget_scale))
    nominal = no_fault(env.system.state_dim)
    keys = seed_keys(config.seed, 1, config.source_seeds)
    return jax.vmap(train, in_axes=(0, None, 0))(keys, nominal, init_params)


def _evaluator(env: Env, networks, x0s: jax.Array):
    """``evaluate(params, fault) -> (returns: (E,), diverged)``, deterministic."""

    def evaluate(params, fault):
        run = lambda x0: episode_return(env, networks.mean, params, fault, x0)  # noqa: E731
        returns, hit = jax.vmap(run)(x0s)
        return returns, hit.any()

    return evaluate


@functools.partial(jax.jit, static_argnums=(0, 1))
def make_context(env: Env, config, params: PolicyParams) -> dict:
    """The per-fault context of trained ``pi_s`` (batched over seeds): the evaluation
    and buffer states, each seed's source models (fitted to its episodes on ``P_s``),
    its returns on ``P_s`` and its fine-tuning key. Pure."""
    networks = config_networks(ppo_config(env, config.source_budget_scale))
    x0s, x0s_buffer = start_states(env, config)
    evaluate = _evaluator(env, networks, x0s)
    nominal = no_fault(env.system.state_dim)
    fit = (
        lambda p: source_model(  # noqa: E731
            env, networks.mean, p, x0s_buffer[: config.source_episodes]
        )
    )
    return {
        "params": params,
        "x0s": x0s,
        "x0s_buffer": x0s_buffer,
        "x0s_forecast": gate.forecast_states(
            env, config.forecast_episodes, config.seed
        ),
        "key": seed_keys(config.seed, 2, config.source_seeds),
        "source": jax.vmap(fit)(params),
        "returns_source_nominal": jax.vmap(lambda p: evaluate(p, nominal)[0])(params),
    }


def _source_meta(env: Env, config) -> dict:
    """What determines the source policies: refused when a saved file's differs."""
    ppo = ppo_config(env, config.source_budget_scale)
    return {
        "system": env.name,
        "preset": env.preset.name,
        "seed": config.seed,
        "source_seeds": config.source_seeds,
        "source_budget_scale": config.source_budget_scale,
        "ppo": dataclasses.asdict(ppo),
        "results_version": RESULTS_VERSION,
    }


def source_policies(env: Env, config, folder: Path | None) -> tuple[PolicyParams, dict]:
    """Train ``pi_s`` per seed, or load it from ``folder`` where the same settings
    made it: ``(params batched over seeds, {"curve": (S, U) ep_rew_mean or None})``.

    Raises:
        ValueError: for a saved source policy made under other settings.
    """
    init = init_sources(env, config)
    meta = json.loads(json.dumps(_source_meta(env, config)))  # as stored
    path = None if folder is None else Path(folder) / SOURCE_FILE
    meta_path = None if folder is None else Path(folder) / SOURCE_META
    if path is not None and path.exists():
        stored = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        if stored != meta:
            differ = sorted(k for k in meta if stored.get(k) != meta[k])
            raise ValueError(
                f"{path} was trained under other settings (different "
                f"{', '.join(differ)}); delete it or use another --out"
            )
        return flax.serialization.from_bytes(init, path.read_bytes()), {"curve": None}
    source = train_sources(env, config, init)
    if path is not None:
        _io.write_atomic(path, flax.serialization.to_bytes(source.params))
        _io.write_atomic(meta_path, json.dumps(meta, indent=1) + "\n")
    return source.params, {"curve": np.asarray(source.metrics.ep_rew_mean)}


def context(env: Env, config, folder: Path | None) -> dict:
    """:func:`source_policies` and their :func:`make_context`."""
    params, _ = source_policies(env, config, folder)
    return make_context(env, config, params)


def per_fault(env: Env, config, context: dict, fault: Fault, index: jax.Array) -> dict:
    """Per-fault results (one fault; ``vmap`` it) with source seed ``index mod
    source_seeds``: ``(E,)`` returns and divergence flags of the policies, ``(U + 1,)``
    evaluation curves and ``(U,)`` training ``ep_rew_mean`` of the fine-tunes, the
    transforms, identification diagnostics."""
    seeded = jax.tree.map(lambda a: a[index % config.source_seeds], context)
    params, x0s, key = seeded["params"], context["x0s"], seeded["key"]
    ppo = ppo_config(env, config.finetune_budget_scale)
    networks = config_networks(ppo)
    evaluate = _evaluator(env, networks, x0s)
    mean_return = lambda p, f: evaluate(p, f)[0].mean()  # noqa: E731
    total = ppo.num_updates

    def trainer(name: str, learn_transform: bool = False):
        return make_train(
            dataclasses.replace(ppo, learn_transform=learn_transform),
            evaluate=mean_return,
            progress=functools.partial(progress.inside_chunk, name, total),
        )

    buffer = context["x0s_buffer"][: config.buffer_episodes]
    adaptation = adapt(env, networks.mean, params, seeded["source"], fault, buffer)
    K_oracle, _, E_oracle = lqr(adaptation.A_t, adaptation.B_t, env.Q, env.R)
    design_ok = jnp.all(jnp.isfinite(K_oracle)) & jnp.all(jnp.real(E_oracle) < 0)
    pi_t = params.replace(transform=adaptation.known)
    runs = {
        "source": evaluate(params, fault),
        "transfer_known": evaluate(pi_t, fault),
        "transfer_identified": evaluate(
            params.replace(transform=adaptation.identified), fault
        ),
    }
    oracle = jax.vmap(
        lambda x0: episode_return(
            env, linear_feedback, jnp.where(design_ok, K_oracle, 0.0), fault, x0
        )
    )(x0s)
    runs["oracle"] = (oracle[0], oracle[1].any())
    out = {}
    if candidates.chosen(config):
        realised = {"source": runs["source"], "plain": runs["transfer_identified"]}
        out |= candidates.evaluate(
            env,
            config,
            context,
            fault,
            index,
            adaptation,
            seeded["source"],
            networks.mean,
            params,
            realised,
        )

    starts = {"": (params, pi_t)}
    if config.finetune_identified:
        starts["_identified"] = (
            None,
            params.replace(transform=adaptation.identified),
        )
    for suffix, (plain, transformed) in starts.items():
        tuned = {"pi_t_minus": trainer("pi_t^-" + suffix)(key, fault, transformed)}
        tuned["pi_t_plus"] = trainer("pi_t^+" + suffix, True)(key, fault, transformed)
        initial = {"pi_t_minus": transformed, "pi_t_plus": transformed}
        if plain is not None:
            tuned["pi_s_star"] = trainer("pi_s*")(key, fault, plain)
            initial["pi_s_star"] = plain
        for name, result in tuned.items():
            runs[name + suffix] = evaluate(result.params, fault)
            start = mean_return(initial[name], fault)
            out[f"eval_curve_{name}{suffix}"] = jnp.concatenate(
                [start[None], result.metrics.eval_return]
            )
            out[f"train_curve_{name}{suffix}"] = result.metrics.ep_rew_mean
        plus = tuned["pi_t_plus"].params.transform
        out[f"transform_after_pi_t_plus{suffix}_S"] = plus.S
        out[f"transform_after_pi_t_plus{suffix}_M"] = plus.M
    out |= {f"returns_{name}": run[0] for name, run in runs.items()}
    out |= {f"diverged_{name}": run[1] for name, run in runs.items()}
    out |= {
        "oracle_valid": design_ok & ~runs["oracle"][1],
        "oracle_design_stabilising": design_ok,
        "source_seed": index % config.source_seeds,
        "returns_source_nominal": seeded["returns_source_nominal"],
        **adaptation.diagnostics(seeded["source"]),
        **adaptation.matrices(),
    }
    return out


def extras(env: Env, config) -> dict:
    """Per sweep: ``curve_steps: (U + 1,)`` environment steps of the evaluation curves
    (0 first), ``train_curve_steps: (U,)`` those of the training curves, and the eval
    cost: environment steps per evaluation."""
    ppo = ppo_config(env, config.finetune_budget_scale)
    return {
        "curve_steps": np.concatenate([[0], ppo.timesteps]),
        "train_curve_steps": np.asarray(ppo.timesteps),
        "eval_env_steps_per_point": np.asarray(env.eval_episodes * env.episode_length),
    }


def summary(arrays: dict) -> dict:
    """Fine-tuning entries: per fine-tune the "fraction reached by step" curve and
    median time to threshold (evaluation curves against the LQR oracle on the true
    target), the share of faults where ``pi_t^+`` / ``pi_t^-`` reach it before
    ``pi_s*``, and the steps they save (paired, per fault); where the sweep ran the
    strategies, :func:`steps_to_match_refined` and their entry
    (:func:`~jaxtransfer.experiments.safety.report`)."""
    J = lambda name: arrays[f"returns_{name}"].mean(-1)  # noqa: E731
    defined = metrics.gap_defined(J("source"), J("oracle"), arrays["oracle_valid"])
    steps = arrays["curve_steps"]
    budget = float(steps[-1])
    times = {
        name: metrics.time_to_threshold(
            arrays[f"eval_curve_{name}"][defined],
            steps,
            J("source")[defined],
            J("oracle")[defined],
        )
        for name in FINE_TUNES
    }
    entries = {
        "oracle": "LQR on the true target linearisation",
        "threshold": f"J_s + {metrics.THRESHOLD_FRACTION} (J_oracle - J_s)",
        "faults_with_a_gap": int(defined.sum()),
        "faults_without_a_gap": int((~defined).sum()),
        "budget_steps": budget,
        "training_env_steps_per_fine_tune": budget,
        "evaluation_env_steps_per_curve": int(
            arrays["eval_env_steps_per_point"] * steps.size
        ),
        "source_returns_on_P_s": {
            f"seed {seed}": describe(
                arrays["returns_source_nominal"][arrays["source_seed"] == seed].mean(-1)
            )
            for seed in np.unique(arrays["source_seed"])
        },
        "reached_by_step": {
            name: metrics.reached_by(*times[name], steps) for name in FINE_TUNES
        },
    }
    star_step, star_reached = times["pi_s_star"]
    for name in ("pi_t_minus", "pi_t_plus"):
        step, reached = times[name]
        saved, lower = metrics.steps_saved(
            step, reached, star_step, star_reached, budget
        )
        before = np.where(reached, step, np.inf) < np.where(
            star_reached, star_step, np.inf
        )
        entries[name] = {
            "reaches_before_pi_s_star": metrics.rate(before),
            "steps_saved": metrics.median(saved)
            | {"lower_bound_faults": int(lower.sum())},
            "final_vs_pi_s_star": metrics.outcome_rates(
                metrics.outcomes(
                    J(name),
                    J("pi_s_star"),
                    arrays[f"diverged_{name}"],
                    arrays["diverged_pi_s_star"],
                )
            ),
        }
    if "returns_refined" in arrays:
        entries["steps_to_match_refined"] = steps_to_match_refined(arrays)
    gated = safety.report(arrays)
    return {"fine_tuning": entries} | ({"strategies": gated} if gated else {})


def steps_to_match_refined(arrays: dict) -> dict:
    """Per fine-tune of the transform (``pi_t_plus``, and ``pi_t_plus_identified``
    where the sweep ran it): the "fraction reached by step" curve of the first
    evaluation point within the tie tolerance of ``refined``'s return (the same
    states and deterministic policy), on the faults where ``refined`` stayed bounded.
    ``refined`` spends no RL step: it is gradient ascent on the identified model."""
    J = arrays["returns_refined"].mean(-1)
    kept = ~arrays["diverged_refined"]
    entry = {
        "threshold": "J_refined - tau (the metrics' tie tolerance)",
        "faults": int(kept.sum()),
        "excluded_refined_diverged": int((~kept).sum()),
    }
    for name in ("pi_t_plus", "pi_t_plus_identified"):
        if f"eval_curve_{name}" not in arrays:
            continue
        step, reached = metrics.first_reach(
            arrays[f"eval_curve_{name}"][kept],
            arrays["curve_steps"],
            J[kept] - metrics.tolerance(J[kept]),
        )
        entry[name] = metrics.reached_by(step, reached, arrays["curve_steps"])
    return entry


def settings(env: Env, config) -> dict:
    """The resolved :class:`~jaxtransfer.rl.config.PPOConfig` of the source training
    and of the fine-tunes, with their steps per run."""
    out = {}
    for name, scale in (
        ("source", config.source_budget_scale),
        ("finetune", config.finetune_budget_scale),
    ):
        ppo = ppo_config(env, scale)
        out[name] = dataclasses.asdict(ppo) | {
            "steps_per_run": ppo.num_updates * ppo.rollout_size
        }
    return out


EXPERIMENT = Experiment(
    policies=POLICIES,
    context=context,
    per_fault=per_fault,
    options=(
        "source_budget_scale",
        "finetune_budget_scale",
        "source_seeds",
        "finetune_identified",
        *candidates.OPTIONS,
    ),
    strategies=("plain", "executed", "nonlinear", "refined", "selected"),
    extras=extras,
    summary=summary,
    settings=settings,
)

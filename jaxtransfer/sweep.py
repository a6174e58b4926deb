"""Sweeps over many faults: a jitted, vmapped chunk inside an honest Python outer loop.

The hot path is pure and compiled: one chunk of faults goes through one ``jit(vmap)``
call of a controller's evaluator (:data:`EVALUATORS`), optionally sharded over local
devices along the fault axis. Around it, NOT jitted, a thin loop writes each finished
chunk atomically to ``<out>/<system>/<controller>/chunks/``, skips chunks already
on disk (so rerunning an interrupted command resumes it), prints progress, and at the
end concatenates the per-fault arrays into ``arrays.npz`` and summarises them in
``summary.json``.
"""

import dataclasses
import hashlib
import json
import os
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtransfer import faults as fault_families
from jaxtransfer import metrics, sweep_mpc, sweep_ppo
from jaxtransfer._linalg import matmul
from jaxtransfer.control import linear_feedback, lqr
from jaxtransfer.env import Env, initial_states
from jaxtransfer.identify import fit_linear_core
from jaxtransfer.rollout import episode_return, flatten_episodes, rollout
from jaxtransfer.systems import Fault, linearize, make, no_fault
from jaxtransfer.transform import mismatch_operator, transform_matrices

CONTROLLERS = ("lqr", "mpc", "ppo")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One sweep: a system, a controller and a fault family.

    Attributes:
        system: a name from ``jaxtransfer.systems.NAMES``.
        controller: a name from :data:`CONTROLLERS`.
        family: a fault family from ``jaxtransfer.faults.FAMILIES`` or an ``.npz`` path.
        faults: number of faults.
        seed: seeds the fault sampler and the evaluation initial states.
        preset: ``"clean"`` (default) or ``"paper"``.
        chunk_size: faults per compiled call and per file on disk.
        devices: local devices to shard each chunk's fault axis over.
        buffer_episodes: episodes of ``pi_s`` on the target used to identify it (paper: 5).
        source_episodes: episodes of ``pi_s`` on the source used to identify it (paper: 1).
        budget_scale: ``ppo`` only: fraction of the authors' PPO step budget for
            training ``pi_s`` and for each fine-tune.
    """

    system: str
    controller: str
    family: str
    faults: int
    seed: int = 0
    preset: str = "clean"
    chunk_size: int = 512
    devices: int = 1
    buffer_episodes: int = 5
    source_episodes: int = 1
    budget_scale: float = 0.1

    def __post_init__(self):
        make(self.system, self.preset)  # validates both names
        if self.controller not in CONTROLLERS:
            raise ValueError(
                f"unknown controller {self.controller!r}; choose from {CONTROLLERS}"
            )
        for name in (
            "faults",
            "chunk_size",
            "devices",
            "buffer_episodes",
            "source_episodes",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.chunk_size % self.devices:
            raise ValueError(
                f"chunk_size ({self.chunk_size}) must be a multiple of devices ({self.devices})"
            )
        if not 0 < self.budget_scale <= 1:
            raise ValueError(f"budget_scale must be in (0, 1], got {self.budget_scale}")
        episodes = make(self.system, self.preset).eval_episodes
        if self.buffer_episodes > episodes:
            raise ValueError(
                f"buffer_episodes must be <= {episodes} (evaluation episodes)"
            )

    def fingerprint(self) -> str:
        """A hash of everything that determines the per-fault results (not ``devices``)."""
        fields = dataclasses.asdict(self)
        del fields["devices"]
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[
            :16
        ]


# --------------------------------------------------------------------------------------
# Classical evaluator: LQR (jitted, vmapped over the faults of a chunk)
# --------------------------------------------------------------------------------------


def _identify_source(env: Env, K_s: jax.Array, x0s: jax.Array):
    """``(A_s_hat, B_s_hat, FitDiagnostics)`` from episodes of ``pi_s`` on ``P_s``."""
    nominal = no_fault(env.system.state_dim)
    runs = jax.vmap(lambda x0: rollout(env, linear_feedback, K_s, nominal, x0))(x0s)
    return fit_linear_core(*flatten_episodes(runs), env.dt)


_identify_source_jit = jax.jit(_identify_source, static_argnums=0)


def _lqr_context(env: Env, config: SweepConfig, folder: Path) -> dict:
    """Everything shared by all faults: the source gain and the identified source model."""
    del folder  # nothing to save: K_s is a closed-form design
    A_s, B_s = linearize(env.system)
    K_s, _, _ = lqr(A_s, B_s, env.Q, env.R)
    x0s = initial_states(env, env.eval_episodes, config.seed)
    A_s_hat, B_s_hat, _ = _identify_source_jit(env, K_s, x0s[: config.source_episodes])
    return dict(A_s=A_s, B_s=B_s, K_s=K_s, x0s=x0s, A_s_hat=A_s_hat, B_s_hat=B_s_hat)


LQR_POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "certainty_equivalent",
)
"""The policies an LQR sweep evaluates on each target, in the order of their gains."""


def lqr_fault(env: Env, config: SweepConfig, context: dict, fault: Fault) -> dict:
    """Per-fault LQR results (one fault; ``vmap`` it): ``(E,)`` episode returns per
    policy of :data:`LQR_POLICIES`, divergence flags, identification diagnostics and
    transform residuals.

    Policies on ``P_t``: ``source`` (``K_s``), ``transfer_known`` (transform from the
    true fault), ``transfer_identified`` (transform from models fitted to ``pi_s``'s
    episodes), ``oracle`` (LQR on the true target linearisation) and
    ``certainty_equivalent`` (LQR on the identified target model). Every one is a
    linear feedback ``u = -K x`` (a transformed gain is ``K_F = M K_s - S``), so all
    five run through one compiled rollout, vmapped over their gains.
    """
    A_s, B_s, K_s, x0s = context["A_s"], context["B_s"], context["K_s"], context["x0s"]
    A_t, B_t = matmul(fault.F_A, A_s), matmul(fault.F_B, B_s)
    buffer = jax.vmap(lambda x0: rollout(env, linear_feedback, K_s, fault, x0))(
        x0s[: config.buffer_episodes]
    )
    A_t_hat, B_t_hat, fit = fit_linear_core(*flatten_episodes(buffer), env.dt)

    # Known and identified models side by side: one transform and one LQR solve each.
    A_src = jnp.stack([A_s, context["A_s_hat"]])
    B_src = jnp.stack([B_s, context["B_s_hat"]])
    A_tgt, B_tgt = jnp.stack([A_t, A_t_hat]), jnp.stack([B_t, B_t_hat])
    transforms = transform_matrices(A_src, B_src, A_tgt, B_tgt)
    K_transfer = (
        matmul(transforms.M, jnp.broadcast_to(K_s, (2, *K_s.shape))) - transforms.S
    )
    K_design, _, E_design = lqr(A_tgt, B_tgt, env.Q, env.R)
    stabilising = jnp.all(jnp.isfinite(K_design), axis=(-2, -1)) & jnp.all(
        jnp.real(E_design) < 0, axis=-1
    )
    K_design = jnp.where(stabilising[:, None, None], K_design, 0.0)

    gains = jnp.concatenate([K_s[None], K_transfer, K_design])
    evaluate_gain = lambda K, x0: episode_return(env, linear_feedback, K, fault, x0)  # noqa: E731
    # (5 policies, E episodes); the source's buffer episodes are evaluated again here,
    # which is cheaper than carrying their full trajectories through.
    returns, hit_bound = jax.vmap(jax.vmap(evaluate_gain, (None, 0)), (0, None))(
        gains, x0s
    )
    hit_bound = hit_bound.any(-1)
    out = {f"returns_{name}": returns[i] for i, name in enumerate(LQR_POLICIES)}
    out |= {f"diverged_{name}": hit_bound[i] for i, name in enumerate(LQR_POLICIES)}
    residual = jnp.linalg.norm(
        mismatch_operator(A_src, B_src, A_tgt, B_tgt), axis=(-2, -1)
    )
    out |= {
        "oracle_valid": stabilising[0],
        "certainty_equivalent_valid": stabilising[1],
        "identified_full_rank": fit.rank == A_s.shape[-1] + B_s.shape[-1],
        "identified_condition": fit.condition,
        "mismatch_known": residual[0],
        "mismatch_identified": residual[1],
    }
    return out


class Evaluator(NamedTuple):
    """A controller's sweep: ``context(env, config, folder)`` once per sweep, then
    ``per_fault(env, config, context, fault)`` vmapped over faults. ``per_fault`` may
    read only the config fields named in ``static_fields`` (they key its compile cache).
    ``extras(env, config)`` gives arrays saved once beside the per-fault ones.
    """

    context: Callable
    per_fault: Callable
    static_fields: tuple[str, ...]
    extras: Callable | None = None


EVALUATORS: dict[str, Evaluator] = {
    "lqr": Evaluator(_lqr_context, lqr_fault, ("buffer_episodes",)),
    "mpc": Evaluator(
        sweep_mpc.mpc_context, sweep_mpc.mpc_fault, ("buffer_episodes", "seed")
    ),
    "ppo": Evaluator(
        sweep_ppo.ppo_context,
        sweep_ppo.ppo_fault,
        ("buffer_episodes", "budget_scale", "seed"),
        lambda env, config: {"curve_steps": sweep_ppo.curve_steps(env, config)},
    ),
}

_COMPILED: dict[tuple, Callable] = {}


def chunk_evaluator(env: Env, config: SweepConfig) -> Callable:
    """``jit(vmap(per_fault))`` for ``config``'s controller, compiled once per setting."""
    evaluator = EVALUATORS[config.controller]
    key = (
        config.controller,
        env,
        *(getattr(config, f) for f in evaluator.static_fields),
    )
    if key not in _COMPILED:
        per_fault = lambda context, fault: evaluator.per_fault(
            env, config, context, fault
        )  # noqa: E731
        _COMPILED[key] = jax.jit(jax.vmap(per_fault, in_axes=(None, 0)))
    return _COMPILED[key]


# --------------------------------------------------------------------------------------
# The outer loop (NOT jitted): chunks on disk, resume, progress, summary
# --------------------------------------------------------------------------------------


class ChunkError(ValueError):
    """A chunk file on disk is unreadable or belongs to a different sweep."""


def _save_chunk(path: Path, arrays: dict, meta: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp.npz")
    os.close(fd)
    np.savez(tmp, __meta__=np.asarray(json.dumps(meta)), **arrays)
    os.replace(tmp, path)


def _load_chunk(path: Path, meta: dict) -> dict:
    try:
        with open(path, "rb") as file, np.load(file) as data:
            stored = json.loads(str(data["__meta__"]))
            arrays = {k: data[k] for k in data.files if k != "__meta__"}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as error:
        raise ChunkError(
            f"chunk file {path} is corrupt ({type(error).__name__}: {error}); delete it "
            "and rerun the same command to recompute it"
        ) from None
    if stored != meta:
        raise ChunkError(
            f"chunk file {path} belongs to a different sweep ({stored} != {meta}); use "
            "another --out or delete the folder"
        )
    return arrays


def _sharded(tree, devices: int):
    if devices == 1:
        return tree
    available = jax.local_devices()
    if devices > len(available):
        raise ValueError(
            f"--devices {devices} but only {len(available)} local device(s); on CPU set "
            f"XLA_FLAGS=--xla_force_host_platform_device_count={devices}"
        )
    mesh = jax.sharding.Mesh(np.array(available[:devices]), ("faults",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("faults"))
    return jax.device_put(tree, sharding)


def print_progress(
    label: str, done: int, total: int, faults_done: int, faults: int, elapsed: float
) -> None:
    """The default ``progress_fn``: one line per finished chunk, with an ETA."""
    eta = elapsed / max(done, 1) * (total - done)
    line = (
        f"[{label}] chunk {done}/{total} ({faults_done}/{faults} faults) "
        f"{elapsed:.1f} s elapsed, ETA {eta:.1f} s"
    )
    if sys.stderr.isatty():  # one line redrawn in place; a log gets a line per chunk
        print(
            "\r" + line, end="\n" if done == total else "", file=sys.stderr, flush=True
        )
    else:
        print(line, file=sys.stderr, flush=True)


def run_sweep(
    config: SweepConfig,
    out: Path,
    progress_fn: Callable | None = print_progress,
    *,
    process_index: int = 0,
    process_count: int = 1,
    poll_s: float = 5.0,
) -> dict | None:
    """Run (or resume) one sweep; returns its summary and writes arrays and summary.

    Files under ``out/<system>/<controller>/``: ``chunks/chunk_#####.npz`` (one per
    chunk, written atomically), then ``arrays.npz`` (all faults) and ``summary.json``.
    ``progress_fn(label, chunks_done, chunks, faults_done, faults, elapsed_s)`` is
    called after each chunk (``None``: silent).

    Several processes (hosts) sharing ``out`` split the chunks: process ``k`` of ``P``
    computes chunks ``i`` with ``i % P == k``. Process 0 then waits for the others'
    chunk files (polling every ``poll_s`` s) and writes the arrays and summary; the
    others return ``None`` once their share is on disk.
    """
    if not 0 <= process_index < process_count:
        raise ValueError(
            f"process_index must be in [0, {process_count}), got {process_index}"
        )
    env = make(config.system, config.preset)
    faults = fault_families.sample(
        config.family, env.system, config.faults, config.seed
    )
    magnitude = np.asarray(fault_families.magnitude(faults))
    faults = jax.tree.map(np.asarray, faults)  # chunks are sliced and padded host-side
    total = faults.F_A.shape[0]
    folder = Path(out) / config.system / config.controller
    evaluate_chunk = chunk_evaluator(env, config)
    context = None
    size = config.chunk_size
    n_chunks = -(-total // size)
    t0 = time.perf_counter()
    chunks, others = {}, {}
    for i in range(n_chunks):
        path = folder / "chunks" / f"chunk_{i:05d}.npz"
        chunk = jax.tree.map(lambda a: a[i * size : (i + 1) * size], faults)
        count = chunk.F_A.shape[0]
        meta = {
            "fingerprint": config.fingerprint(),
            "chunk": i,
            "faults": count,
            "fault_sha256": hashlib.sha256(
                np.asarray(chunk.F_A).tobytes() + np.asarray(chunk.F_B).tobytes()
            ).hexdigest()[:16],
        }
        if path.exists():
            chunks[i] = _load_chunk(path, meta)
        elif i % process_count != process_index:
            others[i] = (path, meta)
            continue
        else:
            if context is None:
                context = EVALUATORS[config.controller].context(env, config, folder)
            padded = jax.tree.map(
                lambda a: np.concatenate([a, np.repeat(a[-1:], size - count, 0)]), chunk
            )
            result = evaluate_chunk(context, _sharded(padded, config.devices))
            arrays = {k: np.asarray(v)[:count] for k, v in result.items()}
            _save_chunk(path, arrays, meta)
            chunks[i] = arrays
        if progress_fn is not None:
            progress_fn(
                f"{config.system}/{config.controller}",
                i + 1,
                n_chunks,
                min((i + 1) * size, total),
                total,
                time.perf_counter() - t0,
            )
    if process_index != 0:
        return None
    while others:  # chunks of other processes: wait until they are on disk
        for i, (path, meta) in list(others.items()):
            if path.exists():
                chunks[i] = _load_chunk(path, meta)
                del others[i]
        if others:
            time.sleep(poll_s)
    chunks = [chunks[i] for i in range(n_chunks)]
    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    arrays["F_A"], arrays["F_B"] = np.asarray(faults.F_A), np.asarray(faults.F_B)
    arrays["fault_magnitude"] = magnitude
    extras = EVALUATORS[config.controller].extras
    if extras is not None:
        arrays |= {k: np.asarray(v) for k, v in extras(env, config).items()}
    np.savez(folder / "arrays.npz", **arrays)
    summary = summarise(arrays) | {
        "config": dataclasses.asdict(config),
        "wall_time_s": round(time.perf_counter() - t0, 2),
    }
    (folder / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def _describe(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"count": 0}
    return {"count": int(finite.size), "mean": float(finite.mean())} | {
        f"q{int(q * 100):02d}": float(np.quantile(finite, q)) for q in QUANTILES
    }


def summarise(arrays: dict) -> dict:
    """Medians, quantiles, positive-transfer rates and flag counts of a sweep's arrays.

    For an RL sweep also the asymptotic improvement of ``pi_t^-`` and ``pi_t^+`` over
    ``pi_s*`` and their time to threshold (first logged step whose ``ep_rew_mean``
    reaches ``J_s + 0.9 (J_oracle - J_s)``; censored when never).
    """
    J = {
        k[len("returns_") :]: arrays[k].mean(-1)
        for k in arrays
        if k.startswith("returns_")
    }
    oracle_ok = arrays["oracle_valid"].astype(bool)
    summary = {
        "faults": int(J["source"].shape[0]),
        "mean_return": {k: _describe(v) for k, v in J.items()},
    }
    for variant in ("transfer_known", "transfer_identified"):
        jump = np.asarray(metrics.jumpstart(J[variant], J["source"]))
        normalised = np.asarray(
            metrics.normalised_jumpstart(J[variant], J["source"], J["oracle"])
        )
        summary[variant] = {
            "jumpstart": _describe(jump),
            "normalised_jumpstart": _describe(np.where(oracle_ok, normalised, np.nan)),
            "positive_transfer_rate": float(
                metrics.positive_transfer_rate(J[variant], J["source"])
            ),
        }
    if "certainty_equivalent" in J:
        summary["transfer_identified"]["beats_certainty_equivalent_rate"] = float(
            np.mean(J["transfer_identified"] > J["certainty_equivalent"])
        )
    if "curve_steps" in arrays:
        summary["fine_tuning"] = {}
        for variant in ("pi_s_star", "pi_t_minus", "pi_t_plus"):
            step, reached = metrics.time_to_threshold(
                arrays[f"curve_{variant}"],
                arrays["curve_steps"],
                J["source"],
                J["oracle"],
            )
            step, reached = np.asarray(step), np.asarray(reached) & oracle_ok
            entry = {
                "time_to_threshold": _describe(np.where(reached, step, np.nan)),
                "censored": int(np.sum(~reached)),
            }
            if variant != "pi_s_star":
                entry["asymptotic_improvement"] = _describe(
                    np.asarray(
                        metrics.asymptotic_improvement(J[variant], J["pi_s_star"])
                    )
                )
            summary["fine_tuning"][variant] = entry
    flags = {k: int(np.sum(arrays[k])) for k in arrays if k.startswith("diverged_")}
    flags["oracle_invalid"] = int(np.sum(~oracle_ok))
    if "certainty_equivalent_valid" in arrays:
        flags["certainty_equivalent_invalid"] = int(
            np.sum(~arrays["certainty_equivalent_valid"].astype(bool))
        )
    flags["identification_rank_deficient"] = int(
        np.sum(~arrays["identified_full_rank"].astype(bool))
    )
    summary["flags"] = flags
    return summary

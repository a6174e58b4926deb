"""How far a rerun sweep is from the committed one, and whether the faults that moved
are the ones float32 cannot pin down.

Issue 11 lets results change only within float32 round-off. For every
``system/controller`` pair in both folders this reports, per policy, how many faults'
mean returns moved by more than 1e-3 and 1e-2 (relative), and the largest change of
any shared rate against pi_s (positive / tie / harmful). With ``--precision-check``
it then runs pi_s's evaluation episodes of an LQR pair (the source gain, clipped, the
sweep's evaluation states) in float32 and in float64 on a sample of the moved faults
and of the others: if the moved faults are those whose float32 return is off its
float64 value by as much, the rerun moved within round-off.

    python benchmarks/sweep_agreement.py OLD_FOLDER NEW_FOLDER --precision-check \\
        --out results/benchmarks/sweep_agreement_rotation_scale_random.json

With ``--ulp-check`` it reruns each LQR pair's sweep (``NEW_FOLDER``'s settings, this
checkout) twice in one process, once with the identification buffers' start states
moved by one float32 ulp: how many faults that moves is the pipeline's own round-off
level, against which the rerun's counts are read (pin the process to one CPU for the
spacecraft, ``taskset -c 0``: docs/safety.md, "The hang, diagnosed").

``OLD_FOLDER`` e.g. a ``git worktree`` of the committed results; each folder is a
sweep's ``--out``.
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import finish, provenance  # noqa: E402

THRESHOLDS = (1e-3, 1e-2)
OUTCOMES = ("positive", "tie", "harmful")


def _relative(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    old, new = np.asarray(old, np.float64), np.asarray(new, np.float64)
    return np.abs(new - old) / np.maximum(np.abs(old), 1e-6)


def pair_agreement(old: Path, new: Path) -> dict:
    """Per policy: faults whose mean return moved, and the largest rate change; where
    both ran the strategies, also faults whose gate choice or structured-fit rank
    differ, and per candidate the largest relative move of its forecast mean."""
    with np.load(old / "arrays.npz") as a, np.load(new / "arrays.npz") as b:
        shared = set(a.files) & set(b.files)
        returns = {
            k.removeprefix("returns_"): _relative(a[k].mean(-1), b[k].mean(-1))
            for k in sorted(shared)
            if k.startswith("returns_")
        }
        differ = {
            f"faults_{k}_differs": int((a[k] != b[k]).sum())
            for k in ("selected_choice", "structured_rank")
            if k in shared
        }
        forecasts = {
            k.removeprefix("forecast_"): float(_relative(a[k], b[k]).max())
            for k in sorted(shared)
            if k.startswith("forecast_")
            and a[k].ndim == 1
            and not k.endswith(("_low", "_high"))
        }
    moved = {
        name: {f"above_{t:g}": int((rel > t).sum()) for t in THRESHOLDS}
        | {"largest": float(rel.max())}
        for name, rel in returns.items()
    }
    rates = [
        json.loads((f / "summary.json").read_text())["versus_source"]
        for f in (old, new)
    ]
    largest_rate_change = max(
        abs(rates[1][p][o]["rate"] - rates[0][p][o]["rate"])
        for p in set(rates[0]) & set(rates[1])
        for o in OUTCOMES
    )
    faults = len(next(iter(returns.values())))
    strategies = differ | ({"largest_forecast_move": forecasts} if forecasts else {})
    return {"faults": faults, "mean_return_moved": moved,
            "largest_rate_change": largest_rate_change} | strategies  # fmt: skip


def precision_check(system: str, old: Path, new: Path, sample: int, seed: int) -> dict:
    """pi_s's evaluation episodes in float32 and float64 on moved and unmoved faults."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxtransfer import tasks
    from jaxtransfer.control import linear_feedback, lqr
    from jaxtransfer.env import initial_states
    from jaxtransfer.faults import Fault
    from jaxtransfer.rollout import episode_returns
    from jaxtransfer.systems.base import linearize

    with np.load(old / "arrays.npz") as a, np.load(new / "arrays.npz") as b:
        x, y = a["returns_source"], b["returns_source"]
        F_A, F_B = a["F_A"], a["F_B"]
    config = json.loads((new / "summary.json").read_text())["config"]
    env = tasks.make(system, config["preset"])
    A_s, B_s = linearize(env.system)
    K_s = lqr(A_s, B_s, env.Q, env.R)[0]
    x0s = initial_states(env, env.eval_episodes, config["seed"])
    moved = (_relative(x, y) > THRESHOLDS[0]).any(-1)

    def returns(dtype, index):
        cast = lambda t: jax.tree.map(lambda v: jnp.asarray(v, dtype), t)  # noqa: E731
        params, K, starts = cast(env.system.nominal_params), cast(K_s), cast(x0s)
        run = jax.jit(
            jax.vmap(
                lambda fa, fb: episode_returns(
                    env, linear_feedback, K, Fault(F_A=fa, F_B=fb), starts, params
                )
            )
        )
        return np.asarray(run(cast(F_A[index]), cast(F_B[index])), np.float64)

    rng = np.random.default_rng(seed)
    out = {"episodes_moved_above": THRESHOLDS[0], "faults_moved": int(moved.sum())}
    for name, pool in (
        ("moved", np.flatnonzero(moved)),
        ("unmoved", np.flatnonzero(~moved)),
    ):
        if pool.size == 0:
            continue
        index = np.sort(rng.choice(pool, size=min(sample, pool.size), replace=False))
        off = _relative(returns(jnp.float64, index), returns(jnp.float32, index))
        off = off > THRESHOLDS[0]
        out[name] = {
            "sampled_faults": int(index.size),
            "episodes_float32_off_float64": round(float(off.mean()), 4),
            "faults_with_such_an_episode": round(float(off.any(-1).mean()), 4),
        }
    return out


def ulp_check(new: Path) -> dict:
    """Per policy, faults whose mean return moves by more than each threshold when
    the buffer's start states move by one ulp (the sweep of ``new``'s settings)."""
    import jax
    import jax.numpy as jnp

    from jaxtransfer import tasks
    from jaxtransfer.experiments import SweepConfig, controller
    from jaxtransfer.experiments.runner import chunk_evaluator, sweep_faults

    config = SweepConfig(**json.loads((new / "summary.json").read_text())["config"])
    env = tasks.make(config.system, config.preset)
    context = controller(config.controller).context(env, config, None)
    starts = np.asarray(context["x0s_buffer"])
    moved = context | {
        "x0s_buffer": jnp.asarray(np.nextafter(starts, np.float32(np.inf)))
    }
    faults = sweep_faults(config)
    evaluate = chunk_evaluator(env, config)

    def mean_returns(ctx) -> dict:
        parts = []
        for start in range(0, config.faults, config.chunk_size):
            index = np.arange(start, min(start + config.chunk_size, config.faults))
            chunk = jax.tree.map(lambda a: jnp.asarray(a[index]), faults)
            out = evaluate(ctx, chunk, index.astype(np.int32))
            parts.append(
                {k: np.asarray(v) for k, v in out.items() if k.startswith("returns_")}
            )
        return {k: np.concatenate([p[k] for p in parts]).mean(-1) for k in parts[0]}

    base, perturbed = mean_returns(context), mean_returns(moved)
    out = {}
    for key in base:
        rel = _relative(base[key], perturbed[key])
        out[key.removeprefix("returns_")] = {
            **{f"above_{t}": int((rel > t).sum()) for t in THRESHOLDS},
            "largest": float(rel.max()),
        }
    return {"buffer_starts_plus_one_ulp": out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--precision-check", action="store_true")
    parser.add_argument("--ulp-check", action="store_true")
    parser.add_argument("--sample", type=int, default=256, help="faults per group")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    pairs = sorted(
        p.parent.relative_to(args.new).as_posix()
        for p in args.new.glob("*/*/arrays.npz")
        if (args.old / p.relative_to(args.new)).is_file()
    )
    if not pairs:
        parser.error(f"{args.old} and {args.new} share no system/controller arrays")
    result = provenance() | {"old": str(args.old), "new": str(args.new), "pairs": {}}
    for pair in pairs:
        entry = pair_agreement(args.old / pair, args.new / pair)
        system, controller = pair.split("/")
        if args.precision_check and controller == "lqr":
            entry["precision_check"] = precision_check(
                system, args.old / pair, args.new / pair, args.sample, args.seed
            )
        if args.ulp_check and controller == "lqr":
            entry["ulp_check"] = ulp_check(args.new / pair)
        result["pairs"][pair] = entry
        print(pair, json.dumps(entry), flush=True)
    if args.out:
        args.out.write_text(json.dumps(finish(result), indent=1) + "\n")


if __name__ == "__main__":
    main()

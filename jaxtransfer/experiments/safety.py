"""What the gate buys, from a sweep's saved arrays: harm, captured gain, forecasts.

Host-side NumPy on ``arrays.npz`` (the strategies' returns, forecasts, bootstrap draws
and choices); nothing is simulated. :func:`report` is the strategies' entry in
``summary.json``; :func:`regate` re-runs the gate offline for another margin, and
:func:`tune` chooses the margin and the interval width on a tuning sweep (a seed the
evaluation faults were not drawn with), the only place they are chosen
(:mod:`~jaxtransfer.experiments.tune_gate` runs it on a folder of sweeps).
"""

from pathlib import Path

import numpy as np

from jaxtransfer import metrics
from jaxtransfer.experiments.gate import sampling_factor
from jaxtransfer.experiments.strategies import CANDIDATES

ARRAY_NAMES = {"plain": "transfer_identified", "ce": "certainty_equivalent"}
"""The arrays of the candidates the experiments already evaluate under other names."""
HARM_TARGET = 0.005
"""The gate's target: harmful on at most 0.5 % of faults."""


def _name(candidate: str) -> str:
    return ARRAY_NAMES.get(candidate, candidate)


def candidates_in(arrays: dict) -> list[str]:
    """The candidates a sweep forecast, in :data:`CANDIDATES`' order."""
    return [c for c in CANDIDATES if f"forecast_{c}" in arrays]


def keep_where_undetermined(arrays: dict, choice: np.ndarray, min_rank: int):
    """``choice`` with ``pi_s`` kept (``-1``) where the structured fit's rank is below
    ``min_rank``, as a gate with ``GateSettings.min_rank`` does (0: ``choice``)."""
    if not min_rank:
        return choice
    return np.where(arrays["structured_rank"] < min_rank, -1, choice)


def regate(
    arrays: dict, margin: float, min_rank: int = 0, episodes: int = 0
) -> np.ndarray:
    """The gate's choice per fault for ``margin`` (``-1``: keep ``pi_s``), as the
    sweep's gate computes it (:func:`~jaxtransfer.experiments.gate.select`),
    keeping ``pi_s`` below ``min_rank``; ``episodes > 0``: the predictive gate's
    spread, over that many evaluation episodes."""
    names = candidates_in(arrays)
    paired = lambda kind: np.stack(  # noqa: E731  (N, C, K or B), paired with pi_s
        [
            arrays[f"forecast_{c}_{kind}"] - arrays[f"forecast_source_{kind}"]
            for c in names
        ],
        1,
    )
    gains, draws = paired("returns"), paired("draws")
    samples = sampling_factor(gains.shape[-1], episodes)
    sigma = np.sqrt(draws.var(-1) + gains.var(-1) * samples)
    lower = gains.mean(-1) - margin * sigma
    lower = np.where(np.isfinite(lower), lower, -np.inf)
    best = lower.argmax(1)
    tau = metrics.tolerance(arrays["forecast_source"])
    choice = np.where(lower[np.arange(len(best)), best] > tau, best, -1)
    return keep_where_undetermined(arrays, choice, min_rank)


def realised(arrays: dict, choice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(J, diverged)`` per fault of the policy ``choice`` deploys."""
    names = ["source", *(_name(c) for c in candidates_in(arrays))]
    J = np.stack([arrays[f"returns_{n}"].mean(-1) for n in names], 1)
    D = np.stack([arrays[f"diverged_{n}"] for n in names], 1)
    rows = np.arange(len(choice))
    return J[rows, choice + 1], D[rows, choice + 1]


def by_candidate(arrays: dict, choice: np.ndarray) -> dict:
    """Per candidate, where the gate's ``choice`` goes wrong: the faults it deploys
    the candidate on, those of them where that is harmful, and the median error of
    its forecast jumpstart (forecast less realised, on faults where neither it nor
    ``pi_s`` diverged), over every fault and over those it is deployed on (``None``:
    none)."""
    J_s, D_s = arrays["returns_source"].mean(-1), arrays["diverged_source"]
    J_sel, D_sel = realised(arrays, choice)
    harmful = metrics.outcomes(J_sel, J_s, D_sel, D_s) == metrics.HARMFUL
    median = lambda x: float(np.median(x)) if x.size else None  # noqa: E731
    out = {}
    for i, c in enumerate(candidates_in(arrays)):
        J, D = arrays[f"returns_{_name(c)}"].mean(-1), arrays[f"diverged_{_name(c)}"]
        error = (arrays[f"forecast_{c}"] - arrays["forecast_source"]) - (J - J_s)
        bounded, deployed = ~D & ~D_s, choice == i
        out[c] = {
            "deployed": int(deployed.sum()),
            "harmful": int(np.sum(deployed & harmful)),
            "forecast_error": median(error[bounded]),
            "forecast_error_deployed": median(error[bounded & deployed]),
        }
    return out


def _ranks(values: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean rank)."""
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values))
    ranks[order] = np.arange(len(values))
    sorted_values = values[order]
    starts = np.flatnonzero(np.r_[True, sorted_values[1:] != sorted_values[:-1]])
    ends = np.r_[starts[1:], len(values)]
    for a, b in zip(starts, ends, strict=True):
        ranks[order[a:b]] = 0.5 * (a + b - 1)
    return ranks


def spearman(a: np.ndarray, b: np.ndarray) -> float | None:
    """Spearman's rank correlation of ``a`` and ``b`` (``None`` below 3 points)."""
    if len(a) < 3:
        return None
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    if ra.std() == 0 or rb.std() == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def report(
    arrays: dict,
    margin: float | None = None,
    min_rank: int = 0,
    predictive: bool = False,
) -> dict:
    """The strategies' summary: the gate's harmful / positive / tie rates against
    ``pi_s`` (intervals as every rate), the mean captured gain ``clip((J_sel - J_s) /
    (J_best - J_s), 0, 1)`` and the keep rate on faults where the hindsight-best
    candidate beats ``pi_s`` by the tolerance, the choices, and per candidate its
    forecast's Spearman correlation with the realised jumpstart (faults outside the tie
    band, neither diverged) and its interval's coverage of the realised return.

    ``margin`` re-gates offline (:func:`regate`); the sweep's own choice otherwise.
    ``min_rank`` keeps ``pi_s`` where the structured fit's rank is below it
    (:func:`keep_where_undetermined`); ``predictive`` re-gates with the spread over
    the sweep's evaluation episodes (``--gate-predictive``).
    """
    names = candidates_in(arrays)
    if not names or "selected_choice" not in arrays:
        return {}
    if margin is None:
        choice = keep_where_undetermined(arrays, arrays["selected_choice"], min_rank)
    else:
        episodes = arrays["returns_source"].shape[-1] if predictive else 0
        choice = regate(arrays, margin, min_rank, episodes)
    J_s, D_s = arrays["returns_source"].mean(-1), arrays["diverged_source"]
    J_sel, D_sel = realised(arrays, choice)
    J = {c: arrays[f"returns_{_name(c)}"].mean(-1) for c in names}
    D = {c: arrays[f"diverged_{_name(c)}"] for c in names}
    tau = metrics.tolerance(J_s)
    bounded = {c: np.where(D[c], -np.inf, J[c]) for c in names}
    best = np.max(np.stack(list(bounded.values())), 0)
    room = (best > J_s + tau) & ~D_s
    captured = np.clip((J_sel - J_s) / np.where(room, best - J_s, 1.0), 0.0, 1.0)
    captured = np.where(D_sel, 0.0, captured)
    out = {
        "margin": margin,
        "selected_vs_source": metrics.outcome_rates(
            metrics.outcomes(J_sel, J_s, D_sel, D_s)
        ),
        "faults_with_a_better_candidate": int(room.sum()),
        "captured_gain": {
            "mean": float(captured[room].mean()) if room.any() else None,
            "ci": metrics.bootstrap_interval(captured[room]),
        },
        "keeps_pi_s_where_a_candidate_is_better": metrics.rate(choice[room] == -1),
        "choices": {
            name: int(np.sum(choice == i))
            for i, name in enumerate(["keep", *names], -1)
        },
        "forecasts": {},
    }
    episodes = arrays["returns_source"].shape[-1]
    for c in names:
        real_jump = J[c] - J_s
        fore_jump = arrays[f"forecast_{c}"] - arrays["forecast_source"]
        clear = (np.abs(real_jump) > tau) & ~D[c] & ~D_s
        low, high = arrays[f"forecast_{c}_low"], arrays[f"forecast_{c}_high"]
        out["forecasts"][c] = {
            "spearman_jumpstart": spearman(fore_jump[clear], real_jump[clear]),
            "faults_outside_the_tie_band": int(clear.sum()),
            "coverage": metrics.rate((J[c] >= low) & (J[c] <= high)),
            "episodes": episodes,
        }
    return out


def summary(arrays: dict) -> dict:
    """A classical experiment's summary entry: ``{"strategies": report(arrays)}`` where
    the sweep ran the strategies, else nothing."""
    entry = report(arrays)
    return {"strategies": entry} if entry else {}


def coverage_at(arrays: dict, width: float) -> dict[str, float]:
    """Per candidate, the share of faults whose realised mean return lies in the
    forecast interval of ``width`` (recomputed from the saved draws)."""
    episodes = arrays["returns_source"].shape[-1]
    out = {}
    for c in candidates_in(arrays):
        returns = arrays[f"forecast_{c}_returns"]
        sampling = returns.var(-1) * sampling_factor(returns.shape[-1], episodes)
        sigma = np.sqrt(arrays[f"forecast_{c}_draws"].var(-1) + sampling)
        J = arrays[f"returns_{_name(c)}"].mean(-1)
        out[c] = float(np.mean(np.abs(J - returns.mean(-1)) <= width * sigma))
    return out


def harm_count(arrays: dict, margin: float, predictive: bool = False) -> tuple:
    """``(harmful, faults)``: how many faults the gate at ``margin`` makes harmful,
    of those not excluded (both diverged), as :func:`report` counts its rate."""
    episodes = arrays["returns_source"].shape[-1] if predictive else 0
    J_sel, D_sel = realised(arrays, regate(arrays, margin, 0, episodes))
    outcome = metrics.outcomes(
        J_sel, arrays["returns_source"].mean(-1), D_sel, arrays["diverged_source"]
    )
    harmful = int(np.sum(outcome == metrics.HARMFUL))
    return harmful, int(np.sum(outcome != metrics.EXCLUDED))


def tune(
    paths: list[Path], predictive: bool = False, confidence: float | None = None
) -> dict:
    """The margin and width on a tuning sweep's ``arrays.npz`` files: the smallest
    margin whose gate (``predictive``: with the spread over the evaluation episodes)
    is harmful on at most :data:`HARM_TARGET` of the faults in every file (from a
    grid; its largest, with ``harm_target_met`` false, where none is), and the width
    whose intervals cover closest to 90 % of the faults over all candidates and files
    (``coverage``: that mean). With ``confidence``, the margin is the smallest whose
    harm's exact upper bound at that confidence
    (:func:`~jaxtransfer.metrics.binomial_upper`) is within the target in every file,
    so that a rate measured on a tuning seed's few harmful faults is not taken at
    face value (``harm_bound_by_margin``: those bounds)."""
    sweeps = {}
    for path in paths:
        with np.load(path) as data:
            sweeps[str(path)] = {k: data[k] for k in data.files}
    margins = np.round(np.arange(0.0, 6.01, 0.25), 2)
    counts = {
        float(m): {p: harm_count(a, float(m), predictive) for p, a in sweeps.items()}
        for m in margins
    }
    harms = {m: {p: k / n for p, (k, n) in c.items()} for m, c in counts.items()}
    judged = harms
    if confidence is not None:
        judged = {
            m: {p: metrics.binomial_upper(k, n, confidence) for p, (k, n) in c.items()}
            for m, c in counts.items()
        }
    safe = [m for m, h in judged.items() if max(h.values()) <= HARM_TARGET]
    margin = min(safe) if safe else float(margins[-1])  # target missed: the largest
    widths = np.round(np.arange(0.25, 8.01, 0.05), 2)
    coverage = {
        float(w): float(
            np.mean([v for a in sweeps.values() for v in coverage_at(a, w).values()])
        )
        for w in widths
    }
    width = min(coverage, key=lambda w: abs(coverage[w] - 0.9))
    return {
        "margin": margin,
        "predictive": predictive,
        "width": width,
        "harm_target_met": bool(safe),
        "coverage": coverage[width],
        "harmful_by_margin": harms,
        **(
            {}
            if confidence is None
            else {"confidence": confidence, "harm_bound_by_margin": judged}
        ),
        "coverage_by_width": coverage,
        "files": list(sweeps),
    }

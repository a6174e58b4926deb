"""Summaries of a sweep's arrays: ``summary.json`` and its Markdown table.

Every rate follows :mod:`jaxtransfer.metrics`: one tolerance, divergence as an outcome
(faults where both compared policies diverged are left out and counted), and seeded
bootstrap intervals; comparisons between two deployed policies are paired per fault.
"""

import json
from pathlib import Path

import numpy as np

from jaxtransfer import metrics

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
TRANSFERS = ("transfer_known", "transfer_identified")
"""The deployed transforms every controller evaluates."""
COMPARISONS = (("transfer_identified", "certainty_equivalent"),)
"""Paired comparisons between deployed policies, where both exist."""


def describe(values: np.ndarray) -> dict:
    """Count, mean and quantiles of the finite entries of ``values``."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return {"count": 0}
    return {"count": int(finite.size), "mean": float(finite.mean())} | {
        f"q{int(q * 100):02d}": float(np.quantile(finite, q)) for q in QUANTILES
    }


def policy_means(arrays: dict) -> tuple[dict, dict]:
    """``({policy: J (N,)}, {policy: diverged (N,)})`` from ``returns_<policy>: (N, E)``
    and ``diverged_<policy>`` (False where a policy has no flag)."""
    J = {k[8:]: arrays[k].mean(-1) for k in arrays if k.startswith("returns_")}
    J.pop("source_nominal", None)
    D = {
        name: np.asarray(arrays.get(f"diverged_{name}", np.zeros(len(J[name]), bool)))
        for name in J
    }
    return J, D


def versus(J: dict, D: dict, policy: str, reference: str, J_oracle=None, valid=None):
    """``policy`` against ``reference`` on the same faults: outcome rates, and the
    median jumpstart over faults where neither diverged; with an oracle, also the
    median normalised jumpstart where the gap is defined."""
    entry = metrics.outcome_rates(
        metrics.outcomes(J[policy], J[reference], D[policy], D[reference])
    )
    bounded = ~D[policy] & ~D[reference]
    entry["jumpstart"] = metrics.median(
        metrics.jumpstart(J[policy], J[reference])[bounded]
    )
    if J_oracle is not None:
        defined = metrics.gap_defined(J[reference], J_oracle, valid)
        normalised = metrics.normalised_jumpstart(
            J[policy], J[reference], J_oracle, valid
        )
        entry["normalised_jumpstart"] = metrics.median(normalised[defined])
        entry["normalised_jumpstart"]["undefined_faults"] = int((~defined).sum())
    return entry


def dither_cost(arrays: dict) -> dict:
    """What the buffer's excitation costs on ``P_t``: per fault, the mean over buffer
    episodes of ``J_undithered - J_dithered``, absolute and relative to
    ``|J_undithered|``: medians with intervals over the faults where it is finite, and
    the count of those left out."""
    J, J_plain = arrays["buffer_returns"], arrays["buffer_returns_undithered"]
    lost = (J_plain - J).mean(-1)
    relative = lost / np.maximum(np.abs(J_plain.mean(-1)), metrics.ABS_TOL)
    finite = np.isfinite(relative)
    return {
        "relative_return_lost": metrics.median(relative[finite]),
        "return_lost": metrics.median(lost[finite]),
        "excluded_not_finite": int((~finite).sum()),
    }


def summarise(arrays: dict, controller_summary=None) -> dict:
    """The sweep's aggregates: per deployed policy against ``pi_s`` (positive, tie and
    harmful rates with intervals, median jumpstart and normalised jumpstart), paired
    comparisons, the oracle's validity, flag counts, and the quantiles of every
    policy's mean return. ``controller_summary(arrays) -> dict``, a controller's own
    entries (:attr:`~jaxtransfer.experiments.base.Experiment.summary`), is merged in.
    """
    J, D = policy_means(arrays)
    valid = arrays["oracle_valid"].astype(bool)
    summary = {
        "faults": int(J["source"].shape[0]),
        "tolerance": f"{metrics.REL_TOL} |J_s| + {metrics.ABS_TOL}",
        "interval": f"{metrics.CONFIDENCE:.0%} percentile bootstrap over faults, "
        f"{metrics.BOOTSTRAP_SAMPLES} resamples, seed 0",
        "mean_return": {k: describe(v) for k, v in J.items()},
        "oracle_valid": metrics.rate(valid),
    }
    deployed = [p for p in J if p not in ("source", "oracle")]
    summary["versus_source"] = {
        p: versus(J, D, p, "source", J["oracle"], valid) for p in deployed
    }
    summary["paired"] = {
        f"{a}_vs_{b}": versus(J, D, a, b) for a, b in COMPARISONS if a in J and b in J
    }
    if "buffer_returns" in arrays:
        summary["buffer_dither_cost"] = dither_cost(arrays)
    if controller_summary is not None:
        summary |= controller_summary(arrays)
    flags = {f"diverged_{k}": int(v.sum()) for k, v in D.items()}
    flags["oracle_invalid"] = int(np.sum(~valid))
    if "certainty_equivalent_valid" in arrays:
        flags["certainty_equivalent_invalid"] = int(
            np.sum(~arrays["certainty_equivalent_valid"].astype(bool))
        )
    flags["identification_rank_deficient"] = int(
        np.sum(~arrays["identified_full_rank"].astype(bool))
    )
    summary["flags"] = flags
    return summary


def _rate(entry: dict | None) -> str:
    """``"0.55 [0.52, 0.58]"`` from a :func:`~jaxtransfer.metrics.rate`; "n/a" where
    it counted no fault, "–" where there is none."""
    if not entry:
        return "–"
    if entry.get("rate") is None:
        return "n/a"
    low, high = entry["ci"]
    return f"{entry['rate']:.3f} [{low:.3f}, {high:.3f}]"


def _value(number: float | None) -> str:
    """``number`` to three decimals, or "n/a" where no fault counted (every fault of
    the sweep excluded, as when both policies diverge on all of them)."""
    return "n/a" if number is None else f"{number:.3f}"


def _median(entry: dict | None) -> str:
    if not entry:
        return "–"
    if entry.get("median") is None:
        return "n/a"
    low, high = entry["ci"]
    return f"{entry['median']:.3f} [{low:.3f}, {high:.3f}]"


def summary_table(paths: list[Path]) -> str:
    """A Markdown table of the ``summary.json`` files at ``paths``
    (``<system>/<controller>/summary.json``): per deployed transform its positive and
    harmful rates against ``pi_s`` and median normalised jumpstart, with 95 %
    intervals; cells that do not apply show "–"."""
    lines = [
        "| system | controller | faults | π_t known: positive | harmful | median "
        "normalised jumpstart | π_t identified: positive | harmful | identified vs CE: "
        "better | worse | excluded (both diverged) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in paths:
        s = json.loads(Path(path).read_text())
        known = s["versus_source"]["transfer_known"]
        ident = s["versus_source"]["transfer_identified"]
        ce = s["paired"].get("transfer_identified_vs_certainty_equivalent", {})
        excluded = known["excluded_both_diverged"], ident["excluded_both_diverged"]
        lines.append(
            f"| {Path(path).parent.parent.name} | {Path(path).parent.name} | "
            f"{s['faults']} | {_rate(known['positive'])} | {_rate(known['harmful'])} | "
            f"{_median(known.get('normalised_jumpstart'))} | "
            f"{_rate(ident['positive'])} | {_rate(ident['harmful'])} | "
            f"{_rate(ce.get('positive'))} | {_rate(ce.get('harmful'))} | "
            f"{excluded[0]} / {excluded[1]} |"
        )
    return "\n".join(lines) + "\n"


STRATEGY_ARRAYS = {"plain": "transfer_identified", "ce": "certainty_equivalent"}
"""The strategies the summary's ``versus_source`` keys under other names."""


def _holding(paths: list[Path], key: str):
    """``(path, summary)`` of each ``summary.json`` at ``paths`` with a ``key`` entry."""
    for path in paths:
        summary = json.loads(Path(path).read_text())
        if summary.get(key):
            yield Path(path), summary


def strategy_table(paths: list[Path]) -> str:
    """A Markdown table of the safe-adaptation strategies in the ``summary.json``
    files at ``paths`` ("" if none ran them): per sweep each candidate's positive /
    harmful rate against ``pi_s``, then the gate's (``selected``) harmful and positive
    rates, captured gain, keep rate where a candidate beats ``pi_s``, and the worst
    forecast's Spearman correlation and the range of the intervals' coverage."""
    rows = []
    for path, s in _holding(paths, "strategies"):
        gate = s["strategies"]
        versus = s["versus_source"]
        names = list(gate["forecasts"])
        cells = []
        for name in names:
            entry = versus[STRATEGY_ARRAYS.get(name, name)]
            cells.append(
                f"{_value(entry['positive']['rate'])} / "
                f"{_value(entry['harmful']['rate'])}"
            )
        selected = gate["selected_vs_source"]
        rho = [f["spearman_jumpstart"] for f in gate["forecasts"].values()]
        rho = [r for r in rho if r is not None]
        cover = [f["coverage"]["rate"] for f in gate["forecasts"].values()]
        cover = [c for c in cover if c is not None]
        gain = gate["captured_gain"]
        rows.append(
            f"| {Path(path).parent.parent.name} | {Path(path).parent.name} | "
            + " | ".join(cells)
            + f" | {_rate(selected['harmful'])} | {_rate(selected['positive'])} | "
            + _value(gain["mean"])
            + f" | {_rate(gate['keeps_pi_s_where_a_candidate_is_better'])} | "
            + (_value(min(rho)) if rho else "n/a")
            + (f" | {min(cover):.2f}–{max(cover):.2f} |" if cover else " | n/a |")
        )
    if not rows:
        return ""
    header = (
        "| system | controller | "
        + " | ".join(f"{n}: positive / harmful" for n in names)
        + " | selected: harmful | positive | captured gain | keeps π_s | "
        "worst Spearman | coverage |"
    )
    rule = "|" + "---|" * (len(names) + 8)
    return "\n".join([header, rule, *rows]) + "\n"


def _reached(curve: dict, at: int) -> str:
    """The "fraction reached by step" at curve index ``at``, with its interval."""
    if not curve.get("faults"):
        return "–"
    low, high = curve["ci_low"][at], curve["ci_high"][at]
    return f"{curve['fraction'][at]:.3f} [{low:.3f}, {high:.3f}]"


def _steps(entry: dict, budget: float, lower_bound: bool) -> str:
    """A median number of steps with its interval; ``> budget`` where the median is
    not reached, ``>=`` where censored values make it a lower bound."""
    if entry.get("median") is None:
        return f"> {budget:.0f}"
    low, high = entry["ci"]
    prefix = "≥ " if lower_bound else ""
    return f"{prefix}{entry['median']:.0f} [{low:.0f}, {high:.0f}]"


def fine_tuning_table(paths: list[Path]) -> str:
    """A Markdown table of the RL fine-tuning entries in the ``summary.json`` files at
    ``paths`` ("" if none has one), on the faults with a gap (the oracle beats
    ``pi_s`` by the tolerance): how many faults ``pi_s*`` (fine-tuning ``pi_s``)
    brings to the threshold within the budget and its median steps to it; per
    transformed fine-tune (``pi_t^-`` / ``pi_t^+``) the share already at the threshold
    at step 0, the share that reaches it before ``pi_s*``, the median steps saved
    (``≥`` where faults ``pi_s*`` never brought there count the budget, a lower
    bound), and the final outcome against ``pi_s*`` over all faults (those where both
    diverged are excluded and counted)."""
    rows = []
    for path, s in _holding(paths, "fine_tuning"):
        tuning = s["fine_tuning"]
        budget = tuning["budget_steps"]
        curves = tuning["reached_by_step"]
        star = curves["pi_s_star"]
        cells = [
            Path(path).parent.parent.name,
            f"{tuning['faults_with_a_gap']} / {s['faults']}",
            f"{budget:.0f}",
            _reached(star, -1),
            _steps(star.get("median", {}), budget, False),
        ]
        for name in ("pi_t_minus", "pi_t_plus"):
            entry, final = tuning[name], tuning[name]["final_vs_pi_s_star"]
            saved = entry["steps_saved"]
            excluded = final.get("excluded_both_diverged", 0)
            cells += [
                _reached(curves[name], 0),
                _rate(entry["reaches_before_pi_s_star"]),
                _steps(saved, budget, saved["lower_bound_faults"] > 0),
                f"{_rate(final['positive'])} / {_rate(final['harmful'])}"
                + (f" ({excluded} excluded: both diverged)" if excluded else ""),
            ]
        rows.append("| " + " | ".join(cells) + " |")
    if not rows:
        return ""
    per = ("at threshold at step 0", "reaches before π_s*", "median steps saved")
    per += ("final vs π_s*: positive / harmful",)
    header = (
        "| system | faults with a gap | budget (steps) | π_s*: reached by the budget | "
        "π_s*: median steps to threshold | "
        + " | ".join(f"{who}: {what}" for who in ("π_t^-", "π_t^+") for what in per)
        + " |"
    )
    return "\n".join([header, "|" + "---|" * (5 + 2 * len(per)), *rows]) + "\n"

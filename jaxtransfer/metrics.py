r"""Transfer metrics: pure functions of per-fault returns, flags and curves.

The paper defines its metrics only in words; these are our definitions, shared by every
controller and summary. With ``J(pi)`` a policy's mean evaluation return on ``P_t``:

- **Tolerance** ``tau(J_s) = REL_TOL |J_s| + ABS_TOL`` (1 % of ``|J(pi_s)|`` plus a
  floor of 0.01). A deployed policy ``pi`` is **positive** where ``J(pi) > J_s + tau``,
  **harmful** where ``J(pi) < J_s - tau``, and a **tie** in between.
- **Divergence is an outcome.** Where ``pi`` diverged (its state hit the bound) and
  ``pi_s`` did not, ``pi`` is harmful; the reverse is positive; where both diverged the
  fault is **excluded** from the rates, and counted.
- **Jumpstart** ``J(pi_t) - J(pi_s)``; **normalised jumpstart** ``(J(pi_t) - J(pi_s)) /
  (J(pi_oracle) - J(pi_s))``, defined only where the oracle is valid and beats ``pi_s``
  by ``tau`` (elsewhere the ratio changes sign or is noise; those faults are counted).
- **Time to threshold**: the first point of a deterministic evaluation curve (step 0,
  before any fine-tuning, included) at or above ``J_s + 0.9 (J_oracle - J_s)``;
  defined where the oracle is valid and beats ``pi_s`` by ``tau``, and *censored*
  where the curve never reaches it within the budget.
- **Uncertainty**: percentile bootstrap intervals over faults (seeded); comparisons
  between two variants resample the same faults for both (paired).
"""

import functools

import numpy as np

REL_TOL = 0.01
"""The relative part of the tolerance: 1 % of ``|J(pi_s)|``."""
ABS_TOL = 0.01
"""The absolute floor of the tolerance (returns near zero)."""
THRESHOLD_FRACTION = 0.9
"""Time to threshold: the fraction of the gap from ``J_s`` to ``J_oracle``."""
BOOTSTRAP_SAMPLES = 2000
"""Resamples of every bootstrap interval."""
CONFIDENCE = 0.95
"""Coverage of every interval."""

POSITIVE, TIE, HARMFUL, EXCLUDED = 1, 0, -1, 2
"""Per-fault outcomes of :func:`outcomes`."""


def tolerance(J_reference) -> np.ndarray:
    """``tau = REL_TOL |J_ref| + ABS_TOL``, elementwise."""
    return REL_TOL * np.abs(np.asarray(J_reference)) + ABS_TOL


def outcomes(J, J_reference, diverged=None, diverged_reference=None) -> np.ndarray:
    """Per fault, :data:`POSITIVE`, :data:`TIE`, :data:`HARMFUL` or :data:`EXCLUDED`.

    Args:
        J, J_reference: ``(N,)`` mean returns of the policy and of the reference
            (``pi_s``, or another variant for a comparison).
        diverged, diverged_reference: ``(N,)`` bool divergence flags (none by default).

    Returns:
        ``(N,)`` int8 outcomes: by the tolerance of ``J_reference`` where neither
        diverged; harmful where only the policy diverged, positive where only the
        reference did, excluded where both did. A return that is not a finite
        number counts as diverged (never as a tie).
    """
    J, J_ref = np.asarray(J, np.float64), np.asarray(J_reference, np.float64)
    tau = tolerance(J_ref)
    out = np.where(J_ref + tau < J, POSITIVE, np.where(J_ref - tau > J, HARMFUL, TIE))
    d, d_ref = ~np.isfinite(J), ~np.isfinite(J_ref)
    if diverged is not None:
        d = d | np.asarray(diverged, bool)
        d_ref = d_ref | np.asarray(diverged_reference, bool)
    out = np.where(d & ~d_ref, HARMFUL, out)
    out = np.where(d_ref & ~d, POSITIVE, out)
    out = np.where(d & d_ref, EXCLUDED, out)
    return out.astype(np.int8)


def jumpstart(J_transfer, J_source) -> np.ndarray:
    """``J(pi_t; P_t) - J(pi_s; P_t)``, elementwise."""
    return np.asarray(J_transfer) - np.asarray(J_source)


def gap_defined(J_source, J_oracle, oracle_valid=None) -> np.ndarray:
    """Where the oracle is valid and beats ``pi_s`` by the tolerance: ``(N,)`` bool."""
    J_s, J_o = np.asarray(J_source, np.float64), np.asarray(J_oracle, np.float64)
    defined = J_o - J_s > tolerance(J_s)
    if oracle_valid is not None:
        defined &= np.asarray(oracle_valid, bool)
    return defined


def normalised_jumpstart(J_transfer, J_source, J_oracle, oracle_valid=None):
    """``(J_t - J_s) / (J_oracle - J_s)`` where :func:`gap_defined`, NaN elsewhere."""
    J_t, J_s = np.asarray(J_transfer, np.float64), np.asarray(J_source, np.float64)
    gap = np.asarray(J_oracle, np.float64) - J_s
    defined = gap_defined(J_s, J_oracle, oracle_valid)
    return np.where(defined, (J_t - J_s) / np.where(defined, gap, 1.0), np.nan)


def time_to_threshold(curve, steps, J_source, J_oracle):
    """First step at which ``curve`` reaches ``J_s + 0.9 (J_oracle - J_s)``.

    Args:
        curve: ``(N, K)`` deterministic evaluation returns at the ``K`` points of
            ``steps: (K,)`` (``steps[0] = 0``: before any fine-tuning).
        J_source, J_oracle: ``(N,)``, the two ends of the gap.

    Returns:
        ``(step, reached)``: ``step: (N,)`` float, ``inf`` where censored;
        ``reached: (N,)`` bool. Where the gap is not :func:`gap_defined` the caller
        leaves the fault out.
    """
    J_s, J_o = np.asarray(J_source, np.float64), np.asarray(J_oracle, np.float64)
    return first_reach(curve, steps, J_s + THRESHOLD_FRACTION * (J_o - J_s))


def first_reach(curve, steps, threshold):
    """First step at which ``curve: (N, K)`` (at ``steps: (K,)``) reaches
    ``threshold: (N,)``: ``(step: (N,) float, inf where censored, reached: (N,))``."""
    curve = np.asarray(curve, np.float64)
    hit = curve >= np.asarray(threshold, np.float64)[..., None]
    reached = hit.any(-1)
    first = np.argmax(hit, axis=-1)
    step = np.where(reached, np.asarray(steps, np.float64)[first], np.inf)
    return step, reached


@functools.lru_cache(maxsize=1)
def _resample(count: int, seed: int) -> np.ndarray:
    """``(BOOTSTRAP_SAMPLES, count)`` indices drawn with replacement, read-only. The
    last draw is kept (16 kB a fault): a summary resamples the same faults for many
    statistics."""
    rng = np.random.default_rng(seed)
    indices = rng.integers(0, count, size=(BOOTSTRAP_SAMPLES, count))
    indices.flags.writeable = False
    return indices


def _quantile(draws: np.ndarray, q: float, axis: int = -1):
    """The inverted-CDF quantile (an order statistic, no interpolation), so infinite
    draws (censored times) stay infinite instead of turning into NaN."""
    draws = np.sort(np.asarray(draws, np.float64), axis=axis)
    count = draws.shape[axis]
    index = min(max(int(np.ceil(q * count)) - 1, 0), count - 1)
    return np.take(draws, index, axis=axis)


def _interval(draws: np.ndarray) -> list[float]:
    alpha = (1.0 - CONFIDENCE) / 2
    return [float(_quantile(draws, alpha)), float(_quantile(draws, 1 - alpha))]


def bootstrap_interval(values, statistic=np.mean, seed: int = 0) -> list[float] | None:
    """Percentile bootstrap interval of ``statistic`` over ``values: (N,)``.

    ``None`` for an empty sample. ``statistic(samples: (B, N)) -> (B,)`` is applied
    along the last axis (``np.mean``, ``np.median``, ...).
    """
    values = np.asarray(values, np.float64)
    if values.size == 0:
        return None
    draws = statistic(values[_resample(values.size, seed)], axis=-1)
    return _interval(draws)


_COUNT_ROWS = 16
"""Resamples counted per block of :func:`_resample_counts` before one transposed copy."""
_MEDIAN_BLOCK = 64
"""Sorted values per block of :func:`_bootstrap_medians`' two-level search."""


@functools.lru_cache(maxsize=2)
def _resample_counts(count: int, seed: int) -> np.ndarray:
    """``(count, BOOTSTRAP_SAMPLES)`` float32: how often each resample of
    :func:`_resample` draws each value, read-only. Integers up to ``count`` (exact in
    float32 below ``2**24``), so sums of them are exact in any order. Two are kept: a
    summary alternates between all faults and a subset."""
    indices = _resample(count, seed)
    counts = np.empty((count, BOOTSTRAP_SAMPLES), np.float32)
    for start in range(0, BOOTSTRAP_SAMPLES, _COUNT_ROWS):  # bincounts in cache
        rows = indices[start : start + _COUNT_ROWS]
        block = np.stack([np.bincount(row, minlength=count) for row in rows])
        counts[:, start : start + len(rows)] = block.T
    counts.flags.writeable = False
    return counts


def rate(flags, seed: int = 0) -> dict:
    """``{"rate", "ci", "count"}`` of a boolean sample ``flags: (N,)``."""
    flags = np.asarray(flags, bool)
    if flags.size == 0:
        return {"rate": None, "ci": None, "count": 0}
    # The bootstrap's means, as exact counts: the numbers np.mean of the 0/1 draws gives.
    hits = flags.astype(np.float32) @ _resample_counts(flags.size, seed)
    return {
        "rate": float(flags.mean()),
        "ci": _interval(hits.astype(np.float64) / flags.size),
        "count": int(flags.size),
    }


def binomial_upper(hits: int, count: int, confidence: float) -> float:
    """The exact (Clopper-Pearson) one-sided upper bound, at ``confidence``, of a rate
    seen as ``hits`` of ``count``: the ``p`` at which ``P(X <= hits) = 1 -
    confidence`` for ``X ~ Binomial(count, p)`` (1 where ``hits == count``), found by
    bisection in float64."""
    if not 0 <= hits <= count or count < 1:
        raise ValueError(f"need 0 <= hits <= count and count >= 1, got {hits}, {count}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if hits == count:
        return 1.0
    j = np.arange(hits + 1, dtype=np.float64)
    log_choose = np.concatenate([[0.0], np.cumsum(np.log((count - j[1:] + 1) / j[1:]))])
    low, high = 0.0, 1.0
    for _ in range(64):
        p = (low + high) / 2
        cdf = np.exp(log_choose + j * np.log(p) + (count - j) * np.log1p(-p)).sum()
        low, high = (p, high) if cdf > 1.0 - confidence else (low, p)
    return high


def _bootstrap_medians(values: np.ndarray, seed: int) -> np.ndarray:
    """``(BOOTSTRAP_SAMPLES,)`` medians of the resamples of ``values: (N,)``, the
    numbers ``np.median`` gives on each, from counts of the sorted values: each
    resample's middle order statistics are where its cumulative counts pass ``N / 2``,
    found in blocks of :data:`_MEDIAN_BLOCK` sorted values, then within one block."""
    count = values.size
    order = np.argsort(values, kind="stable")
    sorted_values = values[order]
    counts = _resample_counts(count, seed)[order]  # (N, B), by sorted value
    pad = -count % _MEDIAN_BLOCK
    counts = np.concatenate([counts, np.zeros((pad, counts.shape[1]), counts.dtype)])
    counts = counts.reshape(-1, _MEDIAN_BLOCK, counts.shape[1])  # (blocks, block, B)
    through_block = np.cumsum(counts.sum(1), axis=0)  # (blocks, B)
    resamples = np.arange(counts.shape[2])

    def order_statistic(k: int) -> np.ndarray:
        """``(B,)`` each resample's ``k``-th smallest value (from 0)."""
        block = (through_block <= k).sum(0)  # the block where the count passes k
        before = np.where(block > 0, through_block[block - 1, resamples], 0)
        within = before[:, None] + np.cumsum(counts[block, :, resamples], axis=1)
        return sorted_values[block * _MEDIAN_BLOCK + (within <= k).sum(1)]

    upper = order_statistic(count // 2)
    if count % 2:
        return upper
    return (order_statistic(count // 2 - 1) + upper) / 2


def median(values, seed: int = 0) -> dict:
    """``{"median", "ci", "count"}`` of the finite entries of ``values``."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"median": None, "ci": None, "count": 0}
    return {
        "median": float(np.median(values)),
        "ci": _interval(_bootstrap_medians(values, seed)),
        "count": int(values.size),
    }


def outcome_rates(outcome, seed: int = 0) -> dict:
    """Positive, tie and harmful shares (with intervals) of :func:`outcomes`, over the
    faults not excluded; ``excluded`` counts the rest (both diverged)."""
    outcome = np.asarray(outcome)
    kept = outcome[outcome != EXCLUDED]
    return {
        "positive": rate(kept == POSITIVE, seed),
        "tie": rate(kept == TIE, seed),
        "harmful": rate(kept == HARMFUL, seed),
        "faults": int(kept.size),
        "excluded_both_diverged": int(np.sum(outcome == EXCLUDED)),
    }


def reached_by(step, reached, steps, seed: int = 0) -> dict:
    """The Kaplan-Meier style curve "fraction reached by step s" and its median.

    Every fault is followed to the end of the budget (censoring happens only there),
    so the estimate is the empirical fraction with ``step <= s``.

    Args:
        step, reached: :func:`time_to_threshold` on the faults where it is defined.
        steps: ``(K,)`` the curve's steps.

    Returns:
        ``{"steps", "fraction", "ci_low", "ci_high", "median": {"median", "ci"},
        "reached", "censored"}``; a median or bound that the budget does not reach is
        ``None``.
    """
    step, reached = np.asarray(step, np.float64), np.asarray(reached, bool)
    steps = np.asarray(steps, np.float64)
    count = step.size
    if count == 0:
        return {"faults": 0}
    times = np.where(reached, step, np.inf)
    fraction = (times[:, None] <= steps[None]).mean(0)
    draws = times[_resample(count, seed)]  # (B, N)
    curves = (draws[:, :, None] <= steps[None, None]).mean(1)  # (B, K)
    alpha = (1.0 - CONFIDENCE) / 2
    medians = _quantile(draws, 0.5, axis=1)

    def finite(value):
        return float(value) if np.isfinite(value) else None

    return {
        "faults": int(count),
        "reached": int(reached.sum()),
        "censored": int((~reached).sum()),
        "steps": steps.tolist(),
        "fraction": fraction.tolist(),
        "ci_low": _quantile(curves, alpha, axis=0).tolist(),
        "ci_high": _quantile(curves, 1 - alpha, axis=0).tolist(),
        "median": {
            "median": finite(_quantile(times, 0.5)),
            "ci": [
                finite(_quantile(medians, alpha)),
                finite(_quantile(medians, 1 - alpha)),
            ],
        },
    }


def steps_saved(step_with, reached_with, step_without, reached_without, budget):
    """Per-fault fine-tuning steps saved, ``t(without) - t(with)``, censored times set
    to ``budget``: ``(saved: (N,), lower_bound: (N,) bool)``; ``lower_bound`` marks
    faults where ``without`` never reached the threshold (the saving is at least
    that)."""
    t_with = np.where(reached_with, step_with, budget)
    t_without = np.where(reached_without, step_without, budget)
    return t_without - t_with, ~np.asarray(reached_without, bool)

"""Transfer metrics against hand-worked cases, and the bootstrap's coverage."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxtransfer import metrics
from jaxtransfer.metrics import EXCLUDED, HARMFUL, POSITIVE, TIE


def test_outcomes_use_one_symmetric_tolerance():
    # tau = 0.01 |J_s| + 0.01: for J_s = -100 it is 1.01.
    J_s = np.full(5, -100.0)
    J = np.array([-98.0, -98.99, -100.5, -101.0, -101.02])
    np.testing.assert_array_equal(
        metrics.outcomes(J, J_s), [POSITIVE, TIE, TIE, TIE, HARMFUL]
    )
    np.testing.assert_allclose(metrics.tolerance([-100.0, 0.0]), [1.01, 0.01])


def test_divergence_is_an_outcome_and_both_diverged_are_excluded():
    J_s = np.array([-10.0, -10.0, -1e8, -1e8])
    J = np.array([-1e8, -9.0, -5.0, -1e8])
    d_s = np.array([False, False, True, True])
    d = np.array([True, False, False, True])
    out = metrics.outcomes(J, J_s, d, d_s)
    # Only the deployed policy diverged: harmful; only pi_s: positive; both: excluded.
    np.testing.assert_array_equal(out, [HARMFUL, POSITIVE, POSITIVE, EXCLUDED])
    rates = metrics.outcome_rates(out)
    assert rates["faults"] == 3 and rates["excluded_both_diverged"] == 1
    assert rates["positive"]["rate"] == pytest.approx(2 / 3)
    assert rates["harmful"]["rate"] == pytest.approx(1 / 3)
    assert rates["tie"]["rate"] == 0.0


def test_a_return_that_is_not_a_number_counts_as_diverged_never_as_a_tie():
    J_s = np.array([-10.0, np.nan, np.nan, -10.0, -10.0])
    J = np.array([np.nan, -10.0, np.nan, -np.inf, -10.0])
    out = metrics.outcomes(J, J_s)
    np.testing.assert_array_equal(out, [HARMFUL, POSITIVE, EXCLUDED, HARMFUL, TIE])
    flagged = metrics.outcomes(J, J_s, np.zeros(5, bool), np.zeros(5, bool))
    np.testing.assert_array_equal(flagged, out)


def test_normalised_jumpstart_is_undefined_where_the_oracle_is_not_better():
    J_s = np.array([-10.0, -10.0, -4.0, -10.0])
    J_t = np.array([-4.0, -12.0, -3.0, -4.0])
    J_o = np.array([-2.0, -2.0, -5.0, -2.0])  # third: the oracle is worse than pi_s
    valid = np.array([True, True, True, False])  # fourth: the oracle diverged
    normalised = metrics.normalised_jumpstart(J_t, J_s, J_o, valid)
    np.testing.assert_allclose(normalised[:2], [0.75, -0.25])
    assert np.all(np.isnan(normalised[2:]))  # an improvement must not read negative
    np.testing.assert_array_equal(
        metrics.gap_defined(J_s, J_o, valid), [True, True, False, False]
    )


def test_time_to_threshold_on_hand_made_curves():
    steps = np.array([0, 100, 200, 300])
    curves = np.array(
        [
            [-10.0, -5.0, -2.5, -2.0],  # threshold -10 + 0.9 * 8 = -2.8: at update 2
            [-10.0, -9.0, -8.0, -7.0],  # never: censored
            [-1.0, -1.0, -1.0, -1.0],  # the jumpstart already clears it: step 0
        ]
    )
    J_s, J_o = np.full(3, -10.0), np.full(3, -2.0)
    step, reached = metrics.time_to_threshold(curves, steps, J_s, J_o)
    np.testing.assert_array_equal(reached, [True, False, True])
    np.testing.assert_array_equal(step, [200.0, np.inf, 0.0])
    curve = metrics.reached_by(step, reached, steps)
    np.testing.assert_allclose(curve["fraction"], [1 / 3, 1 / 3, 2 / 3, 2 / 3])
    assert curve["censored"] == 1 and curve["median"]["median"] == 200.0
    saved, lower = metrics.steps_saved(
        np.array([0.0, 100.0]),
        np.array([True, True]),
        np.array([200.0, np.inf]),
        np.array([True, False]),
        budget=300.0,
    )
    np.testing.assert_array_equal(saved, [200.0, 200.0])  # censored: at least
    np.testing.assert_array_equal(lower, [False, True])


def test_reached_by_has_no_median_when_fewer_than_half_reach():
    step = np.array([100.0, np.inf, np.inf])
    curve = metrics.reached_by(step, np.isfinite(step), np.array([0, 100, 200]))
    assert curve["median"]["median"] is None


def test_bootstrap_intervals_cover_at_the_nominal_rate():
    """500 seeded data sets of 400 Bernoulli(0.3) draws: the 95 % interval of the rate
    covers 0.3 in 93-97 % of them (within 2 points of nominal)."""
    rng = np.random.default_rng(12345)
    covered = []
    for seed in range(500):
        flags = rng.random(400) < 0.3
        low, high = metrics.rate(flags, seed=seed)["ci"]
        covered.append(low <= 0.3 <= high)
    assert abs(np.mean(covered) - metrics.CONFIDENCE) <= 0.02, np.mean(covered)


def test_median_ignores_non_finite_entries_and_reports_empty_samples():
    entry = metrics.median(np.array([1.0, 2.0, np.nan, 3.0]))
    assert entry["median"] == 2.0 and entry["count"] == 3
    low, high = entry["ci"]
    assert 1.0 <= low <= 2.0 <= high <= 3.0
    assert metrics.median(np.array([np.nan])) == {
        "median": None,
        "ci": None,
        "count": 0,
    }


@settings(max_examples=25, deadline=None)
@given(
    st.integers(1, 300),
    st.integers(0, 2**31 - 1),
    st.sampled_from([0.0, 1.0, 2.0]),
)
def test_median_and_rate_intervals_are_the_plain_bootstrap(size, seed, rounding):
    """The intervals computed from each resample's counts of each value (the medians'
    two-level search over the sorted values' cumulative counts, the rates' exact sums
    of counts) are exactly the percentile bootstrap of ``np.median`` and ``np.mean``
    over the same resamples, ties, odd sizes and partial blocks included (``rounding``
    makes ties)."""
    rng = np.random.default_rng(seed)
    values = rng.normal(size=size)
    if rounding:
        values = np.round(values * rounding) / rounding
    resamples = values[metrics._resample(size, seed)]
    medians = np.median(resamples, axis=-1)
    np.testing.assert_array_equal(metrics._bootstrap_medians(values, seed), medians)
    ci = metrics._interval(medians)
    assert metrics.median(values, seed)["ci"] == ci
    flags = values > 0
    ci = metrics._interval(np.mean(flags[metrics._resample(size, seed)], axis=-1))
    assert metrics.rate(flags, seed)["ci"] == ci


@settings(max_examples=50, deadline=None)
@given(
    count=st.integers(1, 5000),
    share=st.floats(0.0, 1.0),
    confidence=st.floats(0.5, 0.999),
)
def test_binomial_upper_is_the_clopper_pearson_bound(count, share, confidence):
    """Against SciPy's beta quantile, the bound's closed form."""
    import scipy.stats

    hits = int(share * count)
    expected = (
        1.0
        if hits == count
        else scipy.stats.beta.ppf(confidence, hits + 1, count - hits)
    )
    assert abs(metrics.binomial_upper(hits, count, confidence) - expected) < 1e-9


def test_binomial_upper_without_hits_and_bad_input():
    # No hits: (1 - p)^n = 1 - confidence.
    bound = metrics.binomial_upper(0, 1024, 0.9)
    assert abs(bound - (1.0 - 0.1 ** (1 / 1024))) < 1e-12
    for hits, count, confidence in [(3, 2, 0.9), (0, 0, 0.9), (1, 10, 1.0)]:
        with pytest.raises(ValueError):
            metrics.binomial_upper(hits, count, confidence)

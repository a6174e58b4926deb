"""Safe-adaptation strategies: the transforms' closed forms, the refinement, the gate."""

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxtransfer
from jaxtransfer import metrics
from jaxtransfer.control import linear_feedback
from jaxtransfer.experiments import gate, strategies
from jaxtransfer.faults import Fault
from jaxtransfer.rollout import episode_return
from jaxtransfer.systems.base import vector_field
from jaxtransfer.transform import Transform


def test_executed_transforms_the_clipped_source_action():
    policy = strategies.make_executed_policy(linear_feedback, limit=1.0)
    transform = Transform(S=jnp.array([[0.5, 0.0]]), M=jnp.array([[-2.0]]))
    K = jnp.array([[10.0, 0.0]])
    # u_s = -10 x_0: unsaturated at x_0 = 0.05, saturated (-1) at x_0 = 0.5.
    small, large = jnp.array([0.05, 0.0]), jnp.array([0.5, 0.0])
    np.testing.assert_allclose(policy((K, transform), small), [0.025 + 1.0])
    np.testing.assert_allclose(policy((K, transform), large), [0.25 + 2.0])


@pytest.mark.parametrize("columns", ["independent", "one zero", "collinear"])
def test_box_allocation_is_scipys_bounded_least_squares(columns):
    """``executed`` for several inputs against SciPy's ``lsq_linear`` on the box. With
    an input the buffer never moved (a zero column of ``B_t``) or two that move the
    state alike (collinear columns, where float32 Cholesky of ``B_t^T B_t`` with an
    absolute ridge of 1e-8 returned NaN) the minimiser is not unique: the actions must
    be finite and reach the same residual."""
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(3)
    n, m = 6, 3
    B_t = rng.standard_normal((n, m)) * [30.0, 1.0, 0.5]  # columns of unequal scale
    if columns == "one zero":
        B_t[:, 2] = 0.0
    elif columns == "collinear":
        B_t[:, 2] = 0.5 * B_t[:, 0]
    A_s, A_t = rng.standard_normal((2, n, n))
    B_s = rng.standard_normal((n, m))
    K = rng.standard_normal((m, n))
    model = strategies.Allocation(
        *(jnp.asarray(a, jnp.float32) for a in (A_s, B_s, A_t, B_t))
    )
    policy = jax.jit(strategies.make_allocation_policy(linear_feedback, limit=1.0))
    for x in 0.5 * rng.standard_normal((20, n)):
        u = np.asarray(policy((jnp.asarray(K, jnp.float32), model), jnp.float32(x)))
        r = (A_s - A_t) @ x + B_s @ np.clip(-K @ x, -1.0, 1.0)
        best = lsq_linear(B_t, r, bounds=(-1.0, 1.0), tol=1e-12)
        assert np.isfinite(u).all() and np.abs(u).max() <= 1.0
        residual = np.linalg.norm(B_t @ u - r)
        np.testing.assert_allclose(
            residual, np.linalg.norm(B_t @ best.x - r), rtol=1e-4
        )
        if columns == "independent":
            np.testing.assert_allclose(u, best.x, atol=1e-4)


def test_nonlinear_transform_reproduces_the_source_state_change():
    env = jaxtransfer.make("pendulum", "clean")
    params = env.system.nominal_params
    fault = Fault(
        F_A=jnp.array([[0.9, 0.1], [-0.2, 1.3]], jnp.float32),
        F_B=jnp.array([[1.0, 0.0], [0.0, -0.6]], jnp.float32),
    )
    K = jnp.array([[0.7, 0.3]], jnp.float32)
    policy = strategies.make_nonlinear_policy(env, linear_feedback)
    nominal = jaxtransfer.no_fault(2)
    for x in (jnp.array([0.4, -0.2]), jnp.array([-1.2, 0.5])):
        u_t = policy((K, fault), x)
        target = vector_field(env.system, params, fault, x, u_t)
        source = vector_field(env.system, params, nominal, x, linear_feedback(K, x))
        # The pendulum's input moves only theta_ddot: the theta row is unmatched
        # unless the fault leaves it alone; here F_A's first row changes theta_dot.
        np.testing.assert_allclose(target[1], source[1], rtol=1e-5, atol=1e-6)


def test_the_nonlinear_transform_with_several_inputs_is_the_pseudo_inverse():
    env = jaxtransfer.make("spacecraft", "clean")
    system, params = env.system, env.system.nominal_params
    n = system.state_dim
    rng = np.random.default_rng(0)
    fault = Fault(
        F_A=jnp.asarray(np.eye(n) + 0.1 * rng.standard_normal((n, n)), jnp.float32),
        F_B=jnp.asarray(np.eye(n) + 0.1 * rng.standard_normal((n, n)), jnp.float32),
    )
    K = jnp.asarray(rng.standard_normal((4, n)), jnp.float32)
    policy = jax.jit(strategies.make_nonlinear_policy(env, linear_feedback))
    for x in 0.3 * rng.standard_normal((3, n)):
        x = jnp.asarray(x, jnp.float32)
        g = system.input_field(params, x)
        G = np.asarray(fault.F_B @ g, np.float64)
        drift = (jnp.eye(n) - fault.F_A) @ system.drift(params, x)
        want = np.asarray(drift + g @ linear_feedback(K, x), np.float64)
        np.testing.assert_allclose(
            policy((K, fault), x), np.linalg.pinv(G) @ want, rtol=1e-4, atol=1e-5
        )


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_executed_and_nonlinear_episodes_take_the_batch_last_layout_unchanged(name):
    """Built on a batch-last source (the LQR gain), both strategies' policies are
    batch-last too, and their episodes ``vmap``-ped over faults and states equal those
    of the same policy on an unmarked source (the ordinary layout) to float32
    round-off."""
    env = jaxtransfer.make(name, "clean")
    A, B = jaxtransfer.linearize(env.system)
    K = jaxtransfer.lqr(A, B, env.Q, 1.0)[0]
    n, m = B.shape
    rng = np.random.default_rng(3)
    draw = lambda *shape: jnp.asarray(0.2 * rng.standard_normal(shape), jnp.float32)  # noqa: E731
    faults = Fault(
        F_A=jnp.eye(n)[None] + draw(4, n, n), F_B=jnp.eye(n)[None] + draw(4, n, n)
    )
    transforms = Transform(S=draw(4, m, n), M=jnp.eye(m)[None] + draw(4, m, m))
    x0s = jaxtransfer.initial_states(env, 3, seed=2)
    unmarked = lambda K, x: linear_feedback(K, x)  # noqa: E731

    def returns(policy, extra):
        run = lambda f, e: jax.vmap(  # noqa: E731
            lambda x0: episode_return(env, policy, (K, e), f, x0)[0]
        )(x0s)
        return jax.jit(jax.vmap(run))(faults, extra)

    for make, extra in (
        (lambda s: strategies.make_executed_policy(s, env.action_limit), transforms),
        (lambda s: strategies.make_nonlinear_policy(env, s), faults),
    ):
        assert make(linear_feedback).batch_last
        assert not getattr(make(unmarked), "batch_last", False)
        np.testing.assert_allclose(
            returns(make(linear_feedback), extra),
            returns(make(unmarked), extra),
            rtol=2e-5,
        )


def test_candidates_sharing_a_policy_forecast_and_evaluate_as_each_alone():
    """π_s and CE (one linear feedback, two gains) go through one ``vmap``, the
    executed transform alone, each with its evaluation on ``P_t`` in the same batch
    of episodes as its forecast where it has no ``realised`` one: each forecast
    equals :func:`forecast` of it alone and each evaluation its own episodes, to
    float32 round-off."""
    env = jaxtransfer.make("pendulum", "clean")
    A, B = jaxtransfer.linearize(env.system)
    K = jaxtransfer.lqr(A, B, env.Q, 1.0)[0]
    executed = strategies.make_executed_policy(linear_feedback, env.action_limit)
    candidates = {
        "source": gate.Candidate(linear_feedback, K, (jnp.zeros(3), False)),
        "ce": gate.Candidate(linear_feedback, 1.3 * K),
        "executed": gate.Candidate(executed, (K, Transform(S=0.1 * K, M=jnp.eye(1)))),
    }
    rng = np.random.default_rng(4)
    models = Fault(
        F_A=jnp.asarray(np.eye(2) + 0.1 * rng.standard_normal((3, 2, 2)), jnp.float32),
        F_B=jnp.asarray(np.eye(2) + 0.1 * rng.standard_normal((3, 2, 2)), jnp.float32),
    )
    fault = Fault(F_A=1.2 * jnp.eye(2), F_B=-0.6 * jnp.eye(2))
    x0s = jaxtransfer.initial_states(env, 4, seed=1)
    x0s_eval = jaxtransfer.initial_states(env, 3, seed=2)
    forecasts, realised = jax.jit(
        lambda m: gate.run_candidates(
            env, candidates, m, x0s, evaluation=(fault, x0s_eval, None)
        )
    )(models)
    assert set(forecasts) == set(candidates)
    assert set(realised) == {"ce", "executed"}  # source has its own
    for name, c in candidates.items():
        alone = jax.jit(lambda m, c=c: gate.forecast(env, c.policy, c.params, m, x0s))(
            models
        )
        np.testing.assert_allclose(forecasts[name].returns, alone.returns, rtol=1e-5)
        np.testing.assert_allclose(forecasts[name].draws, alone.draws, rtol=1e-5)
        if name in realised:
            own = jaxtransfer.evaluate(env, c.policy, c.params, fault, x0s_eval)
            np.testing.assert_allclose(realised[name][0], own, rtol=1e-5)
            assert not realised[name][1]
    assert not np.allclose(forecasts["source"].returns, forecasts["ce"].returns)
    assert not np.allclose(realised["ce"][0], forecasts["ce"].returns[:3])


def test_refinement_does_not_lower_the_model_return():
    env = jaxtransfer.make("spring_mass", "clean")
    A, B = jaxtransfer.linearize(env.system)
    K, _, _ = jaxtransfer.lqr(A, B, env.Q, 1.0)
    fault = Fault(F_A=jnp.eye(2) * 1.1, F_B=-0.5 * jnp.eye(2))
    start = jaxtransfer.transform_from_fault(A, B, fault.F_A, fault.F_B)
    start = Transform(S=start.S * 0.5, M=start.M * 0.5)  # a poor starting transform
    x0s = jaxtransfer.initial_states(env, 3, 0)
    refined = jax.jit(
        lambda t: strategies.refine_transform(
            env, linear_feedback, K, t, fault, x0s, steps=8
        )
    )(start)

    def model_return(t):
        policy = jaxtransfer.make_transformed_policy(linear_feedback)
        return jaxtransfer.evaluate(env, policy, (K, t), fault, x0s).mean()

    assert float(model_return(refined)) >= float(model_return(start))


def test_bootstrap_weights_resample_the_valid_transitions():
    valid = jnp.array([[True, True, False], [True, False, False]])
    weights = gate.bootstrap_weights(jax.random.key(0), valid, 50)
    assert weights.shape == (50, 2, 3)
    np.testing.assert_array_equal(weights.sum((1, 2)), np.full(50, 3.0))
    assert float(weights[:, ~valid].sum()) == 0.0


def test_the_gate_keeps_pi_s_unless_a_lower_bound_clears_the_tolerance():
    def forecasts(means, spread):
        rng = np.random.default_rng(0)
        draws = np.asarray(means)[:, None] + spread * rng.normal(size=(len(means), 16))
        return gate.Forecast(
            returns=jnp.repeat(jnp.asarray(means, jnp.float32)[:, None], 4, 1),
            draws=jnp.asarray(draws, jnp.float32),
        )

    source = gate.Forecast(
        returns=jnp.full(4, -10.0, jnp.float32), draws=jnp.full(16, -10.0, jnp.float32)
    )
    tol = metrics.tolerance
    # Candidate 1 gains the most but is uncertain; candidate 0 is a sure gain.
    choice = gate.select(forecasts([-5.0, -2.0], 0.1), source, 2.0, tol)
    assert int(choice) == 1
    choice = gate.select(
        forecasts([-5.0, -2.0], np.array([[0.1], [10.0]])), source, 2.0, tol
    )
    assert int(choice) == 0
    # Nothing beats pi_s by the tolerance (0.11 at J_s = -10): keep it.
    choice = gate.select(forecasts([-9.95, -10.2], 0.01), source, 2.0, tol)
    assert int(choice) == -1


@pytest.mark.parametrize("episodes", [0, 40], ids=["forecast", "predictive"])
@pytest.mark.parametrize("margin", [0.0, 0.7, 3.0])
def test_the_offline_gate_is_the_sweeps_gate(margin, episodes):
    """safety.regate (NumPy, from arrays.npz) against strategies.select (the sweep's
    gate), on random forecasts whose per-state spread is what a margin weighs, with
    and without the evaluation episodes' share of it."""
    from jaxtransfer.experiments import safety

    rng = np.random.default_rng(1)
    N, K, B = 64, 20, 3
    names = ["source", "plain", "executed", "refined"]
    arrays = {}
    for c, shift in zip(names, [0.0, 1.0, 1.5, 0.5], strict=True):
        returns = -10 + shift + rng.normal(0, 3, (N, K)).astype(np.float32)
        arrays[f"forecast_{c}_returns"] = returns
        arrays[f"forecast_{c}_draws"] = (
            returns.mean(-1, keepdims=True) + rng.normal(0, 0.5, (N, B))
        ).astype(np.float32)
        arrays[f"forecast_{c}"] = returns.mean(-1)
    broken = np.arange(8)  # a non-finite model's forecasts: never chosen
    arrays["forecast_executed_returns"][broken] = np.nan

    def online(i, arrays=arrays):
        candidates = gate.Forecast(
            returns=jnp.stack([arrays[f"forecast_{c}_returns"][i] for c in names[1:]]),
            draws=jnp.stack([arrays[f"forecast_{c}_draws"][i] for c in names[1:]]),
        )
        source = gate.Forecast(
            returns=arrays["forecast_source_returns"][i],
            draws=arrays["forecast_source_draws"][i],
        )
        return int(gate.select(candidates, source, margin, metrics.tolerance, episodes))

    expected = [online(i) for i in range(N)]
    assert len(set(expected)) > 1  # the margin decides on some faults
    # On the broken faults the others compete as if executed forecast a disaster.
    hopeless = arrays | {"forecast_executed_returns": np.full((N, K), -1e9)}
    assert [expected[i] for i in broken] == [online(i, hopeless) for i in broken]
    np.testing.assert_array_equal(
        safety.regate(arrays, margin, episodes=episodes), expected
    )
    if margin > 0:  # the evaluation episodes' share widens the bound
        assert not np.array_equal(
            safety.regate(arrays, margin, episodes=40 - episodes), expected
        )


def test_the_predictive_gate_reaches_the_sweep(tmp_path, capsys):
    """``gate_predictive`` makes the sweep's gate count the evaluation episodes: its
    choices are the offline predictive gate's, and no candidate is deployed that the
    forecast-only gate at the same margin keeps out. ``python -m
    jaxtransfer.experiments.regate`` prints the summary's own rates for the sweep's
    gate and, with ``--width``, the summary's coverage at the sweep's width, and
    refuses a file that is not there."""
    from jaxtransfer.experiments import SweepConfig, regate, run_sweep, safety

    config = SweepConfig(
        system="spring_mass",
        controller="lqr",
        family="rotation_scale_random",
        faults=8,
        chunk_size=8,
        bootstrap=2,
        forecast_episodes=4,
        strategy="plain,ce,selected",
        gate_predictive=True,
    )
    run_sweep(config, tmp_path, progress_fn=None)
    with np.load(tmp_path / "spring_mass" / "lqr" / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    episodes = arrays["returns_source"].shape[-1]
    np.testing.assert_array_equal(
        arrays["selected_choice"],
        safety.regate(arrays, config.gate_margin, episodes=episodes),
    )
    plain_gate = safety.regate(arrays, config.gate_margin)
    assert np.all((arrays["selected_choice"] == -1) | (plain_gate >= 0))
    summary = json.loads(
        (tmp_path / "spring_mass" / "lqr" / "summary.json").read_text()
    )
    path = str(tmp_path / "spring_mass" / "lqr" / "arrays.npz")
    regate.main(["--margin", str(config.gate_margin), "--predictive", path])
    row = capsys.readouterr().out.splitlines()[-1].split(" | ")
    harmful = summary["strategies"]["selected_vs_source"]["harmful"]["rate"]
    assert row[1].startswith(f"{harmful:.4f}")
    regate.main(["--margin", "0", "--width", str(config.forecast_width), path])
    printed = capsys.readouterr().out.split("coverage at width")[1].splitlines()[2:]
    coverage = {r.split(" | ")[1]: r.split(" | ")[2].rstrip(" |") for r in printed}
    forecasts = summary["strategies"]["forecasts"]
    assert coverage == {c: f"{f['coverage']['rate']:.4f}" for c, f in forecasts.items()}
    with pytest.raises(SystemExit):
        regate.main(["--margin", "0", "--width", "0", path])
    assert "--width must be > 0, got 0.0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        regate.main(["--margin", "1", str(tmp_path / "missing.npz")])
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        regate.main(["--margin", "-1", path])
    assert "--margin must be >= 0, got -1.0" in capsys.readouterr().err


def test_a_sweep_with_every_strategy_records_forecasts_and_the_choice(tmp_path):
    from jaxtransfer.experiments import SweepConfig, run_sweep

    config = SweepConfig(
        system="spring_mass",
        controller="lqr",
        family="rotation_scale_random",
        faults=6,
        chunk_size=6,
        bootstrap=3,
        forecast_episodes=2,
        refine_steps=2,
    )
    summary = run_sweep(config, tmp_path, progress_fn=None)
    with np.load(tmp_path / "spring_mass" / "lqr" / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for name in ("executed", "nonlinear", "refined", "selected"):
        assert arrays[f"returns_{name}"].shape == (6, 10)
        assert name in summary["versus_source"]
    choice = arrays["selected_choice"]
    assert np.all((choice >= -1) & (choice < len(strategies.CANDIDATES)))
    # The deployed policy's returns are the chosen candidate's (or pi_s's).
    names = ["source", "transfer_identified", "executed", "nonlinear"]
    names += ["certainty_equivalent", "refined"]
    for i, c in enumerate(choice):
        np.testing.assert_array_equal(
            arrays["returns_selected"][i], arrays[f"returns_{names[c + 1]}"][i]
        )
    assert np.all(arrays["structured_rank"] == 3)  # the spring's structural rank
    assert arrays["forecast_plain_draws"].shape == (6, 3)
    assert arrays["forecast_plain_returns"].shape == (6, 2)
    low, high = arrays["forecast_ce_low"], arrays["forecast_ce_high"]
    assert np.all(low <= arrays["forecast_ce"]) and np.all(
        arrays["forecast_ce"] <= high
    )
    from jaxtransfer.experiments.summary import strategy_table

    table = strategy_table([tmp_path / "spring_mass" / "lqr" / "summary.json"])
    row = table.splitlines()[2].split(" | ")
    selected = summary["strategies"]["selected_vs_source"]["harmful"]["rate"]
    assert row[0] == "| spring_mass" and row[7].startswith(f"{selected:.3f}")


def test_mpc_runs_its_strategies_around_the_same_planner(tmp_path):
    """MPC's candidates wrap its stateful planner. With one input its planned actions
    lie in the box, so ``executed`` (the transform of the clipped action) is
    ``plain``."""
    from jaxtransfer.experiments import SweepConfig, run_sweep

    config = SweepConfig(
        system="spring_mass",
        controller="mpc",
        family="rotation_scale_random",
        faults=4,
        chunk_size=4,
        bootstrap=2,
        forecast_episodes=2,
    )
    summary = run_sweep(config, tmp_path, progress_fn=None)
    with np.load(tmp_path / "spring_mass" / "mpc" / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    np.testing.assert_allclose(
        arrays["returns_executed"], arrays["returns_transfer_identified"], rtol=1e-5
    )
    assert "returns_refined" not in arrays and "forecast_refined" not in arrays
    names = ["source", "transfer_identified", "executed", "nonlinear"]
    names += ["certainty_equivalent"]
    for i, c in enumerate(arrays["selected_choice"]):
        np.testing.assert_array_equal(
            arrays["returns_selected"][i], arrays[f"returns_{names[c + 1]}"][i]
        )
    assert np.all(np.isfinite(arrays["forecast_nonlinear_returns"]))
    assert set(summary["strategies"]["forecasts"]) == {
        "plain",
        "executed",
        "nonlinear",
        "ce",
    }


def test_spearman_matches_scipy_with_ties():
    import scipy.stats

    from jaxtransfer.experiments.safety import spearman

    rng = np.random.default_rng(1)
    a = rng.integers(0, 5, 40).astype(float)
    b = a + rng.normal(size=40)
    assert abs(spearman(a, b) - scipy.stats.spearmanr(a, b).statistic) < 1e-12


def test_the_report_on_hand_made_arrays():
    """Two candidates, four faults; the gate's outcome and the captured gain by hand."""
    from jaxtransfer.experiments.safety import regate, report

    E = 2
    J_s = np.array([-10.0, -10.0, -10.0, -10.0])
    plain = np.array([-5.0, -12.0, -10.0, -2.0])  # helps, hurts, ties, helps most
    ce = np.array([-4.0, -3.0, -10.0, -6.0])
    arrays = {
        "forecast_source_returns": np.repeat(J_s[:, None], 3, 1),
        "returns_source": np.repeat(J_s[:, None], E, 1),
        "diverged_source": np.zeros(4, bool),
        "returns_transfer_identified": np.repeat(plain[:, None], E, 1),
        "diverged_transfer_identified": np.zeros(4, bool),
        "returns_certainty_equivalent": np.repeat(ce[:, None], E, 1),
        "diverged_certainty_equivalent": np.zeros(4, bool),
        "forecast_source": J_s,
        "forecast_source_draws": np.repeat(J_s[:, None], 3, 1),
    }
    # Forecasts: exact for plain; ce forecast as no better than pi_s on fault 1.
    forecast = {"plain": plain, "ce": np.array([-4.0, -10.0, -10.0, -6.0])}
    for name, mean in forecast.items():
        arrays[f"forecast_{name}"] = mean
        arrays[f"forecast_{name}_draws"] = np.repeat(mean[:, None], 3, 1)
        arrays[f"forecast_{name}_low"] = mean - 0.5
        arrays[f"forecast_{name}_high"] = mean + 0.5
        arrays[f"forecast_{name}_returns"] = np.repeat(mean[:, None], 3, 1)
    choice = regate(arrays, margin=1.0)
    np.testing.assert_array_equal(choice, [1, -1, -1, 0])
    arrays["selected_choice"] = choice
    out = report(arrays)
    rates = out["selected_vs_source"]
    assert rates["positive"]["rate"] == 0.5 and rates["harmful"]["rate"] == 0.0
    # Faults 0, 1, 3 have a better candidate; captured (6/6, 0/7, 8/8): mean 2/3.
    assert out["faults_with_a_better_candidate"] == 3
    assert abs(out["captured_gain"]["mean"] - 2 / 3) < 1e-12
    assert out["keeps_pi_s_where_a_candidate_is_better"]["rate"] == 1 / 3
    assert out["forecasts"]["plain"]["coverage"]["rate"] == 1.0


def test_by_candidate_counts_harmful_deployments_and_forecast_errors(capsys, tmp_path):
    """Three faults, ``ce`` forecast 5 too high on each and deployed on the last two,
    where it realises less than ``pi_s`` on one; ``plain`` forecast exactly."""
    from jaxtransfer.experiments import regate
    from jaxtransfer.experiments.safety import by_candidate

    J_s = np.array([-10.0, -10.0, -10.0])
    realised = {
        "plain": np.array([-5.0, -10.0, -10.0]),
        "ce": np.array([-11.0, -4.0, -12.0]),
    }
    forecast = {"plain": realised["plain"], "ce": realised["ce"] + 5.0}
    arrays = {
        "returns_source": np.repeat(J_s[:, None], 2, 1),
        "diverged_source": np.zeros(3, bool),
        "forecast_source": J_s,
        "forecast_source_returns": np.repeat(J_s[:, None], 4, 1),
        "forecast_source_draws": np.repeat(J_s[:, None], 2, 1),
    }
    for name, array in (
        ("plain", "transfer_identified"),
        ("ce", "certainty_equivalent"),
    ):
        arrays[f"returns_{array}"] = np.repeat(realised[name][:, None], 2, 1)
        arrays[f"diverged_{array}"] = np.zeros(3, bool)
        arrays[f"forecast_{name}"] = forecast[name]
        arrays[f"forecast_{name}_returns"] = np.repeat(forecast[name][:, None], 4, 1)
        arrays[f"forecast_{name}_draws"] = np.repeat(forecast[name][:, None], 2, 1)
        arrays[f"forecast_{name}_low"] = forecast[name] - 1.0
        arrays[f"forecast_{name}_high"] = forecast[name] + 1.0
    choice = np.array([0, 1, 1])
    arrays["selected_choice"] = choice
    out = by_candidate(arrays, choice)
    assert out["plain"] == {
        "deployed": 1,
        "harmful": 0,
        "forecast_error": 0.0,
        "forecast_error_deployed": 0.0,
    }
    assert out["ce"] == {
        "deployed": 2,
        "harmful": 1,
        "forecast_error": 5.0,
        "forecast_error_deployed": 5.0,
    }
    # The CLI's gate makes the same choice: ce's forecast gains are 4, 11 and 3,
    # plain's 5, 0 and 0.
    path = tmp_path / "arrays.npz"
    np.savez(path, **arrays)
    regate.main(["--margin", "0", "--by-candidate", str(path)])
    rows = capsys.readouterr().out.splitlines()[-2:]
    assert rows[0].endswith("| plain | 1 | 0 | 0.000 | 0.000 |")
    assert rows[1].endswith("| ce | 2 | 1 | 5.000 | 5.000 |")


def test_tune_with_confidence_takes_the_margin_whose_harm_bound_meets_the_target(
    tmp_path,
):
    """1000 hand-made faults, one candidate forecast at gain z (spread 1) over pi_s:
    two harmful ones at z = 0.6, which the gate takes below margin 0.5, the rest
    positive at z = 10. 2 / 1000 meets 0.5 % at margin 0, but its upper bound at 90 %
    does not, so the confidence rule needs margin 0.5 (0 / 1000)."""
    from jaxtransfer.experiments.safety import tune

    N, K, E = 1000, 4, 2
    z = np.full(N, 10.0)
    z[:2] = 0.6
    realised = np.where(z < 1.0, -12.0, -5.0)
    spread = np.array([-2.0, 2.0, -2.0, 2.0])  # var 4 over K = 4 states: sigma 1
    source = np.full((N, K), -10.0)
    arrays = {
        "returns_source": np.full((N, E), -10.0),
        "diverged_source": np.zeros(N, bool),
        "forecast_source": source.mean(1),
        "forecast_source_returns": source,
        "forecast_source_draws": np.full((N, 2), -10.0),
        "returns_transfer_identified": np.repeat(realised[:, None], E, 1),
        "diverged_transfer_identified": np.zeros(N, bool),
        "forecast_plain": -10.0 + z,
        "forecast_plain_returns": -10.0 + z[:, None] + spread,
        "forecast_plain_draws": np.repeat(-10.0 + z[:, None], 2, 1),
        "forecast_plain_low": -10.0 + z - 1.0,
        "forecast_plain_high": -10.0 + z + 1.0,
        "selected_choice": np.zeros(N, np.int32),  # replaced by each margin's gate
    }
    path = tmp_path / "arrays.npz"
    np.savez(path, **arrays)
    assert tune([path])["margin"] == 0.0
    out = tune([path], confidence=0.9)
    assert out["margin"] == 0.5 and out["confidence"] == 0.9
    bounds = {m: b[str(path)] for m, b in out["harm_bound_by_margin"].items()}
    assert bounds[0.25] == pytest.approx(metrics.binomial_upper(2, N, 0.9))
    assert bounds[0.25] > 0.005 >= bounds[0.5]


def test_tune_gate_refuses_a_confidence_outside_0_1(tmp_path, capsys):
    from jaxtransfer.experiments import tune_gate

    with pytest.raises(SystemExit) as exit_:
        tune_gate.main([str(tmp_path), "--confidence", "1.5"])
    assert exit_.value.code == 2
    assert "--confidence must be in (0, 1), got 1.5" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_buffer_steps_keep_the_first_transitions_and_fit_from_them():
    from jaxtransfer.experiments.adaptation import adapt, source_model
    from jaxtransfer.identify import fit_linear_core

    env = jaxtransfer.make("spring_mass", "clean")
    A, B = jaxtransfer.linearize(env.system)
    K, _, _ = jaxtransfer.control.lqr(A, B, env.Q, env.R)
    x0s = jax.random.uniform(jax.random.key(3), (2, 2), minval=-1.0, maxval=1.0)
    source = source_model(env, linear_feedback, K, x0s[:1])
    fault = Fault(
        F_A=jnp.diag(jnp.array([1.2, 0.9])), F_B=jnp.diag(jnp.array([0.7, 0.7]))
    )
    full = adapt(env, linear_feedback, K, source, fault, x0s)
    short = adapt(env, linear_feedback, K, source, fault, x0s, steps=30)
    assert int(full.buffer.valid.sum()) > 30
    assert int(short.buffer.valid.sum()) == 30
    # The kept transitions are the first 30 of the first episode.
    np.testing.assert_array_equal(short.buffer.valid[0, :30], True)
    assert not bool(short.buffer.valid[1].any())
    # The fit is the least squares of those 30 transitions alone.
    first = short.buffer
    A_hat, B_hat, _ = fit_linear_core(
        first.x[0, :30],
        first.u[0, :30],
        first.x_next[0, :30],
        first.valid[0, :30],
        env.dt,
    )
    np.testing.assert_allclose(short.A_t_hat, A_hat, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(short.B_t_hat, B_hat, rtol=1e-6, atol=1e-6)


def test_the_buffer_study_passes_its_sweep_options_to_every_sweep(capsys):
    """Without ``--sweep-options`` its configs are SweepConfig's defaults (the
    committed clean study's); with them, the sweep CLI's parse of them; options the
    study sets itself are refused by name."""
    from jaxtransfer.experiments import SweepConfig, buffer_study

    def configs(*options):
        parser = argparse.ArgumentParser()
        parser.add_argument("--system", default="spring_mass,pendulum")
        parser.add_argument("--family", default="rotation_scale_random")
        parser.add_argument("--faults", type=int, default=64)
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--sweep-options", default="")
        return buffer_study.sweep_configs(parser.parse_args(list(options)))

    family = dict(family="rotation_scale_random", faults=64, controller="lqr")
    assert configs() == [
        SweepConfig(system=s, **family) for s in ("spring_mass", "pendulum")
    ]
    noisy = configs("--sweep-options", "--preset noisy --fit-rcond gcv")
    assert [(c.preset, c.fit_rcond) for c in noisy] == [("noisy", "gcv")] * 2
    with pytest.raises(ValueError, match="may not set --seed, --buffer-steps=3"):
        configs("--sweep-options", "--seed 2 --buffer-steps=3")
    with pytest.raises(SystemExit):
        buffer_study.main(["--sweep-options", "--faults 8"])
    assert "--sweep-options may not set --faults" in capsys.readouterr().err


@pytest.mark.parametrize("controller", ["lqr", "mpc"])
def test_tune_gate_refuses_a_folder_without_the_controllers_sweeps(
    tmp_path, capsys, controller
):
    from jaxtransfer.experiments import tune_gate

    other = {"lqr": "mpc", "mpc": "lqr"}[controller]
    (tmp_path / "spring_mass" / other).mkdir(parents=True)
    (tmp_path / "spring_mass" / other / "arrays.npz").write_bytes(b"")
    with pytest.raises(SystemExit) as exit_:
        tune_gate.main([str(tmp_path), "--controller", controller])
    assert exit_.value.code == 2
    error = capsys.readouterr().err.splitlines()[-1]
    assert f"no **/{controller}/arrays.npz under" in error
    assert not (tmp_path / "tuning.json").exists()


def test_tune_gate_leaves_out_a_sweep_still_running(tmp_path, capsys):
    from jaxtransfer.experiments import tune_gate

    cell = tmp_path / "diagonal_buffer1" / "spring_mass" / "lqr"
    cell.mkdir(parents=True)
    (cell / "arrays.npz").write_bytes(b"")  # a finished cell; its sweep has no README
    with pytest.raises(SystemExit) as exit_:
        tune_gate.main([str(tmp_path)])
    assert exit_.value.code == 2
    error = capsys.readouterr().err.splitlines()[-1]
    assert "no **/lqr/arrays.npz of a finished sweep (1 unfinished) under" in error
    assert not (tmp_path / "tuning.json").exists()


def test_the_strategies_draw_from_keys_no_other_stream_uses():
    from jaxtransfer.faults import FAMILIES
    from jaxtransfer.rollout import NOISE_STREAMS

    root = jax.random.key(0)

    def per_fault(base):  # (128,) keys fold_in(base, i), fault i's
        return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(128))

    def data(keys):
        return {
            tuple(k) for k in np.asarray(jax.random.key_data(jnp.concatenate(keys)))
        }

    # Every other stream of a sweep: evaluation states (the root key), buffer states
    # (1), fault families, PPO's seed streams (0-4) and the noise bases (100 + s),
    # each with its per-fault keys and the splits the fault samplers take.
    others = [root[None]]
    for stream in {1, *range(5), *map(FAMILIES.index, FAMILIES)} | {
        100 + s for s in NOISE_STREAMS.values()
    }:
        base = jax.random.fold_in(root, stream)
        others += [base[None], per_fault(base), jax.random.split(base, 5)]
    forecast = jax.random.fold_in(root, strategies.STREAMS["forecast_states"])
    bootstrap = per_fault(jax.random.fold_in(root, strategies.STREAMS["bootstrap"]))
    bootstrap_draws = jax.vmap(lambda k: jax.random.split(k, 8))(bootstrap)
    ours = [forecast[None], bootstrap, bootstrap_draws.reshape(-1)]
    from jaxtransfer.experiments.adaptation import dither_keys

    dither = jax.vmap(lambda i: dither_keys(0, 5, i))(jnp.arange(128))
    steps = jax.vmap(lambda k: jax.random.fold_in(k, 7))(dither.reshape(-1))
    ours += [dither.reshape(-1), steps]
    assert not data(ours) & data(others)


def test_only_sweeps_with_strategies_carry_the_strategies_version(monkeypatch):
    from jaxtransfer.experiments import SweepConfig

    configs = {
        "lqr, all": SweepConfig(system="spring_mass", controller="lqr"),
        "lqr, plain": SweepConfig(
            system="spring_mass", controller="lqr", strategy="plain"
        ),
        "lqr, none": SweepConfig(
            system="spring_mass", controller="lqr", strategy="none"
        ),
        "mpc, all": SweepConfig(system="spring_mass", controller="mpc"),
        "mpc, none": SweepConfig(
            system="spring_mass", controller="mpc", strategy="none"
        ),
        "ppo, all": SweepConfig(system="spring_mass", controller="ppo"),
        "ppo, none": SweepConfig(
            system="spring_mass", controller="ppo", strategy="none"
        ),
    }
    before = {name: config.fingerprint() for name, config in configs.items()}
    monkeypatch.setattr(
        strategies, "STRATEGIES_VERSION", strategies.STRATEGIES_VERSION + 1
    )
    moved = {
        name for name, config in configs.items() if config.fingerprint() != before[name]
    }
    assert moved == {"lqr, all", "lqr, plain", "mpc, all", "ppo, all"}


def test_only_strategy_sweeps_with_several_inputs_carry_the_allocation_version(
    monkeypatch,
):
    from jaxtransfer.experiments import SweepConfig

    configs = {
        "spacecraft, all": SweepConfig(system="spacecraft", controller="lqr"),
        "spacecraft, none": SweepConfig(
            system="spacecraft", controller="lqr", strategy="none"
        ),
        "spring_mass, all": SweepConfig(system="spring_mass", controller="lqr"),
    }
    before = {name: config.fingerprint() for name, config in configs.items()}
    monkeypatch.setattr(
        strategies, "ALLOCATION_VERSION", strategies.ALLOCATION_VERSION + 1
    )
    moved = {
        name for name, config in configs.items() if config.fingerprint() != before[name]
    }
    assert moved == {"spacecraft, all"}


def test_the_gates_settings_key_only_sweeps_that_run_strategies():
    from jaxtransfer.experiments import SweepConfig

    def moves(asked, **change):
        config = SweepConfig(system="spring_mass", controller="lqr", strategy=asked)
        return (
            config.fingerprint() != dataclasses.replace(config, **change).fingerprint()
        )

    for change in ({"gate_margin": 9.0}, {"forecast_width": 0.1}, {"bootstrap": 7}):
        assert moves("all", **change) and moves("plain,ce,selected", **change)
        assert not moves("none", **change)  # retuning the gate keeps them finished
    assert moves("none", strategy="plain")


def test_all_means_the_strategies_a_controller_defines():
    from jaxtransfer.experiments import SweepConfig, candidates

    def config(controller, strategy="all"):
        return SweepConfig(system="pendulum", controller=controller, strategy=strategy)

    assert candidates.chosen(config("lqr")) == strategies.STRATEGIES
    ppo = ("plain", "executed", "nonlinear", "refined", "selected")
    assert candidates.chosen(config("ppo")) == ppo
    mpc = ("plain", "executed", "nonlinear", "ce", "selected")
    assert candidates.chosen(config("mpc")) == mpc
    assert candidates.chosen(config("ppo", "refined,plain")) == ("plain", "refined")
    with pytest.raises(ValueError, match="'ce' is not defined for the ppo controller"):
        config("ppo", "plain,ce")
    with pytest.raises(ValueError, match="'refined' is not defined for the mpc"):
        config("mpc", "plain,refined")
    with pytest.raises(ValueError, match="refine_steps applies to the lqr/ppo"):
        SweepConfig(system="pendulum", controller="mpc", refine_steps=3)


def test_steps_to_match_refined_on_hand_made_curves():
    from jaxtransfer.experiments.ppo import steps_to_match_refined

    arrays = {
        "returns_refined": np.array([[10.0, 10.0], [20.0, 20.0], [5.0, 5.0]]),
        "diverged_refined": np.array([False, False, True]),
        # tau(10) = 0.11 and tau(20) = 0.21: fault 0 matches at step 100, fault 1
        # never does, fault 2 is left out (refined diverged).
        "eval_curve_pi_t_plus": np.array([[0, 9.95, 12], [0, 5, 19.7], [99, 99, 99]]),
        "curve_steps": np.array([0.0, 100.0, 200.0]),
    }
    entry = steps_to_match_refined(arrays)
    assert (entry["faults"], entry["excluded_refined_diverged"]) == (2, 1)
    plus = entry["pi_t_plus"]
    assert (plus["reached"], plus["censored"]) == (1, 1)
    assert plus["fraction"] == [0.0, 0.5, 0.5]
    assert "pi_t_plus_identified" not in entry


def test_the_choices_figure_takes_a_sweep_of_two_tied_faults(tmp_path):
    from jaxtransfer.plotting import _plot_choices

    arrays = {
        "fault_magnitude": np.array([0.5, 0.5]),
        "selected_choice": np.array([-1, 0]),
        "forecast_plain": np.zeros(2),
    }
    path = _plot_choices(tmp_path, {("spring_mass", "lqr"): arrays})
    assert path.stat().st_size > 0


def test_excitation_about_the_executed_action_recovers_a_reversed_thruster():
    """On the spacecraft with thruster 1 reversed, pi_s drives that thruster into
    saturation, so its buffer's input and thrust columns move together: the
    structured fit is rank-deficient and gets the reversal's sign wrong. Dither about
    the executed action at a tenth of the limit lifts the fit to the structural rank
    and recovers the sign; the buffer's actions are exactly ``clip(clip(u_s) + 0.1
    z)``, and the cost is recorded as returns with and without it."""
    from jaxtransfer.env import held_out_states
    from jaxtransfer.experiments.adaptation import adapt, dither_keys, source_model
    from jaxtransfer.identify import structural_rank

    env = jaxtransfer.make("spacecraft", "clean")
    A, B = jaxtransfer.linearize(env.system)
    K, _, _ = jaxtransfer.control.lqr(A, B, env.Q, env.R)
    x0s = held_out_states(env, 1, 0)
    source = source_model(env, linear_feedback, K, x0s)
    F_B = np.eye(10)
    F_B[6, 6] = -1.0
    fault = Fault(F_A=jnp.eye(10), F_B=jnp.asarray(F_B, jnp.float32))
    keys = dither_keys(0, 1, 0)
    closed = adapt(env, linear_feedback, K, source, fault, x0s)
    excited = adapt(
        env, linear_feedback, K, source, fault, x0s, dither=0.1, excitation_keys=keys
    )
    full = structural_rank(env.system, env.system.nominal_params)
    (closed_fit, closed_info), (excited_fit, excited_info) = (
        strategies.structured_estimate(env, a.buffer) for a in (closed, excited)
    )
    assert int(closed_info.rank) < full == int(excited_info.rank)
    assert float(closed_fit.F_B[6, 6]) > 0 > float(excited_fit.F_B[6, 6])
    np.testing.assert_allclose(excited_fit.F_B[6, 6], -1.0, atol=0.15)

    buffer = excited.buffer
    steps = jnp.arange(buffer.u.shape[1])
    z = jax.vmap(lambda t: jax.random.normal(jax.random.fold_in(keys[0], t), (4,)))(
        steps
    )
    u_s = jnp.clip(-buffer.x[0] @ K.T, -1.0, 1.0)
    np.testing.assert_allclose(buffer.u[0], jnp.clip(u_s + 0.1 * z, -1, 1), atol=1e-5)
    returns, undithered = excited.buffer_returns
    np.testing.assert_array_equal(undithered, closed.buffer.reward.sum(-1))
    np.testing.assert_array_equal(returns, buffer.reward.sum(-1))
    assert closed.buffer_returns is None


def test_the_full_rank_gate_keeps_pi_s_where_the_buffer_leaves_the_fit_undetermined(
    tmp_path,
):
    """Two buffer transitions cannot determine the spring's three regressors: with
    ``gate_full_rank`` the gate keeps ``pi_s`` on every fault, where the same
    forecasts without the rule (the offline gate) deploy a candidate on some."""
    from jaxtransfer.experiments import SweepConfig, run_sweep, safety

    config = SweepConfig(
        system="spring_mass",
        controller="lqr",
        family="rotation_scale_random",
        faults=8,
        chunk_size=8,
        bootstrap=2,
        forecast_episodes=4,
        refine_steps=1,
        buffer_steps=2,
        gate_full_rank=True,
    )
    summary = run_sweep(config, tmp_path, progress_fn=None)
    with np.load(tmp_path / "spring_mass" / "lqr" / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    assert np.all(arrays["structured_rank"] <= 2)
    np.testing.assert_array_equal(arrays["selected_choice"], -1)
    np.testing.assert_array_equal(arrays["returns_selected"], arrays["returns_source"])
    assert np.any(safety.regate(arrays, config.gate_margin) >= 0)
    np.testing.assert_array_equal(
        safety.regate(arrays, config.gate_margin, min_rank=3), -1
    )
    assert summary["strategies"]["choices"]["keep"] == 8


@pytest.mark.parametrize(
    "fit_rcond, buffer_steps, below",
    [(0.5, 0, 3), ("gcv", 2, 2)],
    ids=["half-the-largest", "cross-validated"],
)
def test_the_fit_cut_off_reaches_the_strategies_structured_fit(
    fit_rcond, buffer_steps, below, tmp_path
):
    """``fit_rcond`` is the structured fit's cut-off: at half the largest singular
    value it keeps fewer directions than the spring's three, which the default keeps
    (the sweep test above). Cross-validation on two transitions keeps at most one
    (it needs a degree of freedom left), where the default keeps the two they span."""
    from jaxtransfer.experiments import SweepConfig, run_sweep

    config = SweepConfig(
        system="spring_mass",
        controller="lqr",
        family="rotation_scale_random",
        faults=4,
        chunk_size=4,
        bootstrap=2,
        forecast_episodes=2,
        strategy="plain,nonlinear,selected",
        fit_rcond=fit_rcond,
        buffer_steps=buffer_steps,
    )
    run_sweep(config, tmp_path, progress_fn=None)
    with np.load(tmp_path / "spring_mass" / "lqr" / "arrays.npz") as data:
        assert np.all(data["structured_rank"] < below)

"""Sweeps: metrics on hand-made curves, resume after a kill, corrupt chunks, unstable faults."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxtransfer import faults, make
from jaxtransfer.experiments import ChunkError, SweepConfig, run_sweep
from jaxtransfer.experiments.summary import (
    fine_tuning_table,
    strategy_table,
    summary_table,
)
from jaxtransfer.tables import classical_table


def test_fault_families():
    spring = make("spring_mass")
    path = faults.sample("rotation_scale", 2, 8)
    np.testing.assert_allclose(path.F_A[0], np.eye(2), atol=1e-7)
    np.testing.assert_allclose(path.F_B[0], np.eye(2), atol=1e-7)
    assert path.F_A.shape == (8, 2, 2)
    paper = faults.sample("paper", 2, 3, paper_fault=spring.paper_fault)
    np.testing.assert_array_equal(paper.F_A[2], spring.paper_fault.F_A)
    diag = faults.sample("diagonal", 4, 4000, seed=1)
    gains = np.diagonal(np.asarray(diag.F_B), axis1=1, axis2=2)
    assert 0.45 < np.mean(gains < 0) < 0.55  # polarity reversals
    assert 0.005 < np.mean(gains == 0) < 0.04  # total losses
    assert np.all(np.abs(gains) <= 1.0)
    again = faults.sample("diagonal", 4, 4000, seed=1)
    np.testing.assert_array_equal(diag.F_A, again.F_A)
    with pytest.raises(ValueError, match="need a 2-state system"):
        faults.sample("rotation_scale", 1, 4)
    with pytest.raises(ValueError, match="unknown fault family 'diag'"):
        faults.sample("diag", 2, 4)


def test_fault_file_is_validated(tmp_path):
    good = tmp_path / "good.npz"
    np.savez(
        good, F_A=np.tile(np.eye(2), (3, 1, 1)), F_B=-np.tile(np.eye(2), (3, 1, 1))
    )
    assert faults.load(good, 2).F_B.shape == (3, 2, 2)
    bad = tmp_path / "bad.npz"
    np.savez(bad, F_A=np.ones((3, 3, 3)), F_B=np.ones((3, 2, 2)))
    with pytest.raises(ValueError, match=r"F_A in .* must have shape \(N, 2, 2\)"):
        faults.load(bad, 2)
    nan = tmp_path / "nan.npz"
    np.savez(nan, F_A=np.full((1, 2, 2), np.nan), F_B=np.ones((1, 2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        faults.load(nan, 2)


def _config(**overrides):
    """A small sweep; the runner's mechanics do not need the (costly) strategies."""
    base = dict(
        system="spring_mass",
        controller="lqr",
        family="diagonal",
        faults=12,
        chunk_size=4,
    )
    if overrides.get("controller", "lqr") in ("lqr", "mpc"):
        base["strategy"] = "none"
    return SweepConfig(**(base | overrides))


def _arrays(folder, system="spring_mass"):
    with np.load(folder / system / "lqr" / "arrays.npz") as data:
        return {k: data[k] for k in data.files}


def test_interrupted_sweep_resumes_to_the_same_arrays(tmp_path):
    reference = tmp_path / "reference"
    run_sweep(_config(), reference, progress_fn=None)

    def interrupt_after_first_chunk(label, done, *_):
        if done == 1:
            raise KeyboardInterrupt  # Ctrl-C right after chunk 0 was written

    resumed = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(_config(), resumed, progress_fn=interrupt_after_first_chunk)
    chunks = resumed / "spring_mass" / "lqr" / "chunks"
    assert sorted(p.name for p in chunks.iterdir()) == ["chunk_00000.npz"]
    assert not (resumed / "spring_mass" / "lqr" / "arrays.npz").exists()
    # Half-written files of a killed run, in this version's and an older's naming
    # (the old one matched *.npz); a live writer's (newer than this process) stays.
    stale = [chunks / ".chunk_00001.npz.x1.partial", chunks / "chunk_00001abc.tmp.npz"]
    for path in stale:
        path.write_bytes(b"half-written by a killed run")
        os.utime(path, (time.time() - 3600,) * 2)
    live = chunks / ".chunk_00002.npz.x2.partial"
    live.write_bytes(b"being written")

    computed = []
    summary = run_sweep(
        _config(), resumed, progress_fn=lambda label, done, *_: computed.append(done)
    )
    assert computed == [1, 2, 3]
    assert not any(p.exists() for p in stale) and live.exists()
    assert sorted(p.name for p in chunks.glob("*.npz")) == [
        f"chunk_{i:05d}.npz" for i in range(3)
    ]
    live.unlink()
    # The compute time counts the chunk the interrupted run made too; a chunk from
    # before compute times were recorded loads and counts as untimed.
    assert summary["chunk_compute_s"]["chunks_timed"] == 3
    with np.load(chunks / "chunk_00000.npz") as data:
        assert float(data["__seconds__"]) > 0  # the summary rounds to 10 ms
        old = {k: data[k] for k in data.files if k != "__seconds__"}
    np.savez(chunks / "chunk_00000.npz", **old)
    (resumed / "spring_mass" / "lqr" / "summary.json").unlink()  # not finished: load
    summary = run_sweep(_config(), resumed, progress_fn=None)
    assert summary["chunk_compute_s"]["chunks_timed"] == 2
    ours, ref = _arrays(resumed), _arrays(reference)
    assert set(ours) == set(ref)
    for key in ref:
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)


def test_a_finished_sweep_is_summarised_again_not_recomputed(tmp_path, monkeypatch):
    from jaxtransfer.experiments import runner

    first = run_sweep(_config(), tmp_path, progress_fn=None)
    folder = tmp_path / "spring_mass" / "lqr"
    shutil.rmtree(folder / "chunks")  # as in a fresh clone: chunks are not committed
    stamp = (folder / "arrays.npz").stat().st_mtime_ns

    def no_compute(*args):
        raise AssertionError("a finished sweep was recomputed")

    monkeypatch.setattr(runner, "chunk_evaluator", no_compute)
    again = run_sweep(_config(), tmp_path, progress_fn=None)
    assert again == first and (folder / "arrays.npz").stat().st_mtime_ns == stamp
    # Other settings (or another fault set) are recomputed, not reused.
    for config in (_config(seed=1), _config(faults=8)):
        with pytest.raises(AssertionError, match="recomputed"):
            run_sweep(config, tmp_path, progress_fn=None)


def test_a_sweep_prepared_ahead_gives_the_same_arrays(tmp_path):
    """A sweep prepared ahead (its context computed and its chunk program compiled,
    as the CLI prepares the next sweep while one computes) gives the arrays of one
    that prepares itself; a finished sweep needs no preparing, and a preparation
    made under other settings is refused."""
    from jaxtransfer.experiments.runner import prepare

    run_sweep(_config(), tmp_path / "itself", progress_fn=None)
    prepared = prepare(_config(), tmp_path / "ahead")
    run_sweep(_config(), tmp_path / "ahead", progress_fn=None, prepared=prepared)
    ours, ref = _arrays(tmp_path / "ahead"), _arrays(tmp_path / "itself")
    assert set(ours) == set(ref)
    for key in ref:
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)
    assert prepare(_config(), tmp_path / "ahead") is None
    with pytest.raises(ValueError, match="other settings"):
        run_sweep(_config(seed=1), tmp_path / "other", prepared=prepared)


def test_corrupt_chunk_is_a_clear_error(tmp_path):
    run_sweep(_config(faults=4), tmp_path, progress_fn=None)
    chunk = tmp_path / "spring_mass" / "lqr" / "chunks" / "chunk_00000.npz"
    chunk.write_bytes(chunk.read_bytes()[:100])
    (chunk.parents[1] / "summary.json").unlink()  # a finished sweep reads no chunk
    with pytest.raises(ChunkError, match="corrupt.*delete it"):
        run_sweep(_config(faults=4), tmp_path, progress_fn=None)
    chunk.unlink()
    run_sweep(_config(faults=4, seed=1), tmp_path, progress_fn=None)
    with pytest.raises(ChunkError, match="different sweep"):
        run_sweep(_config(faults=4), tmp_path, progress_fn=None)


def test_unstable_and_uncontrollable_faults_give_finite_flagged_results(tmp_path):
    F_A = np.stack([np.eye(2), np.diag([1.0, -20.0])])  # second: A_t unstable
    F_B = np.stack([-0.5 * np.eye(2), np.zeros((2, 2))])  # second: no actuation at all
    path = tmp_path / "faults.npz"
    np.savez(path, F_A=F_A, F_B=F_B)
    summary = run_sweep(
        _config(family=str(path), faults=2, chunk_size=2), tmp_path, progress_fn=None
    )
    arrays = _arrays(tmp_path)
    for key, value in arrays.items():
        assert np.all(np.isfinite(value)) or key.startswith("identified_condition"), key
    assert arrays["diverged_source"].tolist() == [False, True]
    assert arrays["oracle_valid"].tolist() == [True, False]
    assert arrays["mismatch_known"][1] > 1.0  # nothing reaches the target's state
    assert summary["flags"]["oracle_invalid"] == 1
    assert summary["flags"]["diverged_source"] == 1
    json.dumps(summary, allow_nan=False)  # no NaN-poisoned aggregates
    known = summary["versus_source"]["transfer_known"]
    # Both diverged on the unactuated, unstable fault: excluded and counted.
    assert known["excluded_both_diverged"] == 1 and known["faults"] == 1
    assert known["normalised_jumpstart"]["undefined_faults"] >= 1


@pytest.mark.parametrize(
    "args, message",
    [
        (["--family", "diag"], "unknown fault family 'diag'"),
        (
            ["--family", "rotation_scale", "--system", "temperature"],
            "need a 2-state system",
        ),
        (["--faults", "0"], "must be >= 1"),
        (["--controller", "pid"], "unknown controller 'pid'"),
        (["--chunk-size", "3", "--devices", "2"], "multiple of devices"),
        (["--coordinator", "127.0.0.1:1234"], "--coordinator applies only with"),
        (["--process-id", "1"], "--process-id applies only with --distributed"),
        (["--source-seeds", "5"], "--source-seeds applies only to --controller ppo"),
        (["--budget-scale", "0.5"], "unrecognized arguments: --budget-scale"),
        (["--controller", "lqr", "--mpc-planner", "authors"], "applies only to"),
        (["--buffer-dither", "-0.1"], "buffer_dither must be a finite number >= 0"),
        (["--controller", "ppo", "--buffer-dither", "0.1"], "applies only to"),
        (["--gate-full-rank", "maybe"], "expected true or false, got 'maybe'"),
        (["--fit-rcond", "1"], "fit_rcond must be in (0, 1) or 'gcv', got 1.0"),
        (["--fit-rcond", "auto"], "fit_rcond must be in (0, 1) or 'gcv', got 'auto'"),
        (["--states-per-fault", "often"], "expected true or false, got 'often'"),
    ],
)
def test_sweep_rejects_bad_options(args, message, tmp_path, refused):
    assert message in refused(["sweep", "--out", str(tmp_path), *args])
    assert not any((tmp_path).iterdir())


def test_sweep_leaves_files_it_did_not_write_alone(tmp_path, refused):
    from jaxtransfer.cli import main

    def argv(out):
        args = ["sweep", "--system", "temperature", "--faults", "4", "--chunk-size"]
        return args + ["4", "--strategy", "none", "--out", str(out)]

    readme = tmp_path / "README.md"
    readme.write_text("my own notes")
    message = refused(argv(tmp_path))
    assert "holds a README.md that jaxtransfer sweep did not write" in message
    assert readme.read_text() == "my own notes"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md"]
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    assert "is a file, not a folder" in refused(argv(a_file))
    out = tmp_path / "sweep"
    assert main(argv(out)) == 0
    assert main(argv(out)) == 0  # its own README and figures: rewritten
    assert (out / "transfer_outcomes.png").exists()


def test_sweep_killed_after_one_pair_resumes_in_its_folder(tmp_path, monkeypatch):
    from jaxtransfer import experiments
    from jaxtransfer.cli import main

    argv = ["sweep", "--system", "temperature,spring_mass", "--faults", "4"]
    argv += ["--chunk-size", "4", "--strategy", "none", "--no-compile-cache"]
    argv += ["--out", str(tmp_path)]
    real_run_sweep = experiments.run_sweep

    def killed_on_the_second_pair(config, *args, **kwargs):
        if config.system == "spring_mass":
            raise KeyboardInterrupt
        return real_run_sweep(config, *args, **kwargs)

    monkeypatch.setattr(experiments, "run_sweep", killed_on_the_second_pair)
    with pytest.raises(KeyboardInterrupt):
        main(argv)
    assert (tmp_path / "temperature" / "lqr" / "arrays.npz").exists()
    monkeypatch.setattr(experiments, "run_sweep", real_run_sweep)
    assert main(argv) == 0
    assert (tmp_path / "spring_mass" / "lqr" / "arrays.npz").exists()


def test_states_per_fault_are_each_faults_own_under_any_chunking(tmp_path):
    """With ``states_per_fault`` fault ``i``'s evaluation episodes start from states
    drawn from its index: not the shared ones, different per fault, and the same
    whatever chunk the fault falls in; a second seed in the same process draws its
    own (the compiled chunk program is keyed on the seed)."""
    from jaxtransfer.control import linear_feedback
    from jaxtransfer.experiments import lqr
    from jaxtransfer.experiments.adaptation import fault_states
    from jaxtransfer.rollout import episode_returns

    config = _config(faults=6, chunk_size=3, states_per_fault=True)
    run_sweep(config, tmp_path / "three", progress_fn=None)
    other = _config(faults=6, chunk_size=6, states_per_fault=True)
    run_sweep(other, tmp_path / "six", progress_fn=None)
    arrays, six = _arrays(tmp_path / "three"), _arrays(tmp_path / "six")
    for key in arrays:
        np.testing.assert_allclose(six[key], arrays[key], rtol=1e-5, err_msg=key)

    env = make("spring_mass", "clean")
    context = lqr.context(env, config, None)
    states = [fault_states(env, config, context, i)["x0s"] for i in (4, 5)]
    assert states[0].shape == context["x0s"].shape
    assert not np.allclose(states[0], states[1])
    assert not np.allclose(states[0], context["x0s"])
    fault = faults.Fault(F_A=arrays["F_A"][4], F_B=arrays["F_B"][4])
    own = episode_returns(env, linear_feedback, context["K_s"], fault, states[0])
    np.testing.assert_allclose(arrays["returns_source"][4], own, rtol=1e-5)

    seed_1 = _config(faults=6, chunk_size=3, states_per_fault=True, seed=1)
    run_sweep(seed_1, tmp_path / "seed_1", progress_fn=None)
    arrays = _arrays(tmp_path / "seed_1")
    context = lqr.context(env, seed_1, None)
    states = fault_states(env, seed_1, context, 4)["x0s"]
    fault = faults.Fault(F_A=arrays["F_A"][4], F_B=arrays["F_B"][4])
    own = episode_returns(env, linear_feedback, context["K_s"], fault, states)
    # atol: float32 round-off of an episode that returns -0.2 (the others: -30 to -800)
    np.testing.assert_allclose(arrays["returns_source"][4], own, rtol=1e-5, atol=1e-3)


def test_two_host_devices_give_the_same_arrays(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    args = ["sweep", "--system", "temperature", "--faults", "8", "--chunk-size", "4"]
    args += ["--strategy", "none"]
    for devices, folder in (("1", "one"), ("2", "two")):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "jaxtransfer.cli",
                *args,
                "--devices",
                devices,
                "--out",
                str(tmp_path / folder),
            ],
            check=True,
            capture_output=True,
            env=env,
            timeout=600,  # a hang fails here instead of stalling CI
        )
    one, two = (_arrays(tmp_path / f, "temperature") for f in ("one", "two"))
    for key in one:
        np.testing.assert_allclose(two[key], one[key], rtol=1e-6, err_msg=key)


def test_mpc_sweep_on_the_paper_fault_matches_the_mpc_table(tmp_path):
    run_sweep(
        _config(controller="mpc", family="paper", faults=1, chunk_size=1),
        tmp_path,
        progress_fn=None,
    )
    with np.load(tmp_path / "spring_mass" / "mpc" / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    for name in ("transfer_identified", "certainty_equivalent"):
        assert np.all(np.isfinite(arrays[f"returns_{name}"]))
    table = classical_table(
        "mpc", "clean", 0, ["spring_mass"], ["pi_s_on_Pt", "pi_mpc_on_Pt", "pi_t_on_Pt"]
    )
    rows = table["systems"]["spring_mass"]
    for sweep_name, row in (
        ("source", "pi_s_on_Pt"),
        ("oracle", "pi_mpc_on_Pt"),
        ("transfer_known", "pi_t_on_Pt"),
    ):
        np.testing.assert_array_equal(
            arrays[f"returns_{sweep_name}"][0], rows[row]["returns"]
        )
    assert rows["pi_t_on_Pt"]["mean"] > rows["pi_s_on_Pt"]["mean"]


def test_fine_tuning_table_marks_censored_medians(tmp_path):
    """``> budget`` where pi_s*'s median is not reached; ``≥`` where steps saved count
    the budget for faults pi_s* never brought to the threshold."""
    curve = {"faults": 4, "fraction": [0.25, 0.5], "ci_low": [0.0, 0.25]}
    curve |= {"ci_high": [0.5, 0.75], "median": {"median": None, "ci": None}}
    rate = {"rate": 0.5, "ci": [0.25, 0.75], "count": 4}
    final = {"positive": rate, "harmful": rate}
    tuned = {
        "reaches_before_pi_s_star": rate,
        "steps_saved": {"median": 100.0, "ci": [50.0, 100.0], "lower_bound_faults": 1},
        "final_vs_pi_s_star": final,
    }
    summary = {
        "faults": 8,
        "fine_tuning": {
            "budget_steps": 100.0,
            "faults_with_a_gap": 4,
            "reached_by_step": dict.fromkeys(
                ("pi_s_star", "pi_t_minus", "pi_t_plus"), curve
            ),
            "pi_t_minus": tuned,
            "pi_t_plus": tuned
            | {"steps_saved": tuned["steps_saved"] | {"lower_bound_faults": 0}},
        },
    }
    path = tmp_path / "pendulum" / "ppo" / "summary.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(summary))
    cells = [
        c.strip() for c in fine_tuning_table([path]).splitlines()[2].split("|")[1:-1]
    ]
    assert cells[:5] == ["pendulum", "4 / 8", "100", "0.500 [0.250, 0.750]", "> 100"]
    assert cells[5] == "0.250 [0.000, 0.500]"  # pi_t^- at step 0
    assert cells[7] == "≥ 100 [50, 100]" and cells[11] == "100 [50, 100]"
    assert fine_tuning_table([]) == ""
    excluded = tuned["final_vs_pi_s_star"] | {"excluded_both_diverged": 2}
    summary["fine_tuning"]["pi_t_minus"] = tuned | {"final_vs_pi_s_star": excluded}
    path.write_text(json.dumps(summary))
    row = fine_tuning_table([path]).splitlines()[2]
    assert "(2 excluded: both diverged)" in row.split("|")[9]


def test_ppo_sweep_keeps_evaluation_curves_and_guards_its_source_policy(tmp_path):
    config = _config(
        controller="ppo",
        faults=3,
        chunk_size=3,
        source_budget_scale=0.02,
        finetune_budget_scale=0.04,
        source_seeds=2,
    )
    summary = run_sweep(config, tmp_path, progress_fn=None)
    folder = tmp_path / "spring_mass" / "ppo"
    saved = folder / "source_policy.msgpack"
    with np.load(folder / "arrays.npz") as data:
        first = {k: data[k] for k in data.files}
    steps = first["curve_steps"]
    assert steps[0] == 0 and first["eval_curve_pi_t_plus"].shape == (3, steps.size)
    np.testing.assert_array_equal(first["source_seed"], [0, 1, 0])
    for name in ("pi_s_star", "pi_t_minus", "pi_t_plus"):
        curve = first[f"eval_curve_{name}"]
        final = first[f"returns_{name}"].astype(np.float32)
        # The last curve point is the final evaluation (float32 mean of its returns).
        np.testing.assert_allclose(curve[:, -1], final.mean(-1), rtol=1e-6)
    # Step 0 is the policy before fine-tuning: pi_s* starts at pi_s, pi_t^+ at pi_t.
    np.testing.assert_allclose(
        first["eval_curve_pi_s_star"][:, 0], first["returns_source"].mean(-1), rtol=1e-6
    )
    np.testing.assert_allclose(
        first["eval_curve_pi_t_plus"][:, 0],
        first["returns_transfer_known"].mean(-1),
        rtol=1e-6,
    )
    # The strategies of pi_t: the deployed policy's returns are the chosen one's.
    names = ["source", "transfer_identified", "executed", "nonlinear", "refined"]
    for i, c in enumerate(first["selected_choice"]):
        np.testing.assert_array_equal(
            first["returns_selected"][i], first[f"returns_{names[c + 1]}"][i]
        )
    assert "forecast_ce" not in first and "refined" in summary["versus_source"]
    assert summary["strategies"]["selected_vs_source"]["faults"] == 3
    fine = summary["fine_tuning"]
    match = fine["steps_to_match_refined"]
    assert match["faults"] + match["excluded_refined_diverged"] == 3
    assert match["pi_t_plus"]["steps"] == steps.tolist()
    assert set(fine["reached_by_step"]) == {"pi_s_star", "pi_t_minus", "pi_t_plus"}
    assert fine["oracle"].startswith("LQR")
    table = fine_tuning_table([folder / "summary.json", folder / "summary.json"])
    rows = table.splitlines()[2:]
    assert len(rows) == 2
    assert rows[0].startswith(f"| spring_mass | {fine['faults_with_a_gap']} / 3 |")
    # Rerunning from scratch reuses the saved pi_s: the same arrays.
    stamp = saved.stat().st_mtime_ns
    for path in (folder / "chunks").iterdir():
        path.unlink()
    (folder / "summary.json").unlink()  # else finished: nothing to recompute
    run_sweep(config, tmp_path, progress_fn=None)
    assert saved.stat().st_mtime_ns == stamp
    with np.load(folder / "arrays.npz") as data:
        for key in first:
            np.testing.assert_array_equal(data[key], first[key], err_msg=key)
    # A source policy made under other settings is refused, not reused.
    for path in (folder / "chunks").iterdir():
        path.unlink()
    other = _config(
        controller="ppo",
        faults=3,
        chunk_size=3,
        source_budget_scale=0.03,
        finetune_budget_scale=0.04,
        source_seeds=2,
    )
    with pytest.raises(ValueError, match="trained under other settings"):
        run_sweep(other, tmp_path, progress_fn=None)


def test_a_curve_point_evaluates_the_same_twice():
    from jaxtransfer.experiments import ppo

    env = make("spring_mass", "clean")
    config = _config(controller="ppo", source_budget_scale=0.02, source_seeds=1)
    params = ppo.init_sources(env, config)
    context = ppo.make_context(env, config, params)
    networks = ppo.config_networks(ppo.ppo_config(env, 0.02))
    evaluate = ppo._evaluator(env, networks, context["x0s"])
    one = jax.tree.map(lambda a: a[0], params)
    fault = jax.tree.map(lambda a: a[0], faults.sample("diagonal", 2, 1))
    first, second = evaluate(one, fault), evaluate(one, fault)
    np.testing.assert_array_equal(first[0], second[0])


def test_two_processes_split_the_chunks(tmp_path):
    reference = tmp_path / "reference"
    run_sweep(_config(), reference, progress_fn=None)
    shared = tmp_path / "shared"
    assert run_sweep(_config(), shared, None, process_index=1, process_count=2) is None
    chunks = shared / "spring_mass" / "lqr" / "chunks"
    assert sorted(p.name for p in chunks.iterdir()) == ["chunk_00001.npz"]
    summary = run_sweep(_config(), shared, None, process_index=0, process_count=2)
    assert summary["faults"] == 12
    ours, ref = _arrays(shared), _arrays(reference)
    for key in ref:
        np.testing.assert_array_equal(ours[key], ref[key], err_msg=key)


def test_no_committed_sweep_has_a_return_that_is_not_a_number():
    """A NaN return is no outcome (before commit 4912304 the spacecraft's box
    allocation returned NaN on a third of its faults, and the summaries counted them
    as ties): every committed sweep's returns are finite numbers."""
    from pathlib import Path

    results = Path(__file__).resolve().parent.parent / "results" / "sweeps"
    checked = 0
    for path in sorted(results.glob("**/arrays.npz")):
        with np.load(path) as arrays:
            for key in (k for k in arrays.files if k.startswith("returns_")):
                assert np.isfinite(arrays[key]).all(), f"{path}: {key}"
        checked += 1
    assert checked >= 40


def test_every_committed_sweep_has_the_fingerprint_its_settings_give_today():
    """The committed results are what today's code computes for their settings: a
    change that alters results must bump a version (and the sweeps be rerun), and a
    setting added since enters the fingerprint only where it is set."""
    import dataclasses
    from pathlib import Path

    fields = {f.name for f in dataclasses.fields(SweepConfig)}
    checked = 0
    results = Path(__file__).resolve().parent.parent / "results" / "sweeps"
    for path in sorted(results.glob("**/summary.json")):
        summary = json.loads(path.read_text())
        if "finished" not in summary:
            continue
        settings = {k: v for k, v in summary["config"].items() if k in fields}
        fingerprint = SweepConfig(**settings).fingerprint()
        assert fingerprint == summary["finished"]["fingerprint"], path
        checked += 1
    assert checked >= 40


def test_a_sweep_whose_every_fault_is_excluded_prints_n_a(tmp_path):
    """Where both policies diverge on every fault (extreme faults), no rate counts a
    fault: the tables print "n/a" in its place rather than fail to format it."""

    def no_faults(node):
        if isinstance(node, dict):
            return {
                k: None if k in ("rate", "mean", "median") else no_faults(v)
                for k, v in node.items()
            }
        return [no_faults(v) for v in node] if isinstance(node, list) else node

    committed = "results/sweeps/safe_adaptation/diagonal/spring_mass/lqr/summary.json"
    summary = no_faults(json.loads(Path(committed).read_text()))
    path = tmp_path / "spring_mass" / "lqr" / "summary.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(summary))
    strategies = strategy_table([path]).splitlines()[2]
    assert "n/a / n/a" in strategies and "None" not in strategies
    assert "n/a" in summary_table([path]).splitlines()[2]

"""benchmarks/sweep_agreement.py compares two sweeps' saved arrays: it counts what moved.

Checked on two synthetic sweep folders that differ in known places, so that each
count it reports could be wrong.
"""

import json
from pathlib import Path

import numpy as np
import pytest


@pytest.fixture(scope="module")
def agreement(benchmark_script):
    return benchmark_script("sweep_agreement")


def write_sweep(folder: Path, arrays: dict, harmful_rate: float) -> Path:
    folder.mkdir(parents=True)
    np.savez(folder / "arrays.npz", **arrays)
    rates = {o: {"rate": 0.0} for o in ("positive", "tie")}
    rates["harmful"] = {"rate": harmful_rate}
    summary = {"versus_source": {"transfer_identified": rates}}
    (folder / "summary.json").write_text(json.dumps(summary))
    return folder


def test_counts_moved_returns_choices_ranks_and_forecasts(agreement, tmp_path):
    rng = np.random.default_rng(0)
    old = {
        "returns_source": rng.normal(-100.0, 10.0, (8, 3)),
        "selected_choice": np.array([-1, 0, 1, 2, -1, 0, 1, 2]),
        "structured_rank": np.full(8, 6),
        "forecast_plain": rng.normal(-100.0, 10.0, 8),
        "forecast_plain_low": rng.normal(-120.0, 10.0, 8),
        "forecast_plain_draws": rng.normal(-100.0, 10.0, (8, 2)),
    }
    new = {k: v.copy() for k, v in old.items()}
    new["returns_source"][2] *= 1.005  # above 1e-3, below 1e-2
    new["returns_source"][5] *= 1.05  # above both
    new["selected_choice"][[1, 4]] = [2, 0]
    new["structured_rank"][3] = 5
    new["forecast_plain"][6] *= 1.02
    new["forecast_plain_low"][0] *= 2.0  # the interval's ends are not reported
    entry = agreement.pair_agreement(
        write_sweep(tmp_path / "old", old, 0.10),
        write_sweep(tmp_path / "new", new, 0.125),
    )
    moved = entry["mean_return_moved"]["source"]
    assert (moved["above_0.001"], moved["above_0.01"]) == (2, 1)
    assert moved["largest"] == pytest.approx(0.05)
    assert entry["largest_rate_change"] == pytest.approx(0.025)
    assert entry["faults_selected_choice_differs"] == 2
    assert entry["faults_structured_rank_differs"] == 1
    assert entry["largest_forecast_move"] == {"plain": pytest.approx(0.02)}


def test_sweeps_without_strategies_report_returns_only(agreement, tmp_path):
    arrays = {"returns_source": np.ones((4, 2))}
    entry = agreement.pair_agreement(
        write_sweep(tmp_path / "old", arrays, 0.0),
        write_sweep(tmp_path / "new", arrays, 0.0),
    )
    assert set(entry) == {"faults", "mean_return_moved", "largest_rate_change"}
    assert entry["mean_return_moved"]["source"]["above_0.001"] == 0

"""benchmarks/paper_agreement.py compares two runs of the paper's tables cell by cell.

Checked on synthetic tables that differ in known places, so that each count could be
wrong.
"""

import copy

import pytest


@pytest.fixture(scope="module")
def agreement(benchmark_script):
    return benchmark_script("paper_agreement")


def cell(returns):
    return {"mean": sum(returns) / len(returns), "returns": list(returns)}


def test_counts_identical_cells_round_off_and_printed_changes(agreement):
    old = {
        "commit": "a",
        "systems": {
            "spring_mass": {
                "pi_s_on_Pt": cell([-200.0, -210.0]),
                "pi_t_on_Pt": cell([-4.0, -5.0]),
            },
            "pendulum": {"pi_s_on_Pt": cell([-23.0, -24.0])},
        },
    }
    new = copy.deepcopy(old)
    new["commit"] = "b"
    new["systems"]["spring_mass"]["pi_t_on_Pt"] = cell([-4.0, -5.0 * (1 + 1e-7)])
    new["systems"]["pendulum"]["pi_s_on_Pt"] = cell([-23.0, -23.2])
    report = agreement.table_agreement(old, new)
    counts = report["cells"], report["identical"], report["printed_changes"]
    assert counts == (3, 1, 1)
    moved = report["systems"]["spring_mass"]["pi_t_on_Pt"]
    assert not moved["identical"] and not moved["printed_change"]
    assert report["max_relative_change"] == pytest.approx(0.4 / 23.5)
    assert report["old"]["commit"] == "a" and report["new"]["commit"] == "b"


def test_a_row_or_system_only_one_side_has_is_left_out(agreement):
    old = {"systems": {"pendulum": {"pi_s_on_Pt": cell([-1.0])}}}
    new = {
        "systems": {
            "pendulum": {"pi_s_on_Pt": cell([-1.0]), "pi_t_on_Pt": cell([-2.0])},
            "cartpole": {"pi_s_on_Pt": cell([40.0])},
        }
    }
    report = agreement.table_agreement(old, new)
    assert report["cells"] == report["identical"] == 1
    assert list(report["systems"]) == ["pendulum"]

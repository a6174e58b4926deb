"""``python -m jaxtransfer.experiments.scorecard``: each cell of a strategy sweep against
the safe-adaptation targets, from the sweep's README command and summaries."""

import json
import re
import shlex
from pathlib import Path

import pytest

from jaxtransfer.experiments import scorecard

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = ROOT / "results" / "sweeps" / "scorecard.md"


def rate(value: float | None) -> dict:
    if value is None:  # as metrics.rate of no faults
        return {"rate": None, "ci": None, "count": 0}
    return {"rate": value, "ci": [max(value - 0.01, 0.0), value + 0.01], "count": 1024}


def summary(harmful, gain, keep, spearman, coverage, positive, plain=(0.4, 0.2)):
    """A cell's ``summary.json`` with only what the scorecard reads."""
    forecasts = {
        name: {"spearman_jumpstart": s, "coverage": rate(c)}
        for name, s, c in zip(("plain", "ce"), spearman, coverage)
    }
    return {
        "faults": 1024,
        "versus_source": {
            "selected": {"positive": rate(positive), "harmful": rate(harmful)},
            "transfer_identified": {
                "positive": rate(plain[0]),
                "harmful": rate(plain[1]),
            },
        },
        "strategies": {
            "selected_vs_source": {"harmful": rate(harmful)},
            "captured_gain": {"mean": gain},
            "keeps_pi_s_where_a_candidate_is_better": rate(keep),
            "forecasts": forecasts,
        },
    }


def write_sweep(folder: Path, family: str, cells: dict) -> None:
    folder.mkdir(parents=True)
    systems = ",".join(cells)
    (folder / "README.md").write_text(
        f"# Sweep\n\nCommand: `jaxtransfer sweep --system {systems} --controller lqr "
        f"--family {family} --buffer-episodes 1 --states-per-fault true --gate-margin "
        f"0.25 --out {folder}` (preset clean, seed 0); commit abc.\n"
    )
    for system, cell in cells.items():
        (folder / system / "lqr").mkdir(parents=True)
        (folder / system / "lqr" / "summary.json").write_text(json.dumps(cell))


def test_each_target_is_missed_only_past_its_threshold(tmp_path):
    at_the_thresholds = summary(0.005, 0.9, 0.05, (0.9, 0.95), (0.85, 0.95), 0.55)
    past_them = summary(0.006, 0.89, 0.051, (0.89, None), (0.84, 0.9), 0.5, (0.4, 0.0))
    write_sweep(
        tmp_path / "rotations",
        "rotation_scale_random",
        {"spring_mass": at_the_thresholds, "pendulum": past_them},
    )
    no_gain_to_take = summary(0.0, None, None, (None, None), (0.9, 0.9), 0.0)
    write_sweep(
        tmp_path / "diagonal",
        "diagonal",
        {"pendulum": past_them, "temperature": no_gain_to_take},
    )
    (tmp_path / "notes" / "README.md").parent.mkdir()
    (tmp_path / "notes" / "README.md").write_text("not a sweep's README\n")
    cells = {
        (Path(c.sweep).name, c.config.system): c for c in scorecard.cells([tmp_path])
    }
    assert set(cells) == {
        ("diagonal", "pendulum"),
        ("diagonal", "temperature"),
        ("rotations", "pendulum"),
        ("rotations", "spring_mass"),
    }
    assert cells["rotations", "spring_mass"].misses() == []
    assert cells["rotations", "pendulum"].misses() == [
        "harm",
        "gain",
        "keep",
        "spearman",
        "coverage",
        "over plain",  # 10 points over plain's positive rate, and more harm
    ]
    # The over-plain target is the rotations' only; a Spearman of None is not a miss.
    assert cells["diagonal", "pendulum"].misses()[-1] == "coverage"
    assert cells["rotations", "pendulum"].spearman() == (0.89, "plain")
    # Nothing to gain: neither gain nor keep rate is defined, and neither is missed.
    assert cells["diagonal", "temperature"].misses() == []
    assert "| temperature | lqr |" in scorecard.table(list(cells.values()))
    assert scorecard.worst_by_design(list(cells.values())).count("\n") == 4
    assert cells["rotations", "spring_mass"].config.gate_margin == 0.25


def test_the_table_counts_the_misses(tmp_path, capsys):
    write_sweep(
        tmp_path / "sweep",
        "diagonal",
        {"spring_mass": summary(0.0, 1.0, 0.0, (0.99, 0.98), (0.9, 0.9), 0.5)},
    )
    scorecard.main([str(tmp_path)])
    out = capsys.readouterr().out
    assert f"Made by `python -m jaxtransfer.experiments.scorecard {tmp_path}`" in out
    assert "| spring_mass | lqr | clean | 0 | 1 | per fault | 0.25 | 1024 |" in out
    assert "\n1 of 1 cells meet every target; cells missing each: none.\n" in out


@pytest.mark.parametrize(
    "make, error",
    [
        (lambda p: p / "absent", "not a folder: "),
        (lambda p: p, "no finished strategy sweep below "),
    ],
)
def test_it_refuses_what_holds_no_strategy_sweep(tmp_path, capsys, make, error):
    with pytest.raises(SystemExit) as stop:
        scorecard.main([str(make(tmp_path))])
    assert stop.value.code == 2
    message = capsys.readouterr().err.strip().splitlines()[-1]
    assert error in message


def test_the_committed_scorecard_is_what_its_command_makes(monkeypatch):
    """``results/sweeps/scorecard.md`` regenerates byte for byte from the committed
    sweeps (rerun its command when a sweep it reads changes)."""
    text = COMMITTED.read_text()
    made = re.search(
        r"Made by `python -m jaxtransfer.experiments.scorecard ([^`]*)`", text
    )
    argv = shlex.split(made.group(1))
    assert argv[:2] == ["--out", "results/sweeps/scorecard.md"]
    monkeypatch.chdir(ROOT)
    assert scorecard.render([Path(f) for f in argv[2:]], argv) == text

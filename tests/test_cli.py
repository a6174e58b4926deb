"""The command line: a tiny reproduction end to end, and one-line errors for bad options."""

import json
import subprocess
import sys

import pytest

from jaxtransfer.cli import main


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "jaxtransfer.cli", *args], capture_output=True, text=True
    )


def test_reproduce_lqr_one_system(tmp_path):
    code = main(
        [
            "reproduce",
            "--tables",
            "lqr",
            "--systems",
            "temperature",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 0
    result = json.loads((tmp_path / "lqr.json").read_text())
    cells = result["systems"]["temperature"]
    assert set(cells) == {"pi_s_on_Pt", "pi_lqr_on_Pt", "pi_t_on_Pt"}
    assert len(cells["pi_t_on_Pt"]["returns"]) == 10
    assert result["preset"] == "paper" and result["seed"] == 0
    table = (tmp_path / "lqr.md").read_text()
    assert "-51123.05" in table and "pi_lqr_on_Pt" in table
    # The tables name the CPU and jax they were made with (the PPO cells depend on it).
    machine = result["machine"]
    assert machine["jax"] and machine["cpu_count"] >= 1
    assert f"with jax {machine['jax']}." in table


@pytest.mark.parametrize(
    "args, message",
    [
        (["reproduce", "--systems", "cartpol"], "unknown system 'cartpol'"),
        (["reproduce", "--tables", "lqrr"], "unknown table 'lqrr'"),
        (["reproduce", "--preset", "exact"], "invalid choice: 'exact'"),
        (["reproduce", "--preset", "noisy"], "invalid choice: 'noisy'"),
        (
            ["sweep", "--controller", "ppo", "--preset", "noisy"],
            "the ppo controller does not model the 'noisy' preset's noise",
        ),
        (["reproduce", "--seed", "x"], "invalid int value"),
        (["sweep-everything"], "invalid choice"),
        (["sweep", "--strategy", "selected"], "chooses among the candidates chosen"),
        (
            ["sweep", "--system", "pendulum", "--family", "actuators"],
            "the 'actuators' family needs a system whose inputs drive actuator states",
        ),
    ],
)
def test_bad_options_fail_with_one_line(args, message, refused):
    assert message in refused(args)


def test_the_module_refuses_bad_options_as_a_command():
    proc = run_cli("sweep", "--faults", "0")
    assert proc.returncode == 2
    assert "must be >= 1" in proc.stderr.strip().splitlines()[-1]


def test_sweep_numbers_outside_zero_one_parse():
    from jaxtransfer.cli import _parser

    args = _parser().parse_args(
        [
            "sweep",
            "--gate-margin",
            "0",
            "--forecast-width",
            "2.5",
            "--buffer-steps",
            "0",
        ]
    )
    assert (args.gate_margin, args.forecast_width, args.buffer_steps) == (0.0, 2.5, 0)


@pytest.mark.parametrize("command", ["sweep", "reproduce", "plot", "settings"])
def test_help_renders(command, capsys):
    """argparse %-formats help text, so a stray '%' in a docstring breaks --help."""
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0
    assert "usage: jaxtransfer" in capsys.readouterr().out

"""``results/sweeps/rerun_strategies.sh`` reruns the committed sweeps it names: each of
its ``jaxtransfer sweep`` commands, as its dry run prints them, has the settings of
the command that its ``--out`` folder's README says made that folder, and each buffer
study is the command of its folder's README."""

import dataclasses
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from jaxtransfer import cli
from jaxtransfer.experiments import scorecard
from jaxtransfer.sweep_command import sweep_configs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "results" / "sweeps" / "rerun_strategies.sh"
REGATED = {
    "results/sweeps/safe_adaptation_mpc_paper/rotation_scale_random": {
        "gate_margin": 0.0
    },
    "results/sweeps/mpc_gate_check/rotation_scale_random_paper_seed2": {
        "gate_margin": 0.0
    },
    "results/sweeps/safe_adaptation_ppo_per_fault/rotation_scale_random": {
        "gate_margin": 0.0
    },
    "results/sweeps/safe_adaptation_mpc_per_fault/rotation_scale_random": {
        "forecast_width": 1.8
    },
}
"""Evaluations that ran before a diagonal tuning sweep joined their gate's tuning
folder (steps 18, 21 and 22 of the script, docs/safety_per_fault.md): their committed
gate settings, where a rerun takes those tuned on both families."""


def dry_run() -> list[list[str]]:
    """Every command of the script's dry run, split as a shell would (it reads each
    gate from its committed ``tuning.json`` with this Python)."""
    printed = subprocess.run(
        ["bash", str(SCRIPT)],
        env=os.environ | {"DRY": "echo", "BIN": str(Path(sys.executable).parent)},
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    return [shlex.split(line) for line in printed.splitlines()]


COMMANDS = dry_run()
SWEEPS = [
    c[1:]
    for c in COMMANDS
    if len(c) > 1 and c[0].endswith("jaxtransfer") and c[1] == "sweep"
]
"""The ``sweep ...`` arguments of every sweep command of the dry run."""
STUDY = ["-m", "jaxtransfer.experiments.buffer_study"]
STUDIES = [c[3:] for c in COMMANDS if c[1:3] == STUDY]
"""The arguments of every buffer study of the dry run."""


def settings(argv: list[str]) -> tuple[str, list]:
    """``(--out, the SweepConfigs)`` of ``sweep ...`` arguments, as the CLI parses them."""
    args = cli._parser().parse_args(argv)
    return str(args.out), sweep_configs(args)


def test_the_dry_run_prints_every_gate():
    assert len(SWEEPS) > 50
    assert not [a for a in SWEEPS if any(t.startswith("<") for t in a)]


@pytest.mark.parametrize("argv", SWEEPS, ids=lambda argv: argv[argv.index("--out") + 1])
def test_each_sweep_command_is_its_folders_own(argv):
    out, configs = settings(argv)
    made = scorecard.sweep_command(ROOT / out / "README.md")
    assert made, f"{out}/README.md names no command"
    committed_out, committed = settings(made)
    assert committed_out == out
    for field, value in REGATED.get(out, {}).items():
        assert {getattr(c, field) for c in committed} == {value}
        tuned = getattr(configs[0], field)
        committed = [dataclasses.replace(c, **{field: tuned}) for c in committed]
    assert configs == committed


def test_the_buffer_studies_are_their_folders_own():
    assert len(STUDIES) == 3
    for argv in STUDIES:
        out = argv[argv.index("--out") + 1]
        readme = (ROOT / out / "README.md").read_text()
        made = re.search(r"Command: `python (-m [^`]*)`", readme)
        assert shlex.split(made.group(1)) == [*STUDY, *argv]

"""A system from outside the package (registered from Python, or a ``module:OBJ``
plugin) runs through reproduce and sweep; bad plugins are refused; faults.csv."""

import csv
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import jaxtransfer
from jaxtransfer import Fault, Settings, System, plugins, tasks
from jaxtransfer.cli import main
from jaxtransfer.systems.checks import check_system, unstabilisable_modes

PLUGINS_DOC = Path(__file__).resolve().parents[1] / "docs" / "plugins.md"

VARIANTS = """
import dataclasses

import numpy as np

from jaxtransfer import Fault
from jaxtransfer.tasks import PPOBudget

_system, _settings = MY_SYSTEM
_short = dataclasses.replace(_settings, episode_length=40)
TINY_PPO = (
    dataclasses.replace(_system, name="my_pendulum_ppo"),
    dataclasses.replace(_short, ppo=PPOBudget(1024, 1e-3, 128, 64, 1, 0.99)),
)
WITH_PAPER_FAULT = (
    dataclasses.replace(_system, name="my_pendulum_paper"),
    dataclasses.replace(
        _short,
        paper_fault=Fault(
            F_A=np.diag([1.0, 0.6]).astype(np.float32),
            F_B=np.diag([1.0, -0.5]).astype(np.float32),
        ),
    ),
)
INSTALLED = (dataclasses.replace(_system, name="my_pendulum_installed"), _short)
"""
"""Variants of the docs' example, appended to it: a tiny PPO budget, a paper fault."""

BAD_PLANTS = """
import jax.numpy as jnp

from jaxtransfer import Settings, System

SETTINGS = Settings(Q=1.0, episode_length=10, x0_low=(-1.0, -1.0), x0_high=(1.0, 1.0))


def pair(name, drift, field=lambda p, x: jnp.array([[0.0], [1.0]])):
    return System(name, 2, 1, drift, field, None, None), SETTINGS


F_SHAPE = pair("bad_f_shape", lambda p, x: jnp.zeros(3))
G_SHAPE = pair("bad_g_shape", lambda p, x: x, lambda p, x: jnp.ones(2))
NOT_FINITE = pair("bad_not_finite", lambda p, x: jnp.stack([x[1], x[0] / x[0]]))
NOT_EQUILIBRIUM = pair("bad_equilibrium", lambda p, x: jnp.stack([x[1], 1.0 - x[0]]))
UNSTABILISABLE = pair("bad_stabilisable", lambda p, x: jnp.stack([x[0], -x[1]]))
RAISES = pair("bad_raises", lambda p, x: x @ jnp.ones(3))
NOT_A_PAIR = 42
"""
"""One refused plugin per check."""


@pytest.fixture(scope="module")
def plant(tmp_path_factory):
    """``my_plant``: the module of docs/plugins.md plus :data:`VARIANTS`, importable."""
    folder = tmp_path_factory.mktemp("plugins")
    example = re.findall(r"```python\n(.*?)```", PLUGINS_DOC.read_text(), re.S)[0]
    (folder / "my_plant.py").write_text(example + VARIANTS)
    (folder / "bad_plants.py").write_text(BAD_PLANTS)
    with pytest.MonkeyPatch.context() as patch:
        patch.syspath_prepend(str(folder))
        yield folder


@struct.dataclass
class OscillatorParams:
    """A lightly damped oscillator: stiffness ``k``, damping ``c``."""

    k: float = 2.0
    c: float = 0.5


def drift(params, x):
    return jnp.stack([x[1], -params.k * x[0] - params.c * x[1]])


def input_field(params, x):
    del params
    return jnp.stack([jnp.zeros((), x.dtype), jnp.ones((), x.dtype)])[:, None]


OSCILLATOR = System(
    "test_oscillator", 2, 1, drift, input_field, None, OscillatorParams()
)
SETTINGS = Settings(
    Q=1.0,
    episode_length=60,
    x0_low=(-1.0, -0.5),
    x0_high=(1.0, 0.5),
    mpc_horizon=4,
    paper_fault=Fault(
        F_A=np.diag([1.0, 0.6]).astype(np.float32),
        F_B=np.diag([1.0, -0.5]).astype(np.float32),
    ),
)


@pytest.fixture(scope="module", autouse=True)
def registered():
    jaxtransfer.register(OSCILLATOR, SETTINGS, overwrite=True)


def test_registered_system_is_made_with_its_settings():
    env = jaxtransfer.make("test_oscillator", "clean")
    assert env.episode_length == 60 and env.Q.shape == (2, 2)
    assert env.R.shape == (1, 1) and env.settings.mpc_horizon == 4
    with pytest.raises(ValueError, match="registered already"):
        jaxtransfer.register(OSCILLATOR, SETTINGS)


def test_settings_that_do_not_fit_the_system_are_refused():
    with pytest.raises(ValueError, match="x0_low must have 2 entries"):
        jaxtransfer.register(
            OSCILLATOR,
            Settings(Q=1.0, episode_length=10, x0_low=(0.0,), x0_high=(1.0, 1.0)),
            overwrite=True,
        )
    with pytest.raises(ValueError, match=r"Q must be \(2, 2\)"):
        jaxtransfer.register(
            OSCILLATOR,
            Settings(Q=np.eye(3), episode_length=10, x0_low=(0, 0), x0_high=(1, 1)),
            overwrite=True,
        )
    # The refused settings left the registered ones in place.
    assert jaxtransfer.make("test_oscillator").episode_length == 60


def test_reproduce_on_a_plugin_says_the_paper_has_no_values(plant, tmp_path, capsys):
    args = ["--systems", "my_plant:WITH_PAPER_FAULT", "--out", str(tmp_path)]
    assert main(["reproduce", "--tables", "lqr,mpc", *args]) == 0
    for name in ("lqr", "mpc"):
        table = (tmp_path / f"{name}.md").read_text()
        assert "No paper values for my_pendulum_paper." in table
        result = json.loads((tmp_path / f"{name}.json").read_text())
        cells = result["systems"]["my_pendulum_paper"]
        assert len(cells["pi_t_on_Pt"]["returns"]) == 10
    assert "No paper values" in capsys.readouterr().out


def test_small_sweep_and_settings_command(tmp_path, capsys):
    args = [
        "--system",
        "test_oscillator",
        "--controller",
        "lqr,mpc",
        "--strategy",
        "none",
    ]
    args += ["--faults", "6", "--chunk-size", "3", "--out", str(tmp_path)]
    assert main(["sweep", *args]) == 0
    for controller in ("lqr", "mpc"):
        with np.load(tmp_path / "test_oscillator" / controller / "arrays.npz") as data:
            assert data["returns_transfer_known"].shape == (6, 10)
            assert np.all(np.isfinite(data["returns_oracle"]))
    assert main(["settings", "--system", "test_oscillator"]) == 0
    out = capsys.readouterr().out
    assert "episode_length = 60" in out and "mpc_horizon = 4" in out


def test_the_package_systems_pass_the_checks():
    for name in tasks.names():
        check_system(tasks.make(name).system)


def test_pbh_closed_forms():
    double_integrator = np.array([[0.0, 1.0], [0.0, 0.0]])
    assert unstabilisable_modes(double_integrator, np.array([[0.0], [1.0]])).size == 0
    # The force enters the position only: the rate (eigenvalue 0) is unreachable.
    stuck = unstabilisable_modes(double_integrator, np.array([[1.0], [0.0]]))
    assert stuck.size and np.allclose(stuck, 0.0)
    # An unreachable mode is fine if it is stable, and fatal if not.
    B = np.array([[0.0], [1.0]])
    assert unstabilisable_modes(np.diag([-1.0, 1.0]), B).size == 0
    np.testing.assert_allclose(unstabilisable_modes(np.diag([1.0, -1.0]), B), [1.0])


def _csv_rows(path: Path) -> list[dict]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def _check_faults_csv(folder: Path, faults: int, policies) -> list[str]:
    """faults.csv beside arrays.npz: a row per fault, the fault's entries, each
    policy's mean return and flag, the metrics; every column equal to its array.
    Returns the header."""
    with np.load(folder / "arrays.npz") as data:
        arrays = {k: data[k] for k in data.files}
    rows = _csv_rows(folder / "faults.csv")
    assert len(rows) == faults
    header = list(rows[0])
    n = arrays["F_A"].shape[-1]
    expected = ["fault"]
    expected += [
        f"{F}_{i}_{j}" for F in ("F_A", "F_B") for i in range(n) for j in range(n)
    ]
    expected += [f"mean_return_{p}" for p in policies]
    expected += [f"diverged_{p}" for p in policies]
    expected += ["oracle_valid", "fault_magnitude", "identified_residual"]
    assert set(expected) <= set(header)
    for name in header:
        if name == "fault":
            values = np.arange(faults)
        elif name.startswith(("F_A_", "F_B_")):
            i, j = (int(k) for k in name.split("_")[2:])
            values = arrays[name[:3]][:, i, j]
        elif name.startswith("mean_return_"):
            values = arrays[f"returns_{name[12:]}"].mean(-1)
        else:
            values = arrays[name]
        assert values.shape == (faults,), name
        column = [row[name] for row in rows]
        if values.dtype == bool:
            assert column == [str(v) for v in values], name
        else:
            parsed = np.asarray(column, np.float64).astype(values.dtype)
            np.testing.assert_array_equal(parsed, values, err_msg=name)
    return header


def test_plugin_sweeps_lqr_through_the_cli_and_writes_faults_csv(plant, tmp_path):
    args = ["--system", "my_plant:MY_SYSTEM", "--controller", "lqr", "--strategy"]
    args += ["none", "--faults", "5", "--chunk-size", "5", "--out", str(tmp_path)]
    assert main(["sweep", *args]) == 0
    folder = tmp_path / "my_pendulum" / "lqr"
    _check_faults_csv(folder, 5, ("source", "transfer_known", "oracle"))
    manifest = json.loads((tmp_path / ".jaxtransfer-sweep.json").read_text())
    assert "my_pendulum/lqr/faults.csv" in manifest["files"]
    assert main(["sweep", *args]) == 0  # the same command again: resumed, rewritten


def test_plugin_sweeps_mpc_through_the_cli(plant, tmp_path):
    args = ["--system", "my_plant:MY_SYSTEM", "--controller", "mpc", "--faults", "3"]
    args += ["--strategy", "none", "--chunk-size", "3"]
    assert main(["sweep", *args, "--out", str(tmp_path)]) == 0
    folder = tmp_path / "my_pendulum" / "mpc"
    _check_faults_csv(folder, 3, ("source", "transfer_identified", "oracle"))


def test_plugin_fine_tunes_ppo_through_the_cli(plant, tmp_path):
    args = ["--system", "my_plant:TINY_PPO", "--controller", "ppo", "--faults", "2"]
    args += ["--chunk-size", "2", "--source-seeds", "1", "--finetune-budget-scale"]
    assert main(["sweep", *args, "0.25", "--out", str(tmp_path)]) == 0
    folder = tmp_path / "my_pendulum_ppo" / "ppo"
    header = _check_faults_csv(folder, 2, ("source", "pi_t_plus", "pi_s_star"))
    assert "source_seed" in header  # per fault; the curves' steps (extras) are not
    assert not {"curve_steps", "train_curve_steps"} & set(header)


@pytest.mark.parametrize(
    "spec, message",
    [
        (
            "F_SHAPE",
            r"bad_f_shape: drift f\(0\) must have shape \(n,\) = \(2,\), got \(3,\)",
        ),
        (
            "G_SHAPE",
            r"input_field g\(0\) must have shape \(n, m\) = \(2, 1\), got \(2,\)",
        ),
        ("NOT_FINITE", r"bad_not_finite: drift f\(0\) is not finite"),
        ("NOT_EQUILIBRIUM", "assumes an equilibrium at the origin with zero input"),
        ("UNSTABILISABLE", r"not stabilisable: .* eigenvalue 1\+0j .*PBH"),
        ("RAISES", r"bad_raises: drift f\(0\) raised TypeError: "),
        ("NOT_A_PAIR", r"must be a \(System, Settings\) pair, got int"),
        ("MISSING", "module 'bad_plants' has no 'MISSING'"),
        ("no_such_plants:PAIR", "cannot import 'no_such_plants'"),
        (":PAIR", "must be written module:OBJ"),
    ],
)
def test_bad_plugins_are_refused_in_one_line(plant, tmp_path, capsys, spec, message):
    spec = spec if ":" in spec else f"bad_plants:{spec}"
    out = tmp_path / "out"
    args = ["--system", spec, "--controller", "lqr", "--faults", "2", "--out", str(out)]
    assert main(["sweep", *args]) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith(f"jaxtransfer sweep: error: system plugin {spec!r}")
    assert len(error.splitlines()) == 1 and re.search(message, error), error
    assert not out.exists()
    assert not [name for name in tasks.names() if name.startswith("bad_")]


def test_reproduce_refuses_a_bad_plugin(plant, tmp_path, capsys):
    args = ["--systems", "bad_plants:NOT_EQUILIBRIUM", "--out", str(tmp_path / "out")]
    assert main(["reproduce", "--tables", "lqr", *args]) == 2
    assert "is not zero" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_installed_entry_points_are_system_choices(
    plant, tmp_path, monkeypatch, capsys
):
    info = tmp_path / "my_plant_dist-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(
        "Metadata-Version: 2.1\nName: my-plant-dist\nVersion: 0.1\n"
    )
    (info / "entry_points.txt").write_text(
        f"[{plugins.ENTRY_POINTS}]\nmy_pendulum_installed = my_plant:INSTALLED\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "my_pendulum_installed" in plugins.choices()
    assert "my_pendulum_installed" not in tasks.names()  # loaded only when chosen
    assert main(["settings", "--system", "my_pendulum_installed"]) == 0
    assert "my_pendulum_installed: n = 2 states" in capsys.readouterr().out
    assert "my_pendulum_installed" in tasks.names()


def test_gymnax_and_brax_adapters_take_a_registered_plugin():
    """The adapters look their system up in the registry, so a plugin needs nothing
    more: their step is ``jaxtransfer.env.step`` on it."""
    from jaxtransfer.adapters import GymnaxEnv
    from jaxtransfer.env import EnvState, step

    sim = tasks.make("test_oscillator", "clean")
    fault = Fault(
        *(jnp.asarray(F) for F in (SETTINGS.paper_fault.F_A, SETTINGS.paper_fault.F_B))
    )
    u = jnp.array([0.5], jnp.float32)
    ours_step = jax.jit(step, static_argnums=0)
    gymnax = GymnaxEnv("test_oscillator", "clean")
    params = gymnax.default_params.replace(fault=fault)
    _, state = gymnax.reset(jax.random.key(0), params)
    obs, _, reward, _, _ = jax.jit(gymnax.step_env)(jax.random.key(1), state, u, params)
    ours, ours_reward, _ = ours_step(
        sim, sim.system.nominal_params, fault, EnvState(state.x, state.f_prev), u
    )
    np.testing.assert_array_equal(obs, ours.x)
    np.testing.assert_array_equal(reward, ours_reward)

    pytest.importorskip("brax")
    from jaxtransfer.adapters.brax import BraxEnv

    brax = BraxEnv("test_oscillator", "clean", fault)
    assert (brax.observation_size, brax.action_size) == (2, 1)
    first = jax.jit(brax.reset)(jax.random.PRNGKey(0))
    second = jax.jit(brax.step)(first, u)
    ours, ours_reward, _ = ours_step(
        sim, sim.system.nominal_params, fault, first.pipeline_state, u
    )
    np.testing.assert_array_equal(second.obs, ours.x)
    np.testing.assert_array_equal(second.reward, ours_reward)

"""The one home of per-system and per-preset settings, and ``make(name, preset)``.

A system's physics (:mod:`jaxtransfer.systems`) says nothing about what it is asked
to do. That is its :class:`Settings` (cost, episode, initial states, limits, the MPC
horizon, the PPO budget, the paper's fault), registered beside it with
:func:`register`. A :class:`Preset` says how every task is run (integrator, angle
wrap, initial-state stream, MPC execution, PPO's episode-end rule). :func:`make`
binds the three into an :class:`~jaxtransfer.env.Env`. Code reads these explicit
fields and never branches on a preset's name.

The presets:

- ``paper``: what the authors' code ran (lagged trapezoid integrator, the angle wrap
  ``sign(theta)(|theta| mod 2 pi)``, initial states from ``RandomState(seed)``,
  whole MPC plans executed open-loop with the transformed action unclipped, PPO
  episodes that end as terminal).
- ``clean``: the same tasks with a textbook integrator (RK4, zero-order hold), angles
  wrapped to ``[-pi, pi)``, initial states from ``jax.random``, receding-horizon MPC
  with every action clipped, and PPO time limits that bootstrap.
- ``noisy``: ``clean`` with process and sensor noise of 1 % of each state's
  :attr:`Settings.noise_scale` (half its initial range) per step and per measurement.

``jaxtransfer settings --system NAME`` prints a system's settings.
"""

import dataclasses

import numpy as np

from jaxtransfer import systems
from jaxtransfer.env import Env
from jaxtransfer.faults import Fault, rotation_fault
from jaxtransfer.systems.base import System
from jaxtransfer.systems.checks import check_system

INTEGRATORS = ("lagged_trapezoid", "rk4")
REWARDS = ("quadratic", "alive")
ANGLE_WRAPS = ("signed_mod_2pi", "pi")
INITIAL_STATE_SOURCES = ("randomstate", "jax")
MPC_MODES = ("plan", "first")


def _one_of(name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PPOBudget:
    """A system's PPO step budget and the hyperparameters tied to it.

    The fields are those of :class:`~jaxtransfer.rl.config.PPOConfig` with the same
    names (documented there); ``total_timesteps`` is the budget of one run, the
    source's and each fine-tune's. The defaults are SB3's, with 100k steps.
    """

    # Deliberately PPOConfig's names and types: sb3_config copies these fields over.
    total_timesteps: int = 100_000
    learning_rate: float = 3e-4
    n_steps: int = 2048
    batch_size: int = 64
    n_epochs: int = 10
    gamma: float = 0.99


@dataclasses.dataclass(frozen=True)
class Preset:
    """How every task is run. Frozen and hashable: a preset is a value."""

    name: str
    """A label, recorded in results; code never branches on it."""
    integrator: str
    """``"lagged_trapezoid"``: the authors' ``x' = x + dt/2 (f_prev + f)`` with
    ``f_prev = 0`` after reset; ``"rk4"``: classical Runge-Kutta, action held."""
    initial_state_source: str
    """``"randomstate"``: ``numpy.random.RandomState(seed)`` draws in the authors'
    order; ``"jax"``: ``jax.random.uniform`` from ``jax.random.key(seed)``."""
    angle_wrap: str
    """``"signed_mod_2pi"``: ``theta <- sign(theta)(|theta| mod 2 pi)`` after the
    reward (the authors' order); ``"pi"``: wrap to ``[-pi, pi)`` before the reward."""
    mpc_mode: str
    """``"plan"``: execute every planned action, then re-plan (the authors'
    ``learn_mpc``); ``"first"``: re-plan every step, apply the first action."""
    mpc_clip: bool
    """Clip MPC's applied action (the transformed ``S x + M u_mpc`` included) to the
    action limit; the authors' env never clipped it."""
    ppo_bootstrap_time_limit: bool
    """PPO: the fixed-length episode end is a truncation that bootstraps (``True``)
    or terminal (``False``, the authors' SB3 runs without a ``TimeLimit``)."""
    identify_from_eval_states: bool
    """The paper's tables identify ``P_s`` and ``P_t`` from episodes that start at
    the first evaluation states, as the authors' did (``True``); ``False`` holds them
    out. Sweeps always hold them out."""
    process_noise: float = 0.0
    """Std of the Gaussian noise added to each state after every step, as a fraction
    of the system's :attr:`Settings.noise_scale`."""
    sensor_noise: float = 0.0
    """Std of the Gaussian noise on every state a controller measures (and records
    for identification), as a fraction of :attr:`Settings.noise_scale`; rewards,
    terminations and the dynamics see the true state."""

    def __post_init__(self):
        _one_of("integrator", self.integrator, INTEGRATORS)
        _one_of(
            "initial_state_source", self.initial_state_source, INITIAL_STATE_SOURCES
        )
        _one_of("angle_wrap", self.angle_wrap, ANGLE_WRAPS)
        _one_of("mpc_mode", self.mpc_mode, MPC_MODES)
        for name in ("process_noise", "sensor_noise"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")

    @property
    def noisy(self) -> bool:
        """The preset adds process or sensor noise."""
        return self.process_noise > 0 or self.sensor_noise > 0


# The presets side by side, field for field (deliberately spelt out in full).
PRESETS: dict[str, Preset] = {
    "paper": Preset(
        name="paper",
        integrator="lagged_trapezoid",
        initial_state_source="randomstate",
        angle_wrap="signed_mod_2pi",
        mpc_mode="plan",
        mpc_clip=False,
        ppo_bootstrap_time_limit=False,
        identify_from_eval_states=True,
    ),
    "clean": Preset(
        name="clean",
        integrator="rk4",
        initial_state_source="jax",
        angle_wrap="pi",
        mpc_mode="first",
        mpc_clip=True,
        ppo_bootstrap_time_limit=True,
        identify_from_eval_states=False,
    ),
    "noisy": Preset(
        name="noisy",
        integrator="rk4",
        initial_state_source="jax",
        angle_wrap="pi",
        mpc_mode="first",
        mpc_clip=True,
        ppo_bootstrap_time_limit=True,
        identify_from_eval_states=False,
        process_noise=0.01,
        sensor_noise=0.01,
    ),
}


@dataclasses.dataclass(frozen=True, eq=False)
class Settings:
    """What a system is asked to do, besides its physics; shapes for ``n`` states and
    ``m`` inputs. :func:`register` checks them against the system."""

    Q: np.ndarray
    """``(n, n)`` state weight of the reward ``r = -x'^T Q x'`` and of the LQR and
    MPC costs (a scalar means ``Q I``)."""
    episode_length: int
    """Steps per episode (the most, where a termination applies)."""
    x0_low: tuple[float, ...]
    """``(n,)`` lower bounds of the uniform initial-state distribution."""
    x0_high: tuple[float, ...]
    """``(n,)`` upper bounds."""
    dt: float = 0.01
    """Sampling interval (s)."""
    R: np.ndarray | float = 1e-5
    """``(m, m)`` control weight of the LQR design only (not in the reward); a scalar
    means ``R I``."""
    action_limit: float = 1.0
    """Actions are clipped to ``[-action_limit, action_limit]``."""
    reward: str = "quadratic"
    """``"quadratic"``: ``-x'^T Q x'`` on the new state; ``"alive"``: ``+1`` per step,
    the failing one included (cart-pole)."""
    termination_bounds: tuple[tuple[int, float], ...] = ()
    """``((index, bound), ...)``: the episode ends once ``|x[index]| > bound``."""
    state_bound: float = 1e3
    """Every state component is clipped to ``[-state_bound, state_bound]`` before the
    reward, so an unstable closed loop gives a finite (very negative) return, and a
    rollout flags it as diverged."""
    eval_episodes: int = 10
    """Episodes per evaluation."""
    mpc_horizon: int = 5
    """Stages of an MPC plan."""
    ppo: PPOBudget = PPOBudget()
    """PPO's step budget and its hyperparameters."""
    paper_fault: Fault | None = None
    """The one fault the paper applied (``(n, n)`` float32 matrices), if any."""
    title: str | None = None
    """A display name for figures; the system's name by default."""
    noise_scale: tuple[float, ...] | None = None
    """``(n,)`` the scale of each state's noise under a noisy preset
    (:attr:`Preset.process_noise`, :attr:`Preset.sensor_noise`); ``None``: half the
    width of each state's initial range (a state that starts at a fixed value then
    gets none)."""

    def __post_init__(self):
        if not isinstance(self.episode_length, int) or self.episode_length < 1:
            raise ValueError(
                f"episode_length must be an integer >= 1, got {self.episode_length!r}"
            )
        for name in ("eval_episodes", "mpc_horizon"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("dt", "action_limit", "state_bound"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        _one_of("reward", self.reward, REWARDS)
        object.__setattr__(self, "x0_low", tuple(float(v) for v in self.x0_low))
        object.__setattr__(self, "x0_high", tuple(float(v) for v in self.x0_high))
        bounds = tuple((int(i), float(b)) for i, b in self.termination_bounds)
        object.__setattr__(self, "termination_bounds", bounds)


def _weight(name: str, value, size: int) -> np.ndarray:
    value = np.asarray(value, np.float32)
    if value.ndim == 0:
        value = value * np.eye(size, dtype=np.float32)
    if value.shape != (size, size):
        raise ValueError(f"{name} must be ({size}, {size}), got shape {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} contains NaN or inf")
    return value


def _checked(system: System, settings: Settings) -> Settings:
    """``settings`` with ``Q`` and ``R`` as float32 matrices, checked against ``system``."""
    n, m = system.state_dim, system.action_dim
    for name in ("x0_low", "x0_high"):
        if len(getattr(settings, name)) != n:
            raise ValueError(
                f"{system.name}: {name} must have {n} entries (one per state), got "
                f"{len(getattr(settings, name))}"
            )
    if any(lo > hi for lo, hi in zip(settings.x0_low, settings.x0_high, strict=True)):
        raise ValueError(f"{system.name}: x0_low must not exceed x0_high")
    for index, _ in settings.termination_bounds:
        if not 0 <= index < n:
            raise ValueError(
                f"{system.name}: termination index {index} is not a state index (n = {n})"
            )
    fault = settings.paper_fault
    if fault is not None and (
        np.shape(fault.F_A) != (n, n) or np.shape(fault.F_B) != (n, n)
    ):
        raise ValueError(
            f"{system.name}: paper_fault must have (n, n) = ({n}, {n}) F_A, F_B"
        )
    scale = settings.noise_scale
    if scale is None:
        scale = [(hi - lo) / 2 for lo, hi in zip(settings.x0_low, settings.x0_high)]
    scale = np.asarray(scale, np.float32)
    if scale.shape != (n,) or not (np.all(np.isfinite(scale)) and np.all(scale >= 0)):
        raise ValueError(
            f"{system.name}: noise_scale must be {n} finite numbers >= 0, got "
            f"{settings.noise_scale!r}"
        )
    return dataclasses.replace(
        settings,
        Q=_weight(f"{system.name}: Q", settings.Q, n),
        R=_weight(f"{system.name}: R", settings.R, m),
        noise_scale=scale,
    )


_REGISTRY: dict[str, tuple[System, Settings]] = {}
_ENVS: dict[tuple[str, Preset], Env] = {}


def register(system: System, settings: Settings, *, overwrite: bool = False) -> None:
    """Make ``system`` with ``settings`` available to :func:`make` and every command.

    Args:
        system: the physics (a :class:`~jaxtransfer.systems.System`).
        settings: its task :class:`Settings`.
        overwrite: replace a system already registered under ``system.name``.

    Raises:
        ValueError: for a name taken (without ``overwrite``), a system that fails
            :func:`~jaxtransfer.systems.checks.check_system` (shapes, finiteness, an
            equilibrium at the origin, a stabilisable linearisation) or settings that
            do not fit its dimensions.
    """
    if not isinstance(system, System):
        raise ValueError(f"system must be a System, got {type(system).__name__}")
    if not isinstance(settings, Settings):
        raise ValueError(f"settings must be Settings, got {type(settings).__name__}")
    if system.name in _REGISTRY and not overwrite:
        raise ValueError(
            f"a system named {system.name!r} is registered already; pass overwrite=True"
        )
    if not (getattr(system.drift, "__module__", None) or "").startswith("jaxtransfer."):
        # The package's own systems are checked by tests/test_plugin_system.py, not
        # here at import: JAX must not start before --devices or --distributed.
        check_system(system)
    _REGISTRY[system.name] = (system, _checked(system, settings))
    for key in [key for key in _ENVS if key[0] == system.name]:
        del _ENVS[key]


def names() -> tuple[str, ...]:
    """Every registered system's name: the paper's four first."""
    return tuple(_REGISTRY)


def settings(name: str) -> Settings:
    """The registered :class:`Settings` of system ``name``.

    Raises:
        ValueError: for an unknown name.
    """
    return _lookup(name)[1]


def _lookup(name: str) -> tuple[System, Settings]:
    if name not in _REGISTRY:
        raise ValueError(f"unknown system {name!r}; choose one of {names()}")
    return _REGISTRY[name]


def get_preset(name: str | Preset) -> Preset:
    """The :class:`Preset` named ``name`` (a ``Preset`` is returned as it is).

    Raises:
        ValueError: for an unknown name.
    """
    if isinstance(name, Preset):
        return name
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {tuple(PRESETS)}")
    return PRESETS[name]


def make(name: str, preset: str | Preset = "paper") -> Env:
    """The :class:`~jaxtransfer.env.Env` of system ``name`` under a preset.

    The same ``(name, preset)`` returns the same object, so jitted functions that take
    the env as a static argument compile once.

    Raises:
        ValueError: for an unknown system or preset name.
    """
    system, task = _lookup(name)
    chosen = get_preset(preset)
    if (name, chosen) not in _ENVS:
        _ENVS[name, chosen] = Env(system=system, settings=task, preset=chosen)
    return _ENVS[name, chosen]


def describe(name: str) -> str:
    """A system's dimensions and every :class:`Settings` field, one per line."""
    system, task = _lookup(name)
    lines = [
        f"{name}: n = {system.state_dim} states, m = {system.action_dim} inputs, "
        f"angle index {system.angle_index}, nominal params {system.nominal_params}"
    ]
    for field in dataclasses.fields(Settings):
        value = getattr(task, field.name)
        if isinstance(value, np.ndarray):
            value = np.array2string(value, separator=", ").replace("\n", "")
        elif isinstance(value, Fault):
            value = f"F_A = {np.asarray(value.F_A).tolist()}, F_B = {np.asarray(value.F_B).tolist()}"
        lines.append(f"  {field.name} = {value}")
    return "\n".join(lines)


# The paper's four systems. Episode lengths are the authors' (one natural period):
# temperature int((2/|a|)/dt) = 2000 with done = n > period; spring int(2 pi
# sqrt(m/k)/dt) = 140 + 1; pendulum int(2 pi sqrt(l/g)/dt) = 198 + 1; cart-pole 500
# with done = |theta| > 0.2095 or |p| > 2.4. PPO budgets are the authors' per-system
# learn_kwargs (ACC and CoDiT notebooks, all seed=0); MPC horizons are the values that
# reproduce Table I(b) (its text says 5 throughout; the cart-pole run used 10).
for _system, _settings in (
    (
        systems.temperature.SYSTEM,
        Settings(
            Q=np.eye(1, dtype=np.float32),
            episode_length=2001,
            x0_low=(-5.0,),
            x0_high=(5.0,),
            ppo=PPOBudget(200_000, 5e-3, 4000, 200, 10, 0.0),
            paper_fault=Fault(
                F_A=np.full((1, 1), 0.5, np.float32),
                F_B=np.full((1, 1), -0.5, np.float32),
            ),
            title="Temperature",
        ),
    ),
    (
        systems.spring_mass.SYSTEM,
        Settings(
            Q=np.eye(2, dtype=np.float32),
            episode_length=141,
            x0_low=(-1.0, -0.1),
            x0_high=(1.0, 0.1),
            ppo=PPOBudget(100_000, 2e-3, 2048, 64, 10, 0.0),
            paper_fault=rotation_fault(np.pi / 4, 0.8, np.pi, 0.5),
            title="Spring",
        ),
    ),
    (
        systems.pendulum.SYSTEM,
        Settings(
            Q=np.diag([10.0, 0.1]).astype(np.float32),  # the code's; the paper says I
            episode_length=199,
            x0_low=(-np.pi / 6, -0.05),
            x0_high=(np.pi / 6, 0.05),
            ppo=PPOBudget(200_000, 1e-3, 2048, 128, 10, 0.99),
            paper_fault=rotation_fault(np.pi / 4, 0.8, np.pi, 0.5),
            title="Pendulum",
        ),
    ),
    (
        systems.cartpole.SYSTEM,
        Settings(
            Q=np.diag([1.0, 0.1, 1e-5, 0.1]).astype(np.float32),
            episode_length=500,
            x0_low=(-0.05,) * 4,
            x0_high=(0.05,) * 4,
            reward="alive",
            termination_bounds=((0, 0.2095), (2, 2.4)),
            mpc_horizon=10,
            ppo=PPOBudget(400_000, 2e-3, 2048, 64, 10, 0.99),
            paper_fault=Fault(
                F_A=np.diag(np.random.RandomState(0).randn(4)).astype(np.float32),
                F_B=np.diag(np.random.RandomState(1).randn(4)).astype(np.float32),
            ),
            title="Cartpole",
        ),
    ),
):
    register(_system, _settings)


# The multi-input system (systems/spacecraft.py), no paper fault. Q, R, dt, the
# initial states and the episode are chosen so that its LQR leaves the box on 34 %
# (clean) and 30 % (paper) of the nominal evaluation steps (saturation_fraction in
# tests/test_spacecraft.py: pytest tests/test_spacecraft.py -k saturates).
register(
    systems.spacecraft.SYSTEM,
    Settings(
        Q=np.diag([100.0, 100.0, 1.0, 100.0, 100.0, 0.1, 0.0, 0.0, 0.0, 0.0]).astype(
            np.float32
        ),
        episode_length=200,
        x0_low=(-0.5, -0.5, -0.5, -0.05, -0.05, -0.1, 0.0, 0.0, 0.0, 0.0),
        x0_high=(0.5, 0.5, 0.5, 0.05, 0.05, 0.1, 0.0, 0.0, 0.0, 0.0),
        dt=0.1,
        R=1e-2,
        mpc_horizon=10,
        ppo=PPOBudget(200_000, 3e-4, 2048, 64, 10, 0.99),
        title="Spacecraft",
    ),
)

"""The settings of one sweep, documented field by field (the CLI is built from them)."""

import ast
import dataclasses
import functools
import hashlib
import inspect
import json
import math

from jaxtransfer import tasks
from jaxtransfer.experiments.base import controller as get_controller
from jaxtransfer.identify import GCV, RCOND

RESULTS_VERSION = 2
"""The format and meaning of a sweep's per-fault results. It is part of every
fingerprint, so chunks made by older code are refused rather than reused: bump it in
any change that alters what ``per_fault`` returns for the same settings (a new metric,
another buffer, a fixed bug), and not for a change that leaves results bit-identical.
A change to the safe-adaptation strategies alone bumps
:data:`~jaxtransfer.experiments.strategies.STRATEGIES_VERSION` instead."""

LATER_FIELDS = (
    "gate_full_rank",
    "buffer_dither",
    "fit_rcond",
    "gate_predictive",
    "states_per_fault",
)
"""Fields added after sweeps were committed: they enter the fingerprint only where set
to other than their default, whose results are those of the code before them."""
COMMON_FIELDS = (
    "system",
    "controller",
    "family",
    "faults",
    "seed",
    "preset",
    "buffer_episodes",
    "source_episodes",
    "held_out_buffer",
    "states_per_fault",
)
"""The fields every controller's results depend on; the rest belong to the
controllers that list them in ``Experiment.options`` (and ``chunk_size`` and
``devices`` change how, not what, is computed)."""


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """One sweep: a system, a controller and a fault family."""

    system: str
    """A registered system (``jaxtransfer.tasks.names()``)."""
    controller: str
    """A registered controller (``jaxtransfer.experiments.CONTROLLERS``)."""
    family: str = "diagonal"
    """A fault family of ``jaxtransfer.faults.FAMILIES``, or an ``.npz`` file with
    ``F_A``, ``F_B`` of shape ``(N, n, n)`` (rotation families need 2 states)."""
    faults: int = 1024
    """Number of faults (the first ones of an ``.npz`` family)."""
    seed: int = 0
    """Seeds the fault sampler, the evaluation and buffer initial states and RL."""
    preset: str = "clean"
    """The preset (``jaxtransfer.tasks.PRESETS``)."""
    chunk_size: int = 512
    """Faults per compiled call and per file on disk."""
    devices: int = 1
    """Local devices to shard each chunk's fault axis over."""
    buffer_episodes: int = 5
    """Episodes of ``pi_s`` on the target that identify it (the paper: 5)."""
    source_episodes: int = 1
    """Episodes of ``pi_s`` on the source that identify it (the paper: 1)."""
    buffer_steps: int = 0
    """``lqr``: identification and forecasts use only the first ``buffer_steps``
    transitions of the buffer episodes (0: every transition)."""
    held_out_buffer: bool = True
    """Identification episodes start from draws apart from the evaluation states;
    ``False`` reuses the first evaluation states, as the authors' tables did."""
    states_per_fault: bool = False
    """Each fault draws its own evaluation, buffer and forecast initial states (from
    its index), so that a rate over faults is also one over states: the forecast
    intervals' coverage is then a frequency. ``False``: every fault meets the same
    states (paired across faults, as the authors' tables had them). The own states
    are ``jax.random`` draws from the preset's initial-state distribution, also where
    its shared ones come from ``RandomState`` (the ``paper`` preset)."""
    source_budget_scale: float = 1.0
    """``ppo``: fraction of the system's PPO budget for training ``pi_s`` (1: the
    authors' full budget)."""
    finetune_budget_scale: float = 0.1
    """``ppo``: fraction of the system's PPO budget for each fine-tune."""
    source_seeds: int = 3
    """``ppo``: source policies trained (seeds); fault ``i`` adapts seed ``i`` mod
    ``source_seeds``."""
    finetune_identified: bool = False
    """``ppo``: also fine-tune ``pi_t^-`` and ``pi_t^+`` from the identified transform
    (Table II(b)); from the known one only otherwise."""
    strategy: str = "all"
    """The safe-adaptation strategies to evaluate, comma-separated from ``plain,
    executed, nonlinear, ce, refined, selected`` (``ppo``: all but ``ce``; ``mpc``: all
    but ``refined``), ``all`` (those the controller defines) or ``none``
    (``jaxtransfer.experiments.strategies``)."""
    forecast_episodes: int = 20
    """Fresh initial states each strategy's forecast rolls out from."""
    bootstrap: int = 2
    """Refits of the structured model on resampled buffer transitions, for the
    forecasts' intervals."""
    gate_margin: float = 1.5
    """The gate deploys a candidate only if its forecast gain over ``pi_s``, less
    ``gate_margin`` spreads, beats the tolerance (the default is tuned on seed 1:
    ``results/sweeps/gate_tuning/tuning.json``)."""
    forecast_width: float = 2.2
    """A forecast's interval is its mean -+ ``forecast_width`` sigma (tuned on seed 1 to
    cover 90 % of realised returns)."""
    gate_full_rank: bool = False
    """The gate also keeps ``pi_s`` wherever the structured fit's rank is below the
    system's structural rank (``jaxtransfer.identify.structural_rank``): there the
    buffer leaves some of the fault's directions undetermined, and the forecasts rest
    on their nominal values."""
    gate_predictive: bool = False
    """The gate's spread also counts the sampling of the evaluation episodes' initial
    states, as the forecast interval does: its lower bound is then on the gain that
    the mean over the evaluation episodes realises, not on the forecast's own mean."""
    fit_rcond: float | str = RCOND
    """The strategies' structured fit cuts singular values of its regressors below
    ``fit_rcond`` times the largest (default ``jaxtransfer.identify.RCOND``, 1e-6).
    Under sensor noise a larger cut (1e-3) keeps the directions that mostly the noise
    excites nominal (``benchmarks/structured_fit_noise.py``); without noise it costs
    accuracy. ``gcv`` chooses the cut per fit by generalised cross-validation
    (``jaxtransfer.identify.gcv_keep``)."""
    buffer_dither: float = 0.0
    """``lqr``, ``mpc``: the standard deviation of seeded Gaussian excitation about
    ``pi_s``'s executed (clipped) action in the buffer episodes, as a fraction of the
    action limit (0: none). It makes a closed-loop buffer informative in directions a
    feedback (or a saturated input) leaves unseen, at a cost the sweep records: the
    buffer episodes' returns with and without it."""
    refine_steps: int = 5
    """``lqr``, ``ppo``: gradient steps of the ``refined`` strategy."""
    mpc_planner: str = "exact"
    """``mpc``: ``"exact"`` Jacobians of the model (forward mode, ``jax.jvp``), or ``"authors"``:
    mpc.pytorch's finite differences with the model's stored derivative overwritten
    by every call, as the authors' planner ran (Table I(b))."""

    def __post_init__(self):
        env = tasks.make(self.system, self.preset)  # validates both names
        experiment = get_controller(self.controller)
        if env.noisy and not experiment.noise:
            noisy = [c for c, e in _controllers().items() if e.noise]
            raise ValueError(
                f"the {self.controller} controller does not model the "
                f"{self.preset!r} preset's noise; use a noise-free preset or the "
                f"{'/'.join(noisy)} controller"
            )
        for name in (
            "faults",
            "chunk_size",
            "devices",
            "buffer_episodes",
            "source_episodes",
            "source_seeds",
            "forecast_episodes",
            "bootstrap",
            "refine_steps",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.chunk_size % self.devices:
            raise ValueError(
                f"chunk_size ({self.chunk_size}) must be a multiple of devices "
                f"({self.devices})"
            )
        for name in ("source_budget_scale", "finetune_budget_scale"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1], got {getattr(self, name)}")
        from jaxtransfer.experiments.strategies import STRATEGIES

        asked = [s for s in self.strategy.split(",") if s]
        unknown = [s for s in asked if s not in (*STRATEGIES, "all", "none")]
        if unknown or not asked or (len(asked) > 1 and {"all", "none"} & set(asked)):
            raise ValueError(
                f"strategy must be 'all', 'none' or names from {STRATEGIES}, got "
                f"{self.strategy!r}"
            )
        undefined = [s for s in asked if s in STRATEGIES]
        undefined = [s for s in undefined if s not in experiment.strategies]
        if "strategy" in experiment.options and undefined:
            raise ValueError(
                f"strategy {undefined[0]!r} is not defined for the {self.controller} "
                f"controller; choose from {', '.join(experiment.strategies)}, 'all' or "
                "'none'"
            )
        if asked == ["selected"]:
            raise ValueError(
                "strategy 'selected' chooses among the candidates chosen with it: add "
                "some (e.g. 'plain,ce,selected') or use 'all'"
            )
        if not isinstance(self.buffer_steps, int) or self.buffer_steps < 0:
            raise ValueError(
                f"buffer_steps must be an integer >= 0, got {self.buffer_steps!r}"
            )
        for name in ("gate_margin", "forecast_width"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.fit_rcond != GCV and not (
            isinstance(self.fit_rcond, float | int)
            and not isinstance(self.fit_rcond, bool)
            and 0 < self.fit_rcond < 1
        ):
            raise ValueError(
                f"fit_rcond must be in (0, 1) or {GCV!r}, got {self.fit_rcond!r}"
            )
        if not 0 <= self.buffer_dither < math.inf:
            raise ValueError(
                f"buffer_dither must be a finite number >= 0, got {self.buffer_dither}"
            )
        if not isinstance(self.gate_predictive, bool):
            raise ValueError(
                f"gate_predictive must be True or False, got {self.gate_predictive!r}"
            )
        if not isinstance(self.states_per_fault, bool):
            raise ValueError(
                f"states_per_fault must be True or False, got {self.states_per_fault!r}"
            )
        if not isinstance(self.gate_full_rank, bool):
            raise ValueError(
                f"gate_full_rank must be True or False, got {self.gate_full_rank!r}"
            )
        if self.mpc_planner not in ("exact", "authors"):
            raise ValueError(
                f"mpc_planner must be 'exact' or 'authors', got {self.mpc_planner!r}"
            )
        episodes = max(self.buffer_episodes, self.source_episodes)
        if not self.held_out_buffer and episodes > env.eval_episodes:
            raise ValueError(
                f"buffer_episodes and source_episodes must be <= {env.eval_episodes} "
                "(the evaluation episodes they reuse without held_out_buffer)"
            )
        defaults = field_defaults()
        for name in sorted(set(controller_fields()) - set(experiment.options)):
            if getattr(self, name) != defaults[name]:
                users = [c for c, e in _controllers().items() if name in e.options]
                raise ValueError(
                    f"{name} applies to the {'/'.join(users)} controller, not to "
                    f"{self.controller}"
                )

    def fingerprint(self) -> str:
        """A hash of everything that determines the per-fault results: the common
        fields, the controller's own options (the strategies' settings only where it
        runs strategies; :data:`LATER_FIELDS` only where set), :data:`RESULTS_VERSION`
        and, for a sweep that runs strategies,
        :data:`~jaxtransfer.experiments.strategies.STRATEGIES_VERSION` (with several
        inputs also :data:`~jaxtransfer.experiments.strategies.ALLOCATION_VERSION`)."""
        from jaxtransfer.experiments import candidates, strategies

        options = get_controller(self.controller).options
        runs_strategies = "strategy" in options and bool(candidates.chosen(self))
        if not runs_strategies:  # the strategies' settings change nothing
            options = [o for o in options if o not in candidates.OPTIONS]
        defaults = field_defaults()
        fields = {name: getattr(self, name) for name in (*COMMON_FIELDS, *options)}
        fields = {
            name: value
            for name, value in fields.items()
            if name not in LATER_FIELDS or value != defaults[name]
        }
        fields["results_version"] = RESULTS_VERSION
        if runs_strategies:
            fields["strategies_version"] = strategies.STRATEGIES_VERSION
            if tasks.make(self.system, self.preset).system.action_dim > 1:
                fields["allocation_version"] = strategies.ALLOCATION_VERSION
        digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode())
        return digest.hexdigest()[:16]


def field_defaults() -> dict:
    """``{field: default}`` of :class:`SweepConfig`."""
    return {f.name: f.default for f in dataclasses.fields(SweepConfig)}


def _controllers():
    from jaxtransfer.experiments.base import CONTROLLERS

    return CONTROLLERS


def controller_fields() -> tuple[str, ...]:
    """The :class:`SweepConfig` fields that only some controllers read."""
    fixed = {*COMMON_FIELDS, "chunk_size", "devices"}
    return tuple(f.name for f in dataclasses.fields(SweepConfig) if f.name not in fixed)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass whose fields carry a docstring each."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[node.target.id] = inspect.cleandoc(following.value.value)
    return docs

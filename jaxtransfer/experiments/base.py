"""What a controller brings to the experiment layer, and the registry of controllers."""

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from jaxtransfer.env import Env
from jaxtransfer.faults import Fault

CLASSICAL_POLICIES = (
    "source",
    "transfer_known",
    "transfer_identified",
    "oracle",
    "certainty_equivalent",
)
"""What a model-based controller evaluates on each target: ``pi_s``, ``pi_t`` from the
known and from the estimated fault, the oracle designed on the true target and the
certainty-equivalent design on the identified target."""


class Experiment(NamedTuple):
    """A controller's sweep: ``context`` once, then ``per_fault`` vmapped over faults.

    Attributes:
        policies: the policies evaluated on each target; ``per_fault`` returns
            ``returns_<policy>: (E,)`` and ``diverged_<policy>`` for each.
        context: ``context(env, config, folder) -> dict`` of arrays shared by every
            fault (a source policy, its models, the evaluation states). ``folder`` is
            where the sweep writes (``None``: nothing to cache).
        per_fault: ``per_fault(env, config, context, fault, index) -> dict`` of
            per-fault arrays (``index``: the fault's int32 position in the sweep);
            pure, ``jit``-ed and ``vmap``-ed over a chunk of faults.
        options: the controller's own :class:`~jaxtransfer.experiments.SweepConfig`
            fields (beyond the common ones); they enter the fingerprint and key the
            compile cache, and other controllers refuse them.
        extras: ``extras(env, config) -> dict`` of arrays saved once beside the
            per-fault ones, or ``None``.
        summary: ``summary(arrays) -> dict`` of controller-specific entries for
            ``summary.json``, or ``None``.
        settings: ``settings(env, config) -> dict`` of the controller's resolved
            settings, recorded beside results, or ``None``.
        noise: every rollout of ``context`` and ``per_fault`` gets its noise keys
            (:func:`~jaxtransfer.rollout.noise_keys`), so the controller runs under
            presets with noise; others refuse them.
        strategies: the safe-adaptation strategies the controller defines, in
            :data:`~jaxtransfer.experiments.strategies.STRATEGIES`' order
            (:mod:`~jaxtransfer.experiments.candidates`); ``--strategy all`` means
            these. A controller with some lists the strategies' options among its own.
    """

    policies: tuple[str, ...]
    context: Callable[[Env, Any, Path | None], dict]
    per_fault: Callable[[Env, Any, dict, Fault, Any], dict]
    options: tuple[str, ...] = ()
    extras: Callable[[Env, Any], dict] | None = None
    summary: Callable[[dict], dict] | None = None
    settings: Callable[[Env, Any], dict] | None = None
    noise: bool = False
    strategies: tuple[str, ...] = ()


CONTROLLERS: dict[str, Experiment] = {}
"""Registered controllers by name; :func:`register_controller` adds one."""


def register_controller(name: str, experiment: Experiment) -> None:
    """Make ``experiment`` available as ``jaxtransfer sweep --controller name``.

    Raises:
        ValueError: for a name taken or a value that is not an :class:`Experiment`.
    """
    if not isinstance(experiment, Experiment):
        raise ValueError(f"experiment must be an Experiment, got {type(experiment)}")
    if name in CONTROLLERS:
        raise ValueError(f"a controller named {name!r} is registered already")
    CONTROLLERS[name] = experiment


def controller(name: str) -> Experiment:
    """The registered :class:`Experiment` ``name``.

    Raises:
        ValueError: for an unknown name.
    """
    if name not in CONTROLLERS:
        raise ValueError(
            f"unknown controller {name!r}; choose from {tuple(CONTROLLERS)}"
        )
    return CONTROLLERS[name]

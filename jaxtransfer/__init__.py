"""jaxtransfer: model-based policy adaptation after parametric faults, in JAX."""

# First, before any program is lowered: no batched LAPACK call can deadlock XLA:CPU.
from jaxtransfer import _lapack_inline  # noqa: F401  (isort: skip)
from jaxtransfer import control, faults, identify, systems, tasks, transform
from jaxtransfer.control import dlqr, linear_feedback, lqr
from jaxtransfer.env import Env, initial_states
from jaxtransfer.faults import Fault, no_fault
from jaxtransfer.identify import estimate_fault, fit_linear
from jaxtransfer.rollout import StatefulPolicy, evaluate, rollout
from jaxtransfer.systems import System, linearize
from jaxtransfer.tasks import Preset, Settings, make, register
from jaxtransfer.transform import (
    Transform,
    make_transformed_policy,
    transform_from_fault,
    transform_matrices,
)

__version__ = "0.1.0"

__all__ = [
    "Env",
    "Fault",
    "Preset",
    "Settings",
    "StatefulPolicy",
    "System",
    "Transform",
    "control",
    "dlqr",
    "estimate_fault",
    "evaluate",
    "faults",
    "fit_linear",
    "identify",
    "initial_states",
    "linear_feedback",
    "linearize",
    "lqr",
    "make",
    "make_transformed_policy",
    "no_fault",
    "register",
    "rollout",
    "systems",
    "tasks",
    "transform",
    "transform_from_fault",
    "transform_matrices",
]

"""jaxtransfer: model-based policy adaptation after parametric faults, in JAX."""

from jaxtransfer import control, identify, systems, transform
from jaxtransfer.control import dlqr, linear_feedback, lqr
from jaxtransfer.env import Env, initial_states
from jaxtransfer.identify import estimate_fault, fit_linear
from jaxtransfer.rollout import evaluate, rollout
from jaxtransfer.systems import Fault, linearize, make, no_fault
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
    "Transform",
    "control",
    "dlqr",
    "estimate_fault",
    "evaluate",
    "fit_linear",
    "identify",
    "initial_states",
    "linear_feedback",
    "linearize",
    "lqr",
    "make",
    "make_transformed_policy",
    "no_fault",
    "rollout",
    "systems",
    "transform",
    "transform_from_fault",
    "transform_matrices",
]

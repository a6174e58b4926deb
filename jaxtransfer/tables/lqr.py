"""Table I(a): LQR designed on the source, on the target, and transformed.

Rows, per system, all evaluated on the faulted target ``P_t`` with actions clipped to
``[-1, 1]``: ``pi_s_on_Pt`` (gain ``K_s`` of the source linearisation), ``pi_lqr_on_Pt``
(gain of ``(F_A A_s, F_B B_s)``) and ``pi_t_on_Pt`` (``u = S x + M (-K_s x)`` with the
known fault). Gains are continuous-time (CARE) gains applied at ``dt``, as the authors'
``control.lqr`` did.
"""

from jaxtransfer.control import linear_feedback, lqr
from jaxtransfer.env import initial_states
from jaxtransfer.rollout import evaluate
from jaxtransfer.systems import NAMES, linearize, make
from jaxtransfer.tables.common import cell
from jaxtransfer.transform import make_transformed_policy, transform_from_fault

transformed_feedback = make_transformed_policy(linear_feedback)


def lqr_rows(system: str, preset: str = "paper", seed: int = 0) -> dict:
    """The three Table I(a) cells of one system: ``{row: cell}``."""
    env = make(system, preset)
    fault = env.system.paper_fault
    A_s, B_s = linearize(env.system)
    A_t, B_t = linearize(env.system, fault=fault)
    K_s, _, _ = lqr(A_s, B_s, env.Q, env.R)
    K_t, _, _ = lqr(A_t, B_t, env.Q, env.R)
    transform = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    x0s = initial_states(env, env.eval_episodes, seed)
    return {
        "pi_s_on_Pt": cell(evaluate(env, linear_feedback, K_s, fault, x0s)),
        "pi_lqr_on_Pt": cell(evaluate(env, linear_feedback, K_t, fault, x0s)),
        "pi_t_on_Pt": cell(
            evaluate(env, transformed_feedback, (K_s, transform), fault, x0s)
        ),
    }


def lqr_table(preset: str = "paper", seed: int = 0, systems=NAMES) -> dict:
    """Table I(a) for ``systems``: ``{"systems": {system: {row: cell}}, ...}``."""
    return {
        "table": "lqr",
        "preset": preset,
        "seed": seed,
        "systems": {system: lqr_rows(system, preset, seed) for system in systems},
    }

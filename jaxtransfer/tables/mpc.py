"""Table I(b): MPC planning on the source model, on the target model, and transformed.

Rows, per system, all executed on the faulted target ``P_t`` from the same initial
states: ``pi_s_on_Pt`` (plan on the source model, the identity fault),
``pi_mpc_on_Pt`` (plan on the target model) and ``pi_t_on_Pt`` (plan on the source
model, apply ``u = S x + M u_mpc`` with the transform of the known fault and the
analytic linearisation about the origin). The planner and its execution are
:func:`~jaxtransfer.control.mpc.mpc_config` of the preset: ``paper`` executes whole
plans of 5 actions (10 for cartpole) with the transformed action unclipped, as the
authors did; ``clean`` re-plans every step and clips every action.
"""

import dataclasses

from jaxtransfer.control.mpc import mpc_config, mpc_returns
from jaxtransfer.env import initial_states
from jaxtransfer.systems import NAMES, linearize, make, no_fault
from jaxtransfer.tables.common import cell
from jaxtransfer.transform import transform_from_fault


def mpc_rows(system: str, preset: str = "paper", seed: int = 0) -> dict:
    """The three Table I(b) cells of one system: ``{row: cell}``."""
    env = make(system, preset)
    config = mpc_config(env)
    fault = env.system.paper_fault
    source = no_fault(env.system.state_dim)
    A_s, B_s = linearize(env.system)
    transform = transform_from_fault(A_s, B_s, fault.F_A, fault.F_B)
    x0s = initial_states(env, env.eval_episodes, seed)

    def returns(model_fault, transform=None):
        return cell(mpc_returns(env, model_fault, fault, x0s, transform, config=config))

    return {
        "pi_s_on_Pt": returns(source),
        "pi_mpc_on_Pt": returns(fault),
        "pi_t_on_Pt": returns(source, transform),
    }


def mpc_table(preset: str = "paper", seed: int = 0, systems=NAMES) -> dict:
    """Table I(b) for ``systems``: ``{"systems": {system: {row: cell}}, ...}``.

    ``"settings"`` records each system's :class:`~jaxtransfer.control.mpc.MPCConfig`.
    """
    return {
        "table": "mpc",
        "preset": preset,
        "seed": seed,
        "settings": {
            system: dataclasses.asdict(mpc_config(make(system, preset)))
            for system in systems
        },
        "systems": {system: mpc_rows(system, preset, seed) for system in systems},
    }

"""Model-based controllers: LQR (continuous and discrete) and box-constrained MPC."""

from jaxtransfer.control.lqr import dlqr, linear_feedback, lqr
from jaxtransfer.control.mpc import MPCConfig, mpc_config, mpc_episode, mpc_returns

__all__ = [
    "MPCConfig",
    "dlqr",
    "linear_feedback",
    "lqr",
    "mpc_config",
    "mpc_episode",
    "mpc_returns",
]

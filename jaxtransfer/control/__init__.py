"""Model-based controllers: LQR (continuous and discrete)."""

from jaxtransfer.control.lqr import dlqr, linear_feedback, lqr

__all__ = ["dlqr", "linear_feedback", "lqr"]

"""The experiment layer: one code path for the sweeps and the paper's tables.

- :mod:`~jaxtransfer.experiments.adaptation`: the identify-and-transform block, once;
- one module per controller (:mod:`~jaxtransfer.experiments.lqr`, ``mpc``, ``ppo``),
  each a ``context`` plus a ``per_fault`` (an :class:`~jaxtransfer.experiments.base.
  Experiment`), registered below;
- :mod:`~jaxtransfer.experiments.strategies`: the safe-adaptation strategies;
  :mod:`~jaxtransfer.experiments.gate`: their forecast and the gate of ``selected``;
  :mod:`~jaxtransfer.experiments.candidates`: which of them a
  sweep runs and their candidates from what a controller has (LQR, MPC and PPO);
- :mod:`~jaxtransfer.experiments.runner`: the resumable sweep (chunks, fingerprint,
  progress, devices, hosts); :mod:`~jaxtransfer.experiments.summary`: its summary;
- :mod:`~jaxtransfer.experiments.paper`: a controller's ``per_fault`` on the paper's
  fault, over seeds: what the tables print.
"""

from jaxtransfer.experiments import lqr, mpc, ppo
from jaxtransfer.experiments.base import (
    CONTROLLERS,
    Experiment,
    controller,
    register_controller,
)
from jaxtransfer.experiments.config import SweepConfig
from jaxtransfer.experiments.runner import ChunkError, chunk_evaluator, run_sweep

for _name, _module in (("lqr", lqr), ("mpc", mpc), ("ppo", ppo)):
    register_controller(_name, _module.EXPERIMENT)

__all__ = [
    "CONTROLLERS",
    "ChunkError",
    "Experiment",
    "SweepConfig",
    "chunk_evaluator",
    "controller",
    "register_controller",
    "run_sweep",
]

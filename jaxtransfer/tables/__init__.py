"""Reproductions of the paper's tables; each writes ``results/<preset>/<table>.{json,md}``.

``CLASSICAL`` tables (one evaluation per cell, ``(preset, seed, systems) -> result``)
are written by :func:`~jaxtransfer.tables.common.write_table`; the ``rl`` tables (II(a)
and II(b), trained over several seeds) by :func:`~jaxtransfer.tables.rl.write_rl_tables`.
"""

from jaxtransfer.tables import paper_values
from jaxtransfer.tables.lqr import lqr_table
from jaxtransfer.tables.mpc import mpc_table

CLASSICAL = {
    "lqr": (lqr_table, paper_values.LQR, "Table I(a): LQR"),
    "mpc": (mpc_table, paper_values.MPC, "Table I(b): MPC"),
}
"""``name -> (table function, paper values, title)``; the function takes
``(preset, seed, systems)`` and returns ``{"systems": {system: {row: cell}}, ...}``."""

TABLES = (*CLASSICAL, "rl")
"""Every table ``jaxtransfer reproduce --tables`` accepts."""

__all__ = ["CLASSICAL", "TABLES", "lqr_table", "mpc_table", "paper_values"]

"""Reproductions of the paper's tables; each writes ``results/<preset>/<table>.{json,md}``."""

from jaxtransfer.tables import paper_values
from jaxtransfer.tables.lqr import lqr_table

TABLES = {
    "lqr": (lqr_table, paper_values.LQR, "Table I(a): LQR"),
}
"""``name -> (table function, paper values, title)``; the function takes
``(preset, seed, systems)`` and returns ``{"systems": {system: {row: cell}}, ...}``."""

__all__ = ["TABLES", "lqr_table", "paper_values"]

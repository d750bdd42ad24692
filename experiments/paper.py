"""The paper's Table 6 (200 validation maps, 2 rovers): mean (std), success as a share.

Declared once because every table, curve and target check of the evaluation and the report
compares with the same published figures; each figure sits on its metric's row of
`worldsim.metrics.METRICS`, and this is their view by column.
"""
from __future__ import annotations

from worldsim.metrics import METRICS, PAPER_ASTAR, PAPER_RL

__all__ = ["PAPER_ASTAR", "PAPER_RL", "TABLE6"]

TABLE6: dict[str, dict[str, float | tuple[float, float] | None]] = {
    column: {m.name: m.paper[column] for m in METRICS if m.paper} for column in (PAPER_RL, PAPER_ASTAR)}

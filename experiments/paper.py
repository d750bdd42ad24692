"""The paper's Table 6 (200 validation maps, 2 rovers): mean (std), success as a share.

Declared once because every table, curve and target check of the evaluation and the report
compares with the same published figures.
"""
from __future__ import annotations

PAPER_RL, PAPER_ASTAR = "RL (paper)", "MA-A* (paper)"
TABLE6: dict[str, dict[str, float | tuple[float, float] | None]] = {
    PAPER_RL: {"success": 0.915, "path_length": (50.68, 15.46), "small_crossings": (4.96, 2.71),
               "near_large": (19.47, 10.54), "calculating_ms": (14.08, 4.36), "responding_ms": (0.25, 0.006)},
    PAPER_ASTAR: {"success": None, "path_length": (55.26, 14.05), "small_crossings": (8.64, 3.59),
                  "near_large": (24.44, 16.47), "calculating_ms": (6640.72, 812.75),
                  "responding_ms": (3435.64, 657.75)},
}

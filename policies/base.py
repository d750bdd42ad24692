"""The one policy interface: the evaluator, the coordinator and the experiments use only this.

A policy sees the centralized observation (paper Eq. 12 + turn, layout in
worldsim.observation.centralized_layout) and returns the action of the rover whose
turn it is. Planners that are allowed the full map (`needs_full_map = True`) get it
in `reset`; learned policies get `None` and must not look at it.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from worldsim.config import WorldConfig
from worldsim.maps import Map


MEMORY_BUDGET = 1 << 30  # bytes a planner may hold; over it: PlannerBudgetError, never the machine's memory


class PlannerBudgetError(ValueError):
    """A planner would need more memory than its budget for this world; the message names both and the fix."""


@runtime_checkable
class Policy(Protocol):
    name: str
    needs_full_map: bool

    def reset(self, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
        """Start an episode (seed: for any randomness the policy carries, e.g. a loop-breaker)."""

    def act(self, obs: np.ndarray) -> int:
        """The action (0..6) of the rover whose turn it is in `obs`."""


# Optional, for policies that rank actions by numbers (the live view shows them, SPEC-free):
#   last_values: np.ndarray | None   one number per action behind the last `act`, None before the first
#   values_meaning: str              what they are: "q" (expected return) or "logit" (radio.wire.VALUE_MEANINGS)
# Read with `action_values(policy)`; planners have none.


def action_values(policy: object) -> tuple[str, np.ndarray] | None:
    """(meaning, one value per action) behind the policy's last action, where it has them."""
    values = getattr(policy, "last_values", None)
    if values is None:
        return None
    return getattr(policy, "values_meaning", "q"), values

"""The one policy interface: the evaluator, the coordinator and the experiments use only this.

A policy sees the centralized observation (paper Eq. 12 + turn, layout in
worldsim.observation.centralized_layout) and returns the action of the rover whose
turn it is. Planners that are allowed the full map (`needs_full_map = True`) get it
in `reset`; learned policies get `None` and must not look at it.
"""
from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

import numpy as np

from worldsim.config import WorldConfig
from worldsim.engine import N_ACTIONS, World
from worldsim.maps import Map


MEMORY_BUDGET = 1 << 30  # bytes a planner may hold; over it: PlannerBudgetError, never the machine's memory
# seconds one decision may take by default (`eval`, `launch`'s coordinator and on-board rovers), by the world's size:
# far above the slowest shipped decision there, measured on a 2-core VM at load 6 (its worst, a JIT or GC pause
# included): up to 64x64 cells (paper, paper3, large16) rainbow-fleet's first large16 round, 0.78 s; beyond,
# a belief-pibt round plan on large64, 1.6 s (docs/results/large/eval_belief-pibt_large64.json). A reset is not
# timed (A* plans a large64 map there, 13 s). So a policy that sleeps 2 s a decision stops at its first on paper.
POLICY_TIMEOUTS_S = ((64 * 64, 1.5), (None, 10.0))  # (most cells, seconds), the smallest world first


def default_policy_timeout(cfg: WorldConfig) -> float:
    """The default limit of one decision in `cfg`'s world (POLICY_TIMEOUTS_S)."""
    cells = cfg.height * cfg.width
    return next(s for most, s in POLICY_TIMEOUTS_S if most is None or cells <= most)


def timeout_text() -> str:
    """POLICY_TIMEOUTS_S for --help: '1.5s up to 4096 cells, 10s beyond'."""
    (most, small), (_, large) = POLICY_TIMEOUTS_S
    return f"{small:g}s on worlds of up to {most} cells (paper, paper3, large16), {large:g}s beyond (large64)"


class PolicyError(RuntimeError):
    """A policy failed at a decision: it raised, answered outside 0..6, was too slow, or its server
    went away. The fleet stops safely and says so in one line."""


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


def checked_reset(policy: Policy, cfg: WorldConfig, world_map: Map | None, seed: int) -> None:
    """`policy.reset`, with whatever it raises as a PolicyError naming the policy."""
    try:
        policy.reset(cfg, world_map, seed)
    except PolicyError:
        raise
    except Exception as e:  # a user's policy may raise anything
        raise PolicyError(f"{policy.name} raised {type(e).__name__} in reset: {e}") from None


def warm_up(policy: Policy, cfg: WorldConfig, seed: int) -> None:
    """One throwaway decision before the run, so that JIT compilation and cache loading
    (0.5 s for the shipped Rainbow's numba kernels) are not counted as response time, nor held to
    the policy timeout; each episode resets the policy anyway. The coordinator, every on-board rover
    and `eval` do it; a failure is a PolicyError, as at any decision."""
    world = World.from_seed(cfg, seed)
    checked_reset(policy, cfg, world.map if policy.needs_full_map else None, seed)
    checked_act(policy, world.observe())


def on_board_refusal(policy: Policy, spec: str) -> str:
    """Why `policy` cannot run on board a rover (decentralized mode), '' if it can: on board, a
    policy sees one rover's knowledge, so one that reads the full map or plans jointly is refused."""
    if getattr(policy, "needs_full_map", False):
        return (f"--policy {spec} needs the full map (a joint planner) and cannot run on board a rover under "
                "--mode decentralized: use one whose input is a rover's knowledge, e.g. rainbow-e2e, belief-greedy, "
                "window-planner")
    return ""


def checked_act(policy: Policy, obs: np.ndarray, timeout_s: float | None = None) -> int:
    """The policy's action, or PolicyError naming what went wrong: it raised, returned something
    that is not an action 0..6, or answered later than `timeout_s` (checked when it returns)."""
    t0 = time.perf_counter()
    try:
        action = policy.act(obs)
    except PolicyError:
        raise
    except Exception as e:  # a user's policy may raise anything: the run stops on one line, not a traceback
        raise PolicyError(f"{policy.name} raised {type(e).__name__}: {e}") from None
    took = time.perf_counter() - t0
    if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)) or not 0 <= action < N_ACTIONS:
        raise PolicyError(f"{policy.name} returned {action!r:.40}, not an action 0..{N_ACTIONS - 1}")
    if timeout_s is not None and took > timeout_s:
        raise PolicyError(f"{policy.name} took {took * 1e3:.0f} ms, over the policy timeout of {timeout_s * 1e3:.0f} ms")
    return int(action)


# Optional, for policies whose memory needs no action of theirs:
#   observe(obs) -> None   fold in an observation whose action nobody will use, as `act` would, without choosing
# On board (decentralized mode) a rover feeds its policy every decision, its own turns through `act` and the
# others' through `observe` where the policy has it: the others' actions are theirs to choose.


# Optional, for policies that plan jointly once a round (rainbow-fleet's shield), so that on board the round is
# planned by one rover, not by every rover (rover_agent.onboard; the plan travels as the wire's `plan`):
#   starts_round(obs) -> bool   whether deciding on `obs` makes a new round plan
#   round_plan() -> dict | None the plan the last `act` made ({"cells", "from", "q"}: lists), None if it made none
#   take_plan(plan) -> None     another instance's `round_plan`, used by the next `observe` that starts a round
#                               instead of making the plan (only the memory is advanced); ValueError if it is unfit


def checked_observe(policy: Policy, obs: np.ndarray, timeout_s: float | None = None) -> None:
    """`policy.observe(obs)` where the policy has it, else its `act` (the action dropped); a failure
    as a PolicyError, as `checked_act` reports it."""
    observe = getattr(policy, "observe", None)
    if observe is None:
        checked_act(policy, obs, timeout_s)
        return
    t0 = time.perf_counter()
    try:
        observe(obs)
    except PolicyError:
        raise
    except Exception as e:
        raise PolicyError(f"{policy.name} raised {type(e).__name__} in observe: {e}") from None
    took = time.perf_counter() - t0
    if timeout_s is not None and took > timeout_s:
        raise PolicyError(f"{policy.name} took {took * 1e3:.0f} ms to observe, over the policy timeout of "
                          f"{timeout_s * 1e3:.0f} ms")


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

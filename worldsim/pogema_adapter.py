"""POGEMA instances as our worlds, and back (the optional `pogema` extra, in its own venv: docs/pogema.md).

An instance is the static part POGEMA and we share: a grid of obstacles, each agent's start and
its one target. `PogemaInstance` holds it as plain arrays, so the mapping to and from our `Map`
needs no pogema at all; only `from_env` and `grid_config` import it, lazily, because pogema 1.4
pins gymnasium 0.28 and this package needs gymnasium >= 1.0 (nothing here imports the gym envs).

    POGEMA                        ours (task="reach")
    obstacle (1)          <->     LARGE
    free (0)              <->     FREE            (SMALL has no POGEMA counterpart: refused)
    agents_xy[i]          <->     starts[i]       (POGEMA's (x, y) is our (row, col))
    targets_xy[i]         <->     mines[i]        (the targets of the reach task)
    -                             blender: the first free cell in row-major order that is no start or
                                  target (inert in reach mode, but every Map has one)

POGEMA's actions index GridConfig.MOVES = [[0,0], [-1,0], [1,0], [0,-1], [0,1]]: wait, up, down,
left, right; `POGEMA_ACTION` maps ours to them.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import WorldConfig
from .engine import Action, step_action
from .maps import FREE, LARGE, SMALL, Map, MapError, from_arrays

POGEMA_MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))  # GridConfig.MOVES of pogema 1.4 (tests check it)
POGEMA_ACTION = {Action.WAIT: 0, Action.UP: 1, Action.DOWN: 2, Action.LEFT: 3, Action.RIGHT: 4}
POGEMA_MISSING = ("pogema is not installed here: it pins gymnasium 0.28, so it lives in its own venv: "
                  "python3 -m venv .venv-pogema && .venv-pogema/bin/pip install pogema==1.4.0 numba msgpack tqdm "
                  "pyyaml && .venv-pogema/bin/pip install --no-deps -e .")


@dataclass(frozen=True, eq=False)
class PogemaInstance:
    """One MAPF instance as POGEMA states it: obstacles (H, W) bool, starts and targets (N, 2) (row, col)."""

    obstacles: np.ndarray
    starts: np.ndarray
    targets: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", np.asarray(self.obstacles, dtype=bool))
        object.__setattr__(self, "starts", np.asarray(self.starts, dtype=np.int64).reshape(-1, 2))
        object.__setattr__(self, "targets", np.asarray(self.targets, dtype=np.int64).reshape(-1, 2))

    @property
    def n_agents(self) -> int:
        return len(self.starts)

    def same_as(self, other: "PogemaInstance") -> bool:
        """Equal obstacles, starts and targets (the name aside)."""
        return (np.array_equal(self.obstacles, other.obstacles) and np.array_equal(self.starts, other.starts)
                and np.array_equal(self.targets, other.targets))


def zone_radius_for(n_agents: int) -> int:
    """The smallest zone radius whose zone holds every rover (WorldConfig demands it even where the zone is inert)."""
    r = 0
    while (2 * r + 1) ** 2 < n_agents:
        r += 1
    return r


def to_map(inst: PogemaInstance) -> Map:
    """Our reach-task Map of a POGEMA instance (validated: distinct cells, each target reachable)."""
    grid = np.where(inst.obstacles, LARGE, FREE).astype(np.int8)
    taken = np.zeros(grid.shape, dtype=bool)
    taken[tuple(inst.starts.T)] = True
    taken[tuple(inst.targets.T)] = True
    spare = np.flatnonzero((grid == FREE) & ~taken)
    if not spare.size:
        raise MapError(f"instance {inst.name!r} has no free cell for the (inert) blender")
    blender = np.divmod(int(spare[0]), grid.shape[1])
    return from_arrays(grid, inst.starts, inst.targets, blender, zone_radius_for(inst.n_agents), inst.name,
                       task="reach")


def world_config(world_map: Map, max_rounds: int) -> WorldConfig:
    """The reach-task WorldConfig of an adapted map: max_rounds joint rounds = max_rounds * N decisions."""
    h, w = world_map.shape
    n = world_map.n_rovers
    return WorldConfig(height=h, width=w, n_rovers=n, n_small=0, n_large=int(np.sum(world_map.grid == LARGE)),
                       task="reach", zone_radius=world_map.zone_radius, zone_capacity=n, max_decisions=max_rounds * n)


def from_map(world_map: Map) -> PogemaInstance:
    """The POGEMA instance of our Map: large obstacles, starts, mines as targets; the blender is dropped."""
    small = int(np.sum(world_map.grid == SMALL))
    if small:
        raise MapError(f"map {world_map.name!r} has {small} small obstacles: POGEMA has only free cells and "
                       "obstacles, so a small obstacle has no counterpart")
    return PogemaInstance(world_map.grid == LARGE, world_map.starts.copy(), world_map.mines.copy(), world_map.name)


def _pogema() -> Any:
    try:
        import pogema
    except ImportError as e:
        raise ImportError(POGEMA_MISSING) from e
    return pogema


def from_env(env: Any, name: str = "") -> PogemaInstance:
    """The instance of a reset POGEMA env (any wrapper around it), without the artificial border."""
    _pogema()
    base = env.unwrapped
    return PogemaInstance(base.get_obstacles(ignore_borders=True) > 0,
                          base.get_agents_xy(ignore_borders=True), base.get_targets_xy(ignore_borders=True), name)


def grid_config(inst: PogemaInstance, **options: Any) -> Any:
    """A pogema GridConfig that poses this instance exactly (options: on_target, max_episode_steps, ...)."""
    pogema = _pogema()
    return pogema.GridConfig(map=inst.obstacles.astype(int).tolist(), agents_xy=inst.starts.tolist(),
                             targets_xy=inst.targets.tolist(), num_agents=inst.n_agents, **options)


def pogema_actions(cur: list[int], nxt: list[int], width: int) -> list[int]:
    """POGEMA's action for each agent going from flat cell cur[i] to nxt[i] (r*width + c, one step or none)."""
    return [POGEMA_ACTION[step_action(a, b, width)] for a, b in zip(cur, nxt)]

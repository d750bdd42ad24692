"""Gymnasium single-agent view of a world: one centralized controller acting for the rover whose turn it is.

`import worldsim.gym_env` registers the id "LunarFleet-v0" (kept out of
`worldsim/__init__` so the world itself never imports Gymnasium)::

    import gymnasium, worldsim, worldsim.gym_env
    env = gymnasium.make("LunarFleet-v0", cfg="paper")  # a fresh training map per reset
    env = gymnasium.make("LunarFleet-v0", map_seeds=worldsim.SELECTION_SEEDS)  # maps drawn from a list
    obs, info = env.reset(seed=0, options={"map_seed": 1000})  # exactly validation map 1000

The observation is the centralized one (paper Eq. 12 + the turn one-hot, layout in
`observation.centralized_layout`), so one policy serves every rover, as in the paper's
centralized cycling mode. The reward is the acting rover's reward for this decision
(Table 4 plus the shaping of `cfg.shaping`).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np

from . import render
from .config import SELECTION_SEEDS, VALIDATION_SEEDS, WorldConfig, preset
from .engine import N_ACTIONS, World
from .maps import generate
from .observation import centralized_size

ENV_ID = "LunarFleet-v0"
MAX_TRAIN_SEED = 2**31 - 1


class MapSeeds:
    """Which map an episode plays: an explicit `options["map_seed"]`, else the fixed seed, else one drawn
    from the seed list, else a fresh training seed. Fresh seeds skip the validation and selection
    suites (SPEC §2: training never uses them). Draws come from the env's seeded RNG, so
    `reset(seed=s)` fixes the whole sequence of maps. Other option keys are ignored."""

    def __init__(self, map_seed: int | None = None, map_seeds: Sequence[int] | None = None):
        if map_seed is not None and map_seeds is not None:
            raise ValueError("give map_seed (one fixed map) or map_seeds (a list to draw from), not both")
        if map_seeds is not None and len(map_seeds) == 0:
            raise ValueError("map_seeds is empty: give at least one map seed")
        self.fixed, self.pool = map_seed, map_seeds

    def pick(self, rng: np.random.Generator, options: dict[str, Any] | None) -> int:
        if options and options.get("map_seed") is not None:
            return int(options["map_seed"])
        if self.fixed is not None:
            return int(self.fixed)
        if self.pool is not None:
            return int(self.pool[int(rng.integers(len(self.pool)))])
        while True:
            s = int(rng.integers(MAX_TRAIN_SEED))
            if s not in VALIDATION_SEEDS and s not in SELECTION_SEEDS:
                return s


def resolve_config(cfg: WorldConfig | str) -> WorldConfig:
    return preset(cfg) if isinstance(cfg, str) else cfg


def observation_space(cfg: WorldConfig) -> gymnasium.spaces.Box:
    """Every slot of the centralized observation lies in [0, 1] (terrain scaled by 0.5, positions by H-1, W-1)."""
    return gymnasium.spaces.Box(0.0, 1.0, shape=(centralized_size(cfg),), dtype=np.float32)


def world_for(cfg: WorldConfig, map_seed: int, current: World | None) -> World:
    """A world on map `map_seed`, reusing `current` when it already is that map (a fixed map skips regeneration)."""
    if current is not None and current.map.seed == map_seed:
        current.reset()
        return current
    return World(cfg, generate(cfg, map_seed))


def episode_info(world: World) -> dict[str, Any]:
    info: dict[str, Any] = {"map_seed": world.map.seed, "map_hash": world.map.hash()}
    if world.done:
        info["metrics"] = world.metrics.to_dict()
    return info


def render_world(world: World, mode: str | None) -> str | np.ndarray | None:
    if mode == "ansi":
        return render.ascii(world.map, world.positions, world.carrying)
    if mode == "rgb_array":
        return render.rgb_array(world.map, world.trajectory, f"map seed {world.map.seed}, decision {world.t}")
    return None


class LunarFleetEnv(gymnasium.Env[np.ndarray, np.int64]):
    """One decision per step; terminated on a successful mix, truncated at `cfg.max_decisions`.

    info: map_seed, map_hash; after each step also the acting rover, the event and
    whether it entered the zone; at the episode's end the world's metrics (SPEC §5).
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}

    def __init__(self, cfg: WorldConfig | str = "paper", *, map_seed: int | None = None,
                 map_seeds: Sequence[int] | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is invalid: must be None or one of "
                             f"{self.metadata['render_modes']}")
        self.cfg = resolve_config(cfg)
        self.maps = MapSeeds(map_seed, map_seeds)
        self.render_mode = render_mode
        self.observation_space = observation_space(self.cfg)
        self.action_space = gymnasium.spaces.Discrete(N_ACTIONS)
        self.world: World | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.world = world_for(self.cfg, self.maps.pick(self.np_random, options), self.world)
        return self.world.observe(), episode_info(self.world)

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.world is None:
            raise RuntimeError("call reset() before step()")
        res = self.world.step(action)
        info = episode_info(self.world)
        info.update(rover=res.rover, event=res.event.name.lower(), entered_zone=res.entered_zone)
        return self.world.observe(), res.reward, res.terminated, res.truncated, info

    def render(self) -> str | np.ndarray | None:
        if self.world is None:
            raise RuntimeError("call reset() before render()")
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='ansi' or 'rgb_array'")
        return render_world(self.world, self.render_mode)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="worldsim.gym_env:LunarFleetEnv")

"""PettingZoo AEC view of a world: agents "rover_0".."rover_{N-1}" take turns, 0, 1, .., N-1, 0, ..

The paper's centralized cycling mode is exactly the AEC model: `agent_selection` is the
rover whose turn it is, and its action is that rover's decision. ::

    from worldsim import pz_env
    env = pz_env.env(cfg="paper")
    env.reset(seed=0)                         # or options={"map_seed": 1000} for one exact map
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, info = env.last()
        env.step(None if terminated or truncated else policy(obs))

Observations: `obs_mode="central"` gives every agent the centralized observation
(paper Eq. 12 + the turn one-hot, Box float32 in [0, 1], layout in
`observation.centralized_layout`); `obs_mode="dict"` gives
{"observation": that vector, "vision": the agent's own (5, 2n+1, 2n+1) int8 window},
for decentralized actors (MAPPO) — `state()` is the centralized vector either way.

Rewards: by default a decision's reward (Table 4 plus `cfg.shaping`) goes to the acting
rover only, as in the paper; `team_reward=True` gives it to every rover (a shared team
return). All rovers terminate together on the mix and are truncated together at
`cfg.max_decisions`. infos: map_seed and map_hash, and the world's metrics (SPEC §5)
once the episode is over. Map choice as in `gym_env.MapSeeds`.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import AECEnv
from pettingzoo.utils import wrappers

from .config import WorldConfig
from .engine import N_ACTIONS, World
from .gym_env import MapSeeds, episode_info, observation_space, render_world, resolve_config, world_for
from .observation import VISION_CHANNELS, vision_side

ObsType = np.ndarray | dict[str, np.ndarray]
OBS_MODES = ("central", "dict")


class LunarFleetAEC(AECEnv[str, ObsType, int]):
    metadata = {"name": "lunar_fleet_v0", "render_modes": ["ansi", "rgb_array"], "render_fps": 4,
                "is_parallelizable": False}

    def __init__(self, cfg: WorldConfig | str = "paper", *, map_seed: int | None = None,
                 map_seeds: Sequence[int] | None = None, obs_mode: str = "central", team_reward: bool = False,
                 render_mode: str | None = None):
        super().__init__()
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r} is invalid: must be one of {OBS_MODES}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r} is invalid: must be None or one of "
                             f"{self.metadata['render_modes']}")
        self.cfg = resolve_config(cfg)
        self.maps = MapSeeds(map_seed, map_seeds)
        self.obs_mode, self.team_reward, self.render_mode = obs_mode, team_reward, render_mode
        self.possible_agents = [f"rover_{i}" for i in range(self.cfg.n_rovers)]
        self._index = {a: i for i, a in enumerate(self.possible_agents)}
        self.state_space = observation_space(self.cfg)
        s = vision_side(self.cfg)
        vision = gymnasium.spaces.Box(0, 2, shape=(len(VISION_CHANNELS), s, s), dtype=np.int8)
        self.observation_spaces = {
            a: (observation_space(self.cfg) if obs_mode == "central"
                else gymnasium.spaces.Dict({"observation": observation_space(self.cfg), "vision": vision}))
            for a in self.possible_agents}
        self.action_spaces = {a: gymnasium.spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self._rng = np.random.default_rng()
        self.world: World | None = None

    def observation_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.world = world_for(self.cfg, self.maps.pick(self._rng, options), self.world)
        self.agents = self.possible_agents[:]
        self.rewards = {a: 0.0 for a in self.agents}
        self._cumulative_rewards = {a: 0.0 for a in self.agents}
        self.terminations = {a: False for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        info = episode_info(self.world)
        self.infos = {a: dict(info) for a in self.agents}
        self.agent_selection = self.agents[self.world.turn]

    def observe(self, agent: str) -> ObsType:
        obs = self.world.observe()
        if self.obs_mode == "central":
            return obs
        return {"observation": obs, "vision": self.world.vision(self._index[agent])}

    def state(self) -> np.ndarray:
        return self.world.observe()

    def step(self, action: int | None) -> None:
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        self._cumulative_rewards[agent] = 0.0
        res = self.world.step(action)
        self.rewards = {a: (res.reward if self.team_reward or a == agent else 0.0) for a in self.agents}
        if self.world.done:
            info = episode_info(self.world)
            for a in self.agents:
                self.terminations[a], self.truncations[a] = res.terminated, res.truncated
                self.infos[a] = dict(info)
        self.agent_selection = self.agents[self.world.turn]
        self._accumulate_rewards()

    def render(self) -> str | np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() without a render_mode: pass render_mode='ansi' or 'rgb_array'")
        return render_world(self.world, self.render_mode)

    def close(self) -> None:
        """Nothing to release: each picture is drawn on its own throwaway figure."""


def raw_env(**kwargs: Any) -> LunarFleetAEC:
    """The bare environment (PettingZoo convention); `env()` adds the standard safety wrappers."""
    return LunarFleetAEC(**kwargs)


def env(**kwargs: Any) -> AECEnv:
    """The environment with PettingZoo's out-of-bounds-action and call-order checks."""
    return wrappers.OrderEnforcingWrapper(wrappers.AssertOutOfBoundsWrapper(raw_env(**kwargs)))

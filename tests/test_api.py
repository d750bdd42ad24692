"""The PettingZoo and Gymnasium views pass their libraries' own checkers and play the world unchanged."""
from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, seed_test

from policies.planners.bfs import GreedyBFSPolicy
from worldsim import SELECTION_SEEDS, VALIDATION_SEEDS, World, preset, pz_env
from worldsim.gym_env import ENV_ID, MapSeeds

SHORT = preset("paper", max_decisions=60)  # random play reaches truncation inside api_test's cycles
MAP_SEED = 1000


@pytest.fixture
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def bfs_reference(seed: int) -> dict:
    """The metrics of the BFS controller driving the scalar World directly."""
    cfg = preset("paper")
    world = World.from_seed(cfg, seed)
    policy = GreedyBFSPolicy()
    policy.reset(cfg, world.map, 0)
    while not world.done:
        world.step(policy.act(world.observe()))
    return world.metrics.to_dict()


@pytest.mark.parametrize("kwargs", [{}, {"obs_mode": "dict", "team_reward": True}], ids=["central", "dict-team"])
def test_pettingzoo_api(kwargs, no_warnings):
    api_test(pz_env.env(cfg=SHORT, **kwargs), num_cycles=100)
    api_test(pz_env.raw_env(cfg=SHORT, **kwargs), num_cycles=100)


def test_pettingzoo_seed():
    seed_test(lambda: pz_env.env(cfg=SHORT), num_cycles=100)


def test_gymnasium_check_env(no_warnings):
    check_env(gymnasium.make(ENV_ID, cfg=SHORT).unwrapped)  # made, so the checker also tries every render mode


def test_pettingzoo_bfs_episode_succeeds():
    env = pz_env.env(cfg="paper", map_seed=MAP_SEED)
    env.reset(seed=0)
    raw = env.unwrapped
    policy = GreedyBFSPolicy()
    policy.reset(raw.cfg, raw.world.map, 0)
    returns = dict.fromkeys(raw.possible_agents, 0.0)
    final: dict = {}
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, info = env.last()
        returns[agent] += reward
        if terminated or truncated:
            assert terminated and not truncated
            final = info
            env.step(None)
        else:
            assert agent == f"rover_{raw.world.turn}"
            env.step(policy.act(obs))
    assert not env.agents
    assert final["map_seed"] == MAP_SEED and final["map_hash"] == raw.world.map.hash()
    assert final["metrics"] == bfs_reference(MAP_SEED)
    assert sum(returns.values()) == pytest.approx(final["metrics"]["total_reward"])


def test_gymnasium_bfs_episode_succeeds():
    env = gymnasium.make(ENV_ID)
    obs, info = env.reset(seed=0, options={"map_seed": MAP_SEED})
    policy = GreedyBFSPolicy()
    policy.reset(env.unwrapped.cfg, env.unwrapped.world.map, 0)
    total, terminated, truncated = 0.0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        total += reward
    assert terminated and not truncated
    assert info["metrics"] == bfs_reference(MAP_SEED)
    assert total == pytest.approx(info["metrics"]["total_reward"])
    assert info["event"] == "mixed"


def test_map_choice_follows_the_seed():
    env = gymnasium.make(ENV_ID).unwrapped
    seeds = [env.reset(seed=7)[1]["map_seed"], env.reset()[1]["map_seed"]]
    assert [env.reset(seed=7)[1]["map_seed"], env.reset()[1]["map_seed"]] == seeds
    assert seeds[0] != seeds[1]
    pool = gymnasium.make(ENV_ID, map_seeds=[5, 6]).unwrapped
    assert {pool.reset(seed=s)[1]["map_seed"] for s in range(20)} == {5, 6}
    fixed = gymnasium.make(ENV_ID, map_seed=5).unwrapped
    fixed.reset(seed=1)
    world = fixed.world
    assert fixed.reset(seed=2)[1]["map_seed"] == 5 and fixed.world is world  # same map: reused, not rebuilt
    assert fixed.reset(options={"map_seed": 9})[1]["map_seed"] == 9


def test_fresh_training_maps_avoid_the_held_out_suites():
    rng = np.random.default_rng(0)
    draws = [MapSeeds().pick(rng, None) for _ in range(2000)]
    assert not {s for s in draws if s in VALIDATION_SEEDS or s in SELECTION_SEEDS}
    with pytest.raises(ValueError, match="not both"):
        MapSeeds(map_seed=1, map_seeds=[2])


def test_team_reward_goes_to_every_rover():
    env = pz_env.raw_env(cfg=SHORT, team_reward=True, map_seed=MAP_SEED)
    env.reset()
    env.step(4)  # rover 0 waits
    assert env.rewards["rover_0"] == env.rewards["rover_1"] != 0.0
    solo = pz_env.raw_env(cfg=SHORT, map_seed=MAP_SEED)
    solo.reset()
    solo.step(4)
    assert solo.rewards["rover_1"] == 0.0 and solo.rewards["rover_0"] == env.rewards["rover_0"]


def test_render_modes():
    env = pz_env.raw_env(cfg=SHORT, map_seed=MAP_SEED, render_mode="ansi")
    env.reset()
    text = env.render()
    assert isinstance(text, str) and "B" in text and text.splitlines()[0].count(" ") == SHORT.width - 1
    env = gymnasium.make(ENV_ID, map_seed=MAP_SEED, render_mode="rgb_array")
    env.reset()
    env.step(0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


def test_dict_observation_holds_the_agents_own_vision():
    env = pz_env.raw_env(cfg=SHORT, obs_mode="dict", map_seed=MAP_SEED)
    env.reset()
    for i, agent in enumerate(env.possible_agents):
        obs = env.observe(agent)
        np.testing.assert_array_equal(obs["vision"], env.world.vision(i))
        np.testing.assert_array_equal(obs["observation"], env.state())

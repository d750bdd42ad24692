"""The memoryless Eq. 12 baselines: real episodes on selection maps, seeded, and the Eq. 12 decoder."""
import numpy as np

from experiments.evaluate import run_episode
from policies.registry import load_policy
from worldsim.config import preset
from worldsim.engine import World
from worldsim.observation import decode, flatten


def test_decode_inverts_flatten_along_an_episode():
    cfg = preset("paper")
    w = World.from_seed(cfg, 2001)
    rng = np.random.default_rng(0)
    for _ in range(40):
        o = w.observe()
        d = decode(o, cfg)
        assert np.array_equal(flatten(d["visions"], d["positions"], d["blender"], d["mines"], d["carrying"], d["turn"],
                                      (cfg.height, cfg.width)), o)
        w.step(int(rng.integers(4)))


def test_baselines_finish_selection_maps_and_are_seeded():
    cfg = preset("paper")
    for name, need in (("window-planner", 5), ("apf-descent", 3)):
        p = load_policy(name)
        rows = [run_episode(p, cfg, s) for s in range(2000, 2006)]
        assert sum(r["success"] for r in rows) >= need, name
        again = run_episode(p, cfg, 2000)
        assert again["actions"] == rows[0]["actions"], f"{name} is not reproducible for one seed"

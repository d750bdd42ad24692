"""The shipped policies load by name and reproduce the committed validation figures exactly."""
import json
from pathlib import Path

import numpy as np
import pytest

from experiments.evaluate import run_episode
from policies.registry import SHIPPED_DIR, load_policy
from worldsim.config import preset

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"
METRICS = ("success", "decisions", "path_length", "small_crossings", "near_large", "crashes", "blocked", "waits",
           "invalid", "first_arrival", "last_arrival", "actions")


@pytest.mark.parametrize("name, preset_name, results", [("rainbow", "paper", "eval_rainbow.json"),
                                                        ("rainbow3", "paper3", "eval_rainbow3.json"),
                                                        ("rainbow-paper", "paper", "eval_rainbow-paper.json"),
                                                        ("rainbow-paper-none", "paper", "eval_rainbow-paper-none.json"),
                                                        ("rainbow-e2e", "paper", "eval_rainbow-e2e.json"),
                                                        ("rainbow3-e2e", "paper3", "eval_rainbow3-e2e.json")])
def test_shipped_policy_reproduces_committed_episodes(name, preset_name, results):
    committed = json.loads((RESULTS / results).read_text())
    policy = load_policy(name)
    cfg = preset(preset_name)
    for row in committed["episodes"][:15]:
        got = run_episode(policy, cfg, row["seed"])
        assert {k: got[k] for k in METRICS} == {k: row[k] for k in METRICS}, row["seed"]


def test_shipped_checkpoints_are_plain_weights_and_small():
    shipped = sorted(SHIPPED_DIR.glob("*"))
    assert shipped and all(p.suffix == ".npz" for p in shipped), shipped  # no pickles ship
    for p in shipped:
        assert p.stat().st_size < 8 * 2**20, p
        with np.load(p, allow_pickle=False) as z:  # raises on any object (pickled) member
            assert all(z[k].dtype != object for k in z.files)
    ck = load_policy("rainbow").meta
    assert "optimizer" not in ck and ck["train"]["command"].startswith(("lunarfleet train", "/"))

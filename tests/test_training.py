"""Training end to end on a small budget: real envs, a real network, checkpoints that load safely."""
import csv
import json

import pytest

from policies import checkpoint
from policies.rainbow import RainbowConfig
from policies.rainbow_policy import RainbowPolicy
from policies.train import train
from worldsim.config import WorldConfig, preset


def tiny(**kw) -> RainbowConfig:
    base = dict(n_envs=8, total_decisions=4000, learning_starts=1000, batch_size=32, hidden=(64, 32),
                buffer_size=5000, eval_every=4000, eval_maps=4, n_train_maps=50)
    return RainbowConfig(**{**base, **kw})


def test_train_writes_log_and_loadable_checkpoints(tmp_path):
    summary = train(tiny(), tmp_path, progress=False, command="pytest")
    assert summary["decisions"] >= 4000
    rows = list(csv.DictReader(open(tmp_path / "train_log.csv")))
    assert rows and float(rows[-1]["decisions"]) >= 4000
    ck = checkpoint.load(tmp_path / "last.pt")
    assert ck["train"]["command"] == "pytest" and ck["rainbow_config"]["hidden"] == [64, 32]
    policy = RainbowPolicy(tmp_path / "best.pt")
    cfg = preset("paper")
    policy.reset(cfg, None, 0)
    from worldsim.engine import World
    w = World.from_seed(cfg, 1000)
    assert 0 <= policy.act(w.observe()) < 7
    json.loads((tmp_path / "summary.json").read_text())


def test_resume_continues_the_decision_count(tmp_path):
    train(tiny(), tmp_path, progress=False)
    summary = train(tiny(total_decisions=6000), tmp_path / "more", resume=tmp_path / "last.pt", progress=False)
    assert summary["decisions"] >= 6000


def test_same_seed_same_training(tmp_path):
    """Seeds make runs reproducible: two runs with one seed give the same weights."""
    import torch
    train(tiny(total_decisions=2000, learning_starts=500), tmp_path / "a", progress=False)
    train(tiny(total_decisions=2000, learning_starts=500), tmp_path / "b", progress=False)
    a = checkpoint.load(tmp_path / "a" / "last.pt")["state_dict"]
    b = checkpoint.load(tmp_path / "b" / "last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_policy_refuses_another_world(tmp_path):
    train(tiny(total_decisions=1000, learning_starts=500), tmp_path, progress=False)
    policy = RainbowPolicy(tmp_path / "last.pt")
    with pytest.raises(checkpoint.CheckpointError, match="n_rovers=2"):
        policy.reset(preset("paper3"), None, 0)
    with pytest.raises(checkpoint.CheckpointError, match="height=20"):
        policy.reset(WorldConfig(height=24, width=20), None, 0)

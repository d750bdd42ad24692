"""Training end to end on a small budget: real envs, a real network, checkpoints that load safely."""
import csv
import json

import pytest

from policies import checkpoint
from policies.learned.rainbow import RainbowConfig
from policies.learned.rainbow_policy import RainbowPolicy
from policies.learned.train import train
from worldsim.config import WorldConfig, preset


def tiny(**kw) -> RainbowConfig:
    base = dict(n_envs=8, total_decisions=4000, learning_starts=1000, batch_size=32, hidden=(64, 32),
                buffer_size=5000, eval_every=4000, eval_maps=4, n_train_maps=50)
    return RainbowConfig(**{**base, **kw})


def test_train_writes_log_and_loadable_checkpoints(tmp_path):
    summary = train(tiny(total_decisions=2500, learning_starts=500, eval_every=2500), tmp_path, progress=False,
                    command="pytest")
    assert summary["decisions"] >= 2500
    rows = list(csv.DictReader(open(tmp_path / "train_log.csv")))
    assert rows and float(rows[-1]["decisions"]) >= 2500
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
    train(tiny(total_decisions=1500, learning_starts=500, eval_every=1500), tmp_path, progress=False)
    summary = train(tiny(total_decisions=2500, learning_starts=500, eval_every=1500), tmp_path / "more",
                    resume=tmp_path / "last.pt", progress=False)
    assert summary["decisions"] >= 2500
    rows = list(csv.DictReader(open(tmp_path / "more" / "train_log.csv")))
    assert rows and float(rows[0]["decisions"]) > 1500  # counted on from the checkpoint, not from 0


def test_same_seed_same_training(tmp_path):
    """Seeds make runs reproducible: two runs with one seed give the same weights."""
    import torch
    train(tiny(total_decisions=1200, learning_starts=500), tmp_path / "a", progress=False)
    train(tiny(total_decisions=1200, learning_starts=500), tmp_path / "b", progress=False)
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


def fast_tiny(**kw) -> RainbowConfig:
    """The paper-experiment settings (batch engine, the CPU's precision, epsilon-greedy, Eq. 12, paper shaping), tiny."""
    from policies.learned.rainbow import PAPER_EXPERIMENT
    base = {**PAPER_EXPERIMENT.to_dict(), "hidden": (64, 32), "n_envs": 16, "batch_size": 32, "total_decisions": 3000,
            "learning_starts": 500, "buffer_size": 4000, "eval_every": 3000, "eval_maps": 4, "n_train_maps": 20,
            "eps_decay": 2000}
    return RainbowConfig(**{**base, **kw})


def test_fast_trainer_is_reproducible_and_records_how_it_was_trained(tmp_path):
    """The batch-engine trainer, twice with one seed: identical weights; the checkpoint names its commit and settings."""
    import torch
    sa = train(fast_tiny(), tmp_path / "a", progress=False)
    train(fast_tiny(), tmp_path / "b", progress=False)
    a, b = (checkpoint.load(tmp_path / r / "last.pt") for r in ("a", "b"))
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    c = train(fast_tiny(seed=2), tmp_path / "c", progress=False)
    other = checkpoint.load(tmp_path / "c" / "last.pt")["state_dict"]
    assert not all(torch.equal(a["state_dict"][k], other[k]) for k in other)  # the seed matters
    assert len(a["train"]["commit"]) == 40 and a["train"]["dirty"] in (True, False)
    assert a["rainbow_config"] == fast_tiny().to_dict() and a["world_config"]["shaping"] == "paper"
    # precision "auto" resolved once, by the CPU: the checkpoint and the summary say to what and why
    assert a["train"]["precision"] in ("fp32", "bf16") and a["train"]["precision_reason"].startswith("auto")
    assert sa["precision"] == a["train"]["precision"]
    # replay ratio as set: 4 replayed samples per decision while learning
    assert sa["replayed_samples_per_decision"] == pytest.approx(4.0, rel=0.1)
    assert c["decisions_per_s"] > 0


def test_epsilon_schedule_and_bad_settings():
    cfg = fast_tiny(eps_start=0.6, eps_end=0.05, eps_decay=1000)
    assert cfg.epsilon(0) == pytest.approx(0.6) and cfg.epsilon(500) == pytest.approx(0.325)
    assert cfg.epsilon(10 ** 6) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="engine"):
        fast_tiny(engine="gpu")
    with pytest.raises(ValueError, match="precision"):
        fast_tiny(precision="fp8")


def test_train_refuses_a_map_pool_beyond_its_memory_budget(capsys):
    """The batch engine keeps every training map's vision windows: 20,000 maps would take 12.5 GiB."""
    from lunarfleet.cli import main
    assert main(["train", "--engine", "batch", "--n-train-maps", "20000", "--out", "/nonexistent/never"]) == 2
    err = capsys.readouterr().err
    assert "12.5 GiB" in err and "--n-train-maps" in err and "Traceback" not in err

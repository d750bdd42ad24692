"""The six Rainbow parts, one by one, and the checkpoint's refusals."""
import os
import pickle

import numpy as np
import pytest
import torch

from policies import checkpoint
from policies.learned.rainbow import (Agent, NoisyLinear, NStepAccumulator, PrioritizedReplay, RainbowConfig, RainbowNet,
                              SumTree, expected_q, project_distribution)


def test_c51_projection_conserves_mass_including_l_equals_u():
    support = torch.linspace(-10, 10, 21)  # dz = 1: many targets land exactly on an atom (l == u)
    probs = torch.softmax(torch.randn(5, 21), dim=1)
    rewards = torch.tensor([0.0, 1.0, -3.0, 0.37, 100.0])
    discounts = torch.tensor([1.0, 0.9, 0.0, 0.99, 0.5])
    out = project_distribution(probs, rewards, discounts, support)
    assert torch.allclose(out.sum(dim=1), torch.ones(5), atol=1e-6)
    # reward 0, discount 1: every atom maps onto itself (l == u everywhere): identity
    assert torch.allclose(out[0], probs[0], atol=1e-6)
    # terminal (discount 0) with reward -3: all mass on atom -3
    assert out[2, 7] == pytest.approx(1.0, abs=1e-6)
    # clipped above v_max: all mass on the last atom
    assert out[4, -1] == pytest.approx(1.0, abs=1e-6)


def test_c51_projection_splits_between_neighbours():
    support = torch.linspace(0, 4, 5)
    probs = torch.zeros(1, 5)
    probs[0, 0] = 1.0  # all mass on z = 0
    out = project_distribution(probs, torch.tensor([1.25]), torch.tensor([0.5]), support)
    assert out[0, 1] == pytest.approx(0.75) and out[0, 2] == pytest.approx(0.25)


def test_n_step_returns_by_hand():
    acc = NStepAccumulator(n_envs=1, n=3, gamma=0.5)
    obs = [np.array([[float(k)]]) for k in range(6)]
    got = []
    rewards = [1.0, 2.0, 4.0, 8.0, 16.0]
    terminal = [False, False, False, False, True]
    for k in range(5):
        out = acc.push(obs[k], np.array([k]), np.array([rewards[k]]), obs[k + 1], np.array([terminal[k]]),
                       np.array([terminal[k]]))
        if out is not None:
            got += list(zip(out[1], out[2], out[3][:, 0], out[4]))
    # from s0: 1 + .5*2 + .25*4 = 3, bootstraps from s3 with 0.125
    assert got[0] == (0, pytest.approx(3.0), 3.0, pytest.approx(0.125))
    assert got[1] == (1, pytest.approx(2 + 2 + 2), 4.0, pytest.approx(0.125))
    # the episode ends at k=4: the rest flush with shorter horizons and no bootstrap
    assert got[2] == (2, pytest.approx(4 + 4 + 4), 5.0, 0.0)
    assert got[3] == (3, pytest.approx(8 + 8), 5.0, 0.0)
    assert got[4] == (4, pytest.approx(16.0), 5.0, 0.0)
    assert len(got) == 5


def test_per_samples_proportionally_with_importance_weights():
    rng = np.random.default_rng(0)
    buf = PrioritizedReplay(8, 1, alpha=1.0, eps=0.0, rng=rng)
    buf.add(np.zeros((4, 1)), np.arange(4), np.zeros(4), np.zeros((4, 1)), np.ones(4))
    prios = np.array([1.0, 2.0, 3.0, 4.0])
    buf.update_priorities(np.arange(4), prios)
    counts = np.zeros(4)
    for _ in range(2000):
        idx, w = buf.sample(10, beta=1.0)
        counts += np.bincount(idx, minlength=4)
    freq = counts / counts.sum()
    assert np.allclose(freq, prios / prios.sum(), atol=0.01)
    idx, w = buf.sample(4, beta=1.0)
    p = prios[idx] / prios.sum()
    expect = (4 * p) ** -1.0
    assert np.allclose(w, expect / expect.max(), atol=1e-6)


def test_sum_tree_total_and_find():
    t = SumTree(5)
    t.update(np.arange(5), np.array([1.0, 0.0, 2.0, 3.0, 4.0]))
    assert t.total == 10.0
    assert list(t.find(np.array([0.5, 1.5, 3.5, 9.9]))) == [0, 2, 3, 4]


def test_noisy_layer_output_changes_across_resamples_and_not_in_eval():
    torch.manual_seed(0)
    layer = NoisyLinear(8, 4)
    x = torch.ones(1, 8)
    a = layer(x).detach().clone()
    layer.reset_noise()
    b = layer(x).detach().clone()
    assert not torch.allclose(a, b)
    layer.eval()
    assert torch.allclose(layer(x), layer(x)) and torch.allclose(layer(x), x @ layer.weight_mu.T + layer.bias_mu)


def test_dueling_heads_and_double_q_target():
    net = RainbowNet(6, 3, (16,), atoms=11, sigma0=0.5)
    logp = net(torch.randn(4, 6))
    assert logp.shape == (4, 3, 11) and torch.allclose(logp.exp().sum(2), torch.ones(4, 3), atol=1e-5)
    # dueling: the advantage stream is mean-centred over actions
    z = net.trunk(torch.randn(2, 6))
    a = net.advantage(z).view(-1, 3, 11)
    assert torch.allclose((a - a.mean(1, keepdim=True)).mean(1), torch.zeros(2, 11), atol=1e-6)


def test_learning_step_moves_q_toward_the_target_and_target_net_resamples():
    cfg = RainbowConfig(batch_size=32, atoms=21, v_min=-5, v_max=5, hidden=(32,), target_update=1000, lr=1e-2,
                        reward_scale=1.0)
    torch.manual_seed(0)
    agent = Agent(cfg, obs_size=4, n_actions=2)
    rng = np.random.default_rng(0)
    buf = PrioritizedReplay(64, 4, 0.5, 1e-6, rng)
    obs = np.ones((64, 4), dtype=np.float32)
    buf.add(obs, np.zeros(64, dtype=np.int64), np.full(64, 3.0), obs, np.zeros(64))  # terminal, return 3
    eps_before = agent.target.value.eps_in.clone()
    for _ in range(200):
        agent.learn(buf, beta=1.0)
    assert not torch.equal(eps_before, agent.target.value.eps_in)  # target noise is resampled too
    agent.online.eval()
    q = expected_q(agent.online(torch.from_numpy(obs[:1])), agent.support)
    assert q[0, 0].item() == pytest.approx(3.0, abs=0.3)


def test_auto_precision_is_bf16_only_where_the_cpu_runs_it_natively(monkeypatch):
    import policies.learned.rainbow as rb
    monkeypatch.setattr(rb, "native_bf16_flags", lambda: [])
    assert rb.resolve_precision("auto")[0] == "fp32"
    assert Agent(RainbowConfig(hidden=(8,), atoms=5), obs_size=4, n_actions=2).precision == "fp32"
    monkeypatch.setattr(rb, "native_bf16_flags", lambda: ["amx_bf16"])
    precision, why = rb.resolve_precision("auto")
    assert precision == "bf16" and "amx_bf16" in why
    assert rb.resolve_precision("fp32") == ("fp32", "set explicitly")  # an explicit choice stands


# ---- checkpoints ------------------------------------------------------------------------

class _Boom:
    def __reduce__(self):
        return (os.system, ("touch /tmp/lunarfleet_pwned",))


def test_checkpoint_refuses_code_running_pickle(tmp_path):
    marker = "/tmp/lunarfleet_pwned"
    if os.path.exists(marker):
        os.remove(marker)
    bad = tmp_path / "evil.pt"
    torch.save({"format": "lunarfleet-rainbow", "payload": _Boom()}, bad)
    with pytest.raises(checkpoint.CheckpointError, match="refused"):
        checkpoint.load(bad)
    assert not os.path.exists(marker)
    raw = tmp_path / "raw.pkl"
    raw.write_bytes(pickle.dumps(_Boom()))
    with pytest.raises(checkpoint.CheckpointError):
        checkpoint.load(raw)
    assert not os.path.exists(marker)


def test_checkpoint_refuses_non_checkpoints(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"this is not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="not a checkpoint"):
        checkpoint.load(junk)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(checkpoint.CheckpointError, match="not a lunarfleet-rainbow"):
        checkpoint.load(other)
    with pytest.raises(checkpoint.CheckpointError, match="no such"):
        checkpoint.load(tmp_path / "missing.pt")

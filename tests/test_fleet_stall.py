"""The fleet-stall student's recipe: a fleet checkpoint grows into a fleet-stall network unchanged, and a short
run with the repeated-state labels exports a policy that plays."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policies import checkpoint  # noqa: E402
from policies.features.ego import EGO_RADIUS, ego_size  # noqa: E402
from policies.learned.fleet import FleetConfig, initial_weights, train  # noqa: E402
from policies.learned.fleet_policy import FleetPolicy  # noqa: E402
from policies.learned.rainbow import RainbowNet, expected_q  # noqa: E402
from policies.registry import SHIPPED_DIR  # noqa: E402
from worldsim.config import preset  # noqa: E402
from worldsim.engine import World  # noqa: E402
from worldsim.maps import generate  # noqa: E402

SHIPPED = SHIPPED_DIR / "rainbow_fleet.npz"


def _net(cfg: FleetConfig, layout: str, state: dict) -> RainbowNet:
    net = RainbowNet(ego_size(EGO_RADIUS, layout), 7, cfg.hidden, cfg.atoms, sigma0=0.0)
    net.load_state_dict(state)
    return net.eval()


def test_a_fleet_checkpoint_starts_a_fleet_stall_run_as_the_same_network():
    cfg = FleetConfig(worlds=("paper",), envs=(4,), maps=(4,), layout="fleet-stall", init=str(SHIPPED))
    grown = _net(cfg, "fleet-stall", initial_weights(cfg, ego_size(EGO_RADIUS, "fleet-stall")))
    ck = checkpoint.load(SHIPPED)
    old = _net(cfg, "fleet", {k: torch.as_tensor(v) for k, v in ck["state_dict"].items()})
    x = torch.rand(32, ego_size(EGO_RADIUS, "fleet-stall"))
    support = torch.linspace(cfg.v_min, cfg.v_max, cfg.atoms)
    with torch.no_grad():
        torch.testing.assert_close(expected_q(grown(x), support), expected_q(old(x[:, :-2]), support))


def test_a_short_fleet_stall_run_exports_a_policy_that_plays(tmp_path):
    cfg = FleetConfig(worlds=("paper",), envs=(8,), maps=(6,), teacher="joint", layout="fleet-stall",
                      stalled_after=2, init=str(SHIPPED), total_decisions=1500, learning_starts=500,
                      eval_every=10**9, eval_maps=2, dataset=4000, batch_size=64)
    train(cfg, tmp_path, progress=False)
    checkpoint.export(tmp_path / "last.pt", tmp_path / "stall.npz")
    policy = FleetPolicy(tmp_path / "stall.npz")
    assert policy.observation == "fleet-stall"
    wcfg = preset("paper")
    world = World(wcfg, generate(wcfg, 7000))
    policy.reset(wcfg, None, 7000)
    for _ in range(40):
        world.step(policy.act(world.observe()))
    assert world.state()["t"] == 40

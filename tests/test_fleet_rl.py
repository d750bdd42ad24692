"""DAgger + RL (`train-fleet --td`): every stored state links to the same world's next decision (or marks
its episode's end), the RL target of the action taken is its teacher label plus gamma times the student's
value there, and a short run trains and exports a policy."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policies import checkpoint  # noqa: E402
from policies.learned.fleet import NEXT_END, NEXT_NONE, FleetConfig, collect, setup, td_targets, train  # noqa: E402
from policies.learned.rainbow import expected_q  # noqa: E402
from policies.registry import SHIPPED_DIR  # noqa: E402

SHIPPED = SHIPPED_DIR / "rainbow_fleet.npz"


def small(**kw) -> FleetConfig:
    return FleetConfig(worlds=("paper",), envs=(8,), maps=(6,), teacher="joint", layout="fleet-stall",
                       init=str(SHIPPED), eval_every=10**9, eval_maps=2, dataset=20_000, batch_size=64,
                       td=1.0, **kw)


def test_each_state_links_to_its_worlds_next_decision_and_the_target_adds_its_value(tmp_path):
    run, s = setup(small(), tmp_path, progress=False)
    for _ in range(120):  # past the end of some episodes (beta 1: the teacher drives, ~55 decisions each)
        collect(run, s)
    n = run.kinds[0].world.n_envs
    nxt = run.next_at[: s.stored]
    ends = int((nxt == NEXT_END).sum())
    assert ends == s.episodes["paper"][0] > 0
    linked = np.flatnonzero(nxt >= 0)
    assert (np.flatnonzero(nxt == NEXT_NONE) >= s.stored - n).all(), "only the last step awaits its next"
    assert len(linked) >= s.stored - ends - n
    assert (nxt[linked] - linked == n).all(), "a state linked to another world's decision"
    idx = linked[:64]
    values = torch.from_numpy(run.values[idx].astype(np.float32))
    y, has = td_targets(run, s, idx, values)
    assert has.all()
    x = torch.from_numpy(run.feats[nxt[idx]].astype(np.float32))
    with torch.no_grad():
        boot = expected_q(run.target(x), run.support).max(1).values  # target = online at the start: Double = max
    label = values[torch.arange(64), torch.from_numpy(run.taken[idx].astype(np.int64))]
    torch.testing.assert_close(y, (label + run.cfg.gamma * boot).clamp(run.cfg.v_min, 0.0))
    assert (y <= 0).all()
    run.log_file.close()


def test_a_short_rl_run_trains_and_exports(tmp_path):
    train(small(total_decisions=1500, learning_starts=500, beta0=0.0, epsilon=0.1, target_every=2), tmp_path,
          progress=False)
    ck = checkpoint.load(tmp_path / "last.pt")
    assert ck["train"]["method"] == "dagger+rl" and ck["train"]["updates"] > 0
    checkpoint.export(tmp_path / "last.pt", tmp_path / "rl.npz")

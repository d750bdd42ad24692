"""Decentralized mode (`lunarfleet launch --mode decentralized`): every rover runs the policy on
board, on its own vision and the other rovers' shares. With no faults it plays the centralized
episodes action for action (on seeds no policy was tuned on); under delay and loss every episode
finishes, nothing is applied twice, and the decisions taken on incomplete information are counted
with their age; a policy that needs the full map is refused before anything starts; the recording
of a decentralized run holds the shares and verifies."""
from __future__ import annotations

import time
import uuid

import pytest

from experiments.evaluate import run_episode
from policies.registry import load_policy
from radio import wire
from radio.acl import rover_gets, rover_puts
from radio.mcap_reader import read_recording
from radio.wire import Counters
from rover_agent.onboard import Onboard
from tests.fleet_helpers import load_json, processes_with, run_cli
from tests.test_faults import _kill_mid_run, _recording_is_whole
from worldsim.config import preset
from worldsim.engine import World
from worldsim.run import run_config
from worldsim.server import changed_rovers

SEED = 5000  # unseen: the shipped policies were trained and tuned on seeds below 5000
POLICIES = ("rainbow-e2e", "belief-greedy", "tests.fleet_helpers:ObsOnlyPolicy")  # the last: a seeded RNG


def launch(tmp_path, name: str, *extra: str, timeout: float = 240) -> dict:
    run = f"t{uuid.uuid4().hex[:10]}"
    out = tmp_path / f"{name}.json"
    r = run_cli("launch", "--run", run, "--json", str(out), *extra, timeout=timeout)
    assert r.returncode == 0, r.stdout + r.stderr
    assert not processes_with(f"lunar/{run}")
    return load_json(out)


@pytest.mark.parametrize("policy", POLICIES)
def test_both_modes_play_the_same_episodes(tmp_path, policy):
    """A stateful policy (belief memory, a seeded RNG) on board gives the centralized actions: each
    rover feeds its instance every decision's observation, not only its own turns."""
    common = ["--policy", policy, "--episodes", "3", "--seed", str(SEED)]
    central = launch(tmp_path, "central", *common)
    on_board = launch(tmp_path, "on_board", *common, "--mode", "decentralized")
    played, cfg = load_policy(policy), run_config("paper")
    ref = [run_episode(played, cfg, SEED + k, blender_sync=True) for k in range(3)]
    assert [e["actions"] for e in on_board["episodes"]] == [e["actions"] for e in central["episodes"]]
    assert [e["actions"] for e in on_board["episodes"]] == [r["actions"] for r in ref]
    assert on_board["mode"] == "decentralized" and central["mode"] == "centralized"
    p = on_board["protocol"]
    assert p["decided_on_board"] == on_board["decisions"] == p["applied"] and p["stale_decisions"] == 0
    assert p["double_applied"] == 0 and not p["forged"]


def test_under_delay_and_loss_every_episode_finishes_once(tmp_path):
    """Also a rover whose newest vision is a lost one's elder, when the next episode begins: these
    links' fates once left rover 1 dropping the next episode's messages as out of its window."""
    s = launch(tmp_path, "lossy", "--mode", "decentralized", "--policy", "belief-greedy", "--episodes", "2",
               "--seed", str(SEED), "--delay", "20ms", "--loss", "0.1", timeout=400)
    p = s["protocol"]
    assert len(s["episodes"]) == 2
    assert p["applied"] == s["decisions"] and p["double_applied"] == 0 and not p["forged"]
    assert p["impaired"].get("rover->rovers:lost", 0) > 0  # the shares are impaired like every link
    assert "stale_decisions" in p and sum(p["stale_age"].values()) == p["stale_decisions"]
    assert p["decided_on_board"] == s["decisions"]


@pytest.mark.parametrize("policy", ["astar", "pibt", "bfs"])
def test_a_full_map_policy_is_refused_in_one_line(policy):
    r = run_cli("launch", "--mode", "decentralized", "--policy", policy, timeout=60)
    assert r.returncode == 2
    lines = (r.stdout + r.stderr).strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lunarfleet launch: error:") and "full map" in lines[0], lines


def test_experiment_sweeps_the_mode_side_by_side(tmp_path):
    """Each point in both modes: the floor counts the mode's hops, loss-free both modes take the same
    decisions, the stale decisions have their column, and the plots against delay and loss are drawn."""
    out = tmp_path / "sweep"
    r = run_cli("experiment", "--policy", "belief-greedy", "--episodes", "1", "--parallel", "1", "--delay", "3ms",
                "--loss", "0,0.1", "--mode", "centralized,decentralized", "--no-progress", "--out", str(out),
                timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    import csv
    rows = list(csv.DictReader((out / "points.csv").open()))
    assert [(row["mode"], row["loss"], row["floor_ms"]) for row in rows] == [
        ("centralized", "0.0", "12.0"), ("decentralized", "0.0", "9.0"),
        ("centralized", "0.1", "12.0"), ("decentralized", "0.1", "9.0")]
    assert rows[0]["decisions"] == rows[1]["decisions"] and rows[0]["path_mean"] == rows[1]["path_mean"]
    assert rows[1]["stale_decisions"] == "0" and all(row["double_applied"] == "0" for row in rows)
    for png in ("response_per_point.png", "metrics_vs_delay.png", "metrics_vs_loss.png"):
        assert (out / png).stat().st_size > 10_000
    refused = run_cli("experiment", "--policy", "bfs", "--mode", "decentralized", "--out", str(out), timeout=60)
    assert refused.returncode == 2 and "full map" in refused.stderr and refused.stderr.count("\n") == 1, refused.stderr


def test_the_recording_of_a_decentralized_run_holds_the_shares_and_verifies(tmp_path):
    mcap = tmp_path / "r.mcap"
    s = launch(tmp_path, "rec", "--mode", "decentralized", "--policy", "belief-greedy", "--episodes", "2",
               "--seed", str(SEED + 20), "--record", str(mcap))
    assert s["recording"]["ok"]
    shares = read_recording(mcap).by_kind("share")
    assert {m.body["rover"] for _, m in shares} == {0, 1}
    r = run_cli("replay", str(mcap), "--verify", timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_each_rovers_belief_is_its_own_foxglove_channel_and_true_to_the_map(tmp_path):
    """On board, each rover shows what it knows of the map (`rover/<i>/belief`, at most every half second and at
    the end): the recording holds it on the wire and as `/belief/rover<i>` grids, every cell it says it has seen
    is the map's, and it has seen more than its own first window."""
    import numpy as np

    from radio.foxglove_channels import BELIEF
    from worldsim.knowledge import UNSEEN

    mcap = tmp_path / "r.mcap"
    s = launch(tmp_path, "belief", "--mode", "decentralized", "--policy", "belief-greedy", "--episodes", "1",
               "--seed", str(SEED + 30), "--delay", "5ms", "--record", str(mcap))
    assert s["success_rate"] == 1.0 and s["recording"]["ok"]
    rec = read_recording(mcap)
    maps = rec.by_kind("map")  # the episode's, and its copies re-sent to a rover that asked for its start
    assert len({m.body["hash"] for _, m in maps}) == 1
    m = maps[0][1]
    truth = np.frombuffer(m.body["grid"], np.int8).reshape(m.body["height"], m.body["width"])
    beliefs = rec.by_kind("belief")
    assert {b.body["rover"] for _, b in beliefs} == {0, 1}
    for _, b in beliefs:
        known = np.frombuffer(b.body["grid"], np.uint8).reshape(truth.shape)
        seen = known != UNSEEN
        assert (known[seen] == truth[seen]).all()
    assert max(int((np.frombuffer(b.body["grid"], np.uint8) != UNSEEN).sum()) for _, b in beliefs) > 81
    topics = {rec.topic(msg) for msg in rec.messages}
    assert {BELIEF.format(i=0), BELIEF.format(i=1)} <= topics


@pytest.mark.parametrize("name", ["rainbow-e2e", "rainbow"])
def test_observe_keeps_the_memory_a_rovers_own_turns_read(name):
    """A rover's instance that observes the other rover's turns (no forward pass) and acts on its own
    picks, at its own turns, the actions of an instance that acted at every decision."""
    cfg = run_config("paper")
    for seed in (SEED, SEED + 1):
        everyone, mine = load_policy(name), load_policy(name)
        world = World.from_seed(cfg, seed)
        for p in (everyone, mine):
            p.reset(cfg, None, seed)
        while not world.done:
            obs = world.observe()
            a = everyone.act(obs)
            if world.turn == 1:
                assert mine.act(obs) == a
            else:
                mine.observe(obs)
            world.step(a)


def test_a_rover_may_put_only_its_own_share_and_gets_every_share():
    puts, gets = rover_puts(1), rover_gets(1)
    assert "lunar/**/rover/1/share" in puts and not any("rover/0/share" in k or "rover/*/share" in k for k in puts)
    assert "lunar/**/rover/*/share" in gets
    keys = wire.Keys("lunar/x")
    assert keys.kind_of(keys.share(3)) == "share" and keys.link_of(keys.share(3)) == "rover/3->rovers"


class Counting:
    """A map-blind policy that records every observation it is fed and always waits."""

    name, needs_full_map = "counting", False

    def reset(self, cfg, world_map, seed: int) -> None:
        self.fed: list[int] = []

    def act(self, obs) -> int:
        self.fed.append(len(self.fed))
        return 4


def visions_of(world: World, did: int, rovers: list[int]) -> list[tuple[int, dict]]:
    m = world.map
    return [(j, {"rover": j, "episode": 0, "t": int(world.t), "turn": int(world.turn), "pos": world.positions[j].tolist(),
                 "carrying": bool(world.carrying[j]), "mine": m.mines[j].tolist(), "blender": m.blender.tolist(),
                 "vision": world.vision(j).tobytes(), "updated": rovers, "done": wire.DONE_RUNNING}) for j in rovers]


def test_a_rover_feeds_every_decision_and_counts_a_stale_one():
    """Rover 1 of 2, on the world's messages alone (no processes): it feeds its policy decisions
    0 and 1 in order, acts at its turn (decision 1) once rover 0's share is in; when a share of an
    earlier decision never comes, it decides after the share wait, counted stale with its age. A copy
    of a share taken is a duplicate; a share after its decision was fed is late."""
    cfg = preset("paper")
    world = World.from_seed(cfg, SEED)
    acts: list[tuple[int, int]] = []
    policy, counters = Counting(), Counters("rover/1")
    onboard = Onboard(1, cfg, policy, counters, lambda d, a, *rest: acts.append((d, a)), lambda line: None,
                      share_wait_s=0.05, blender_sync=True)
    onboard.start(0, SEED, 0)
    for j, body in visions_of(world, 0, [0, 1]):
        onboard.on_state(j, 0, time.time_ns(), body)
    assert policy.fed == [0] and not acts  # decision 0 is rover 0's
    old = tuple(world.positions[0].tolist())
    world.step(4)
    rovers = sorted(set(changed_rovers(world, 0, old)) | {1})
    states = dict(visions_of(world, 1, rovers))
    onboard.on_state(1, 1, time.time_ns(), states[1])  # its own vision: its turn; rover 0's share not in yet
    assert not acts
    onboard.on_state(0, 1, time.time_ns(), states[0])
    assert acts == [(1, 4)] and policy.fed == [0, 1] and counters.recv["stale_decisions"] == 0
    assert onboard.on_state(0, 1, time.time_ns(), states[0]) == "duplicate"  # re-shared on a re-sent vision
    assert counters.duplicates["share"] == 1 and counters.recv["late_shares"] == 0
    world.step(4)  # decision 2, rover 0's: none of its states reaches rover 1 in time
    late = dict(visions_of(world, 2, [0]))
    world.step(4)
    states = dict(visions_of(world, 3, [0, 1]))
    onboard.on_state(1, 3, time.time_ns(), states[1])
    deadline = time.monotonic() + 2
    while not acts[1:] and time.monotonic() < deadline:
        time.sleep(0.01)
    assert acts[1:] == [(3, 4)] and policy.fed == [0, 1, 2, 3]
    assert counters.recv["stale_decisions"] == 1 and counters.recv["stale_age:2"] == 1
    assert onboard.on_state(0, 2, time.time_ns(), late[0]) == "late" and counters.recv["late_shares"] == 1


def test_a_re_sent_vision_is_shared_again_at_most_reshares_times_per_decision():
    """A rover agent on board (a real session) shares its changed state once, and again on each re-sent vision
    of that decision up to RESHARES times: once alone left a share lost twice a stale decision; every time
    multiplied a slow turn's re-sends by the fleet. A rover that comes back resets that count: the re-shares
    spent while it was down reached nobody."""
    from rover_agent.agent import RESHARES, RoverAgent
    from tests.fleet_helpers import free_port, fresh_run
    from tests.test_retention import node
    from worldsim.run import limits_of
    cfg = preset("paper")
    port, prefix = free_port(), f"lunar/{fresh_run()}"
    hub = node(prefix, "world", port)
    agent = RoverAgent(node(prefix, "rover/0", port), 0, limits_of(cfg), [], 0.5)
    try:
        onboard = Onboard(0, cfg, Counting(), agent.counters, lambda *a: None, lambda line: None, share_wait_s=5.0,
                          blender_sync=True)
        onboard.start(0, SEED, 0)
        agent.decide_on_board(onboard)
        world = World.from_seed(cfg, SEED)
        body = dict(visions_of(world, 1, [0, 1]))[0]
        body["turn"] = 1  # rover 1's decision: rover 0 only shares
        for k in range(RESHARES + 3):
            vision = wire.encode("vision", 1, {**body, "try": k}, "world")
            assert agent.on_inbox(agent.keys.vision(0), vision) == ("reported" if k == 0 else "duplicate")
        assert agent.counters.sent[agent.share_key] == 1 + RESHARES
        agent._on_presence("rover/1", True)
        agent._on_presence("rover/1", True)  # rover 1 restarted: it heard none of those re-shares
        assert agent.counters.sent["resync:share"] == 1
        vision = wire.encode("vision", 1, {**body, "try": RESHARES + 3}, "world")
        assert agent.on_inbox(agent.keys.vision(0), vision) == "duplicate"
        assert agent.counters.sent[agent.share_key] == 2 + RESHARES, "a re-sent vision after a restart not re-shared"
        agent.on_inbox(agent.keys.vision(0), wire.encode("vision", 2, {**body, "try": 0}, "world"))
        assert agent.counters.sent[agent.share_key] == 3 + RESHARES  # the next decision's share goes out
    finally:
        agent.node.close()
        hub.close()


def test_a_round_plan_is_made_once_by_the_rover_whose_turn_starts_it():
    """rainbow-fleet with its shield (4 rovers), 4 on-board rovers on the world's messages alone (no
    processes): the rover whose turn starts a round plans it and sends the plan; the three others take it
    instead of running the network and the shield, and every rover's turn still plays the centralized action.
    A rover whose plan is lost makes it itself at its turn, after the share wait (counted stale), the same."""
    cfg, seed = run_config("paper", 4), SEED
    central = load_policy("rainbow-fleet")
    central.reset(cfg, None, seed)
    world = World.from_seed(cfg, seed)
    inbox: list[tuple] = []  # (what, to, args): the messages between the rovers, delivered in order
    acts: list[tuple[int, int]] = []
    made = [0] * cfg.n_rovers
    rovers = []
    for i in range(cfg.n_rovers):
        policy = load_policy("rainbow-fleet")
        q_values = policy.q_values
        policy.q_values = lambda x, i=i, q=q_values: (made.__setitem__(i, made[i] + 1), q(x))[1]
        send_plan = lambda d, body, i=i: inbox.extend(("plan", j, (i, d, body)) for j in range(cfg.n_rovers) if j != i)
        rovers.append(Onboard(i, cfg, policy, Counters(f"rover/{i}"), lambda d, a, *rest: acts.append((d, a)),
                              pytest.fail, share_wait_s=0.05, blender_sync=True, send_plan=send_plan))
    for r in rovers:
        r.start(0, seed, 0)
    updated, expected = list(range(cfg.n_rovers)), []
    for d in range(6 * cfg.n_rovers):
        turn = int(world.turn)
        for j, body in visions_of(world, d, sorted(set(updated) | {turn})):
            body["updated"] = updated
            inbox.append(("state", j, (j, d, body)))  # its own vision
            if j in updated:
                inbox.extend(("state", k, (j, d, body)) for k in range(cfg.n_rovers) if k != j)  # its share
        while inbox:
            what, to, (j, did, body) = inbox.pop(0)
            if (what, to, did) == ("plan", 2, 3 * cfg.n_rovers):
                continue  # lost
            if what == "state":
                rovers[to].on_state(j, did, time.time_ns(), body)
            else:
                rovers[to].on_plan(j, did, body)
        expected.append(central.act(world.observe()))
        deadline = time.monotonic() + 5
        while acts[-1][0] != d and time.monotonic() < deadline:  # (rover 2 past its share wait)
            time.sleep(0.01)
        assert acts[-1] == (d, expected[-1]), d
        old = tuple(world.positions[turn].tolist())
        world.step(expected[-1])
        updated = changed_rovers(world, turn, old)
    assert made[0] >= 6 and made[1] == made[3] == 0 and made[2] > 0  # rover 0's turn starts every round here
    assert [r.counters.recv["stale_decisions"] for r in rovers] == [0, 0, 1, 0]


@pytest.mark.parametrize("victim", ["--rover 1 ", "coordinator.coordinator"])
def test_kill9_on_board_the_run_goes_on_with_the_same_actions(tmp_path, victim):
    """kill -9 of a rover (it comes back, is sent the episode's start again, resets its policy and
    learns the fleet from the others' re-shares) or of the coordinator, with --restart-on-crash: a
    memoryless policy plays the undisturbed episodes, nothing applied twice, the recording verifies."""
    s, out = _kill_mid_run(tmp_path, victim, ("--mode", "decentralized", "--policy", "window-planner"))
    policy, cfg = load_policy("window-planner"), run_config("paper")
    ref = [run_episode(policy, cfg, s, blender_sync=True) for s in range(1000, 1006)]
    assert [ep["actions"] for ep in s["episodes"]] == [r["actions"] for r in ref]
    assert sum(s["processes"]["restarts"].values()) == 1 and s["protocol"]["double_applied"] == 0
    _recording_is_whole(s, tmp_path / "r.mcap")


def test_under_secure_the_fleet_decides_on_board_with_the_same_actions(tmp_path):
    """Mutual TLS and the generated ACL: each rover may put its own share and is sent every other's."""
    certs = tmp_path / "certs"
    r = run_cli("certs", str(certs), "--rovers", "2", timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    s = launch(tmp_path, "secure", "--mode", "decentralized", "--policy", "rainbow-e2e", "--episodes", "1",
               "--seed", str(SEED), "--secure", str(certs))
    ref = run_episode(load_policy("rainbow-e2e"), run_config("paper"), SEED, blender_sync=True)
    assert s["episodes"][0]["actions"] == ref["actions"] and not s["protocol"]["forged"] and not s["dropped"]

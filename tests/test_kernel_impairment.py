"""Kernel-level impairment (radio.kernel_links; lunarfleet.netns runs the fleet): the fleet in network namespaces, each process behind
its own veth link, with the kernel dropping and delaying its packets. The delay must show up in
the response time the world measures (four impaired hops per decision) and loss in the counters
(the kernel's drops, TCP's retransmissions, the fleet's re-sends and duplicates) while the
episode still succeeds. Skipped, naming what is missing, where namespaces or the packet filter
are not permitted (not root, no `ip netns`, no iptables/nft, no NFQUEUE or netem)."""
from __future__ import annotations

import argparse
import struct
import subprocess

import pytest

from lunarfleet import netns as netns_cmd
from radio import kernel_links as netns
from tests.fleet_helpers import load_json, run_cli

DELAY_MS = 10.0
LOSS = 0.05


@pytest.fixture(scope="module")
def kernel() -> dict:
    info = netns.probe(check_netem=True)
    if info["missing"]:
        pytest.skip("kernel impairment not permitted here: " + "; ".join(info["missing"]))
    return info


def _leftover(summary: dict) -> list[str]:
    ours = {v["netns"] for v in summary["netns"]["links"].values()}
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
    return sorted(ours & set(listed))


def _run(**kw) -> dict:
    s = netns_cmd.run_fleet(netns_cmd.RunOptions(policy="bfs", preset="paper", episodes=1, seed=1000, timeout_s=60, **kw))
    assert _leftover(s) == [], "namespaces left behind"
    return s


def test_kernel_delay_and_loss_reach_the_fleet(kernel):
    base = _run()
    assert base["success_rate"] == 1.0
    assert base["netns"]["totals"]["loss_dropped"] == 0
    # every link is a namespace link: the world talks to every other member over the bridge
    assert all(m["counters"]["egress_packets"] > 0 for m in base["netns"]["links"].values())

    slow = _run(delay_ms=DELAY_MS)
    assert slow["success_rate"] == 1.0
    grew_ms = (slow["response_us"]["p50"] - base["response_us"]["p50"]) / 1e3
    want_ms = netns_cmd.HOPS_PER_DECISION * DELAY_MS
    assert grew_ms >= 0.9 * want_ms, f"response p50 grew by {grew_ms:.1f} ms, expected ~{want_ms:.0f} ms"
    assert grew_ms < 3 * want_ms, f"response p50 grew by {grew_ms:.1f} ms, far more than the {want_ms:.0f} ms added"
    if slow["netns"]["delay_via"] == "nfqueue":
        assert all(m["counters"].get("delayed_packets", 0) > 0 for m in slow["netns"]["links"].values())

    lossy = _run(loss=LOSS)
    assert lossy["success_rate"] == 1.0, "the episode must finish over 5 % loss"
    if "protocol" in lossy:  # the fleet's own accounting, where it keeps one: never an action applied twice
        assert lossy["protocol"].get("double_applied", 0) == 0
    links = lossy["netns"]["links"].values()
    dropped = sum(m["counters"]["loss_dropped"] for m in links)
    sent = sum(m["counters"]["egress_packets"] for m in links)
    assert dropped > 0, "the kernel dropped nothing"
    assert 0.01 < dropped / sent < 0.15, f"dropped {dropped} of {sent} packets at p={LOSS}"
    t = lossy["netns"]
    recovered = t["totals"]["tcp_retrans_segs"] + t["retransmits_total"] + t["duplicates_total"]
    assert recovered > 0, "loss left no trace in TCP's or the fleet's retransmission counters"


def test_a_fleet_over_two_hosts_joined_by_the_shipped_router_config(kernel, tmp_path):
    """docs/cluster.md's two-machine fleet, with namespaces as the machines: the world and a router
    (router.json5) on one, the rovers and the coordinator on the other, all clients (client.json5)
    of the router. The episodes must be those of the loopback fleet, and the second host must talk
    to the first only through the router."""
    split = netns_cmd.run_fleet(netns_cmd.RunOptions(policy="bfs", preset="paper", episodes=2, seed=1000,
                                                     timeout_s=90, two_hosts=True))
    assert _leftover(split) == [], "namespaces left behind"
    r = run_cli("launch", "--policy", "bfs", "--episodes", "2", "--seed", "1000", "--json", str(tmp_path / "lo.json"),
                timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    loopback = load_json(tmp_path / "lo.json")
    assert split["success_rate"] == 1.0
    assert [(e["seed"], e["metrics"], e["actions"]) for e in split["episodes"]] == \
        [(e["seed"], e["metrics"], e["actions"]) for e in loopback["episodes"]]
    assert set(split["netns"]["links"]) == {"world", "coord"}  # two hosts, not one namespace per process
    # the sockets are sampled during the run (every 0.5 s, the fullest sample of both hosts kept), so a short
    # run may show fewer than the three connections (coordinator, 2 rovers), or one closing: what every sample
    # must show is that each socket of the second host goes to the router, and none listens
    router = f"{split['netns']['links']['world']['addr']}:{netns_cmd.WORLD_PORT}"
    rover_host = [ln.split() for ln in split["netns"]["sockets"]["coord"].splitlines()[1:] if ln.strip()]
    assert rover_host and all(cols[1] != "LISTEN" and cols[5] == router for cols in rover_host), rover_host


# ---- no privileges needed: the pieces that run everywhere --------------------------------------

def test_nfnetlink_messages_round_trip():
    verdict = netns._nfq_msg(netns.NFQNL_MSG_VERDICT, 7,
                             netns._attr(netns.NFQA_VERDICT_HDR, struct.pack("!II", netns.NF_ACCEPT, 42)))
    (kind, body), = list(netns._iter_nlmsgs(verdict))
    assert kind == (netns.NFNL_SUBSYS_QUEUE << 8) | netns.NFQNL_MSG_VERDICT
    assert struct.unpack_from("!H", body, 2)[0] == 7  # res_id: the queue number, big-endian
    (akind, val), = list(netns._iter_attrs(body))
    assert akind == netns.NFQA_VERDICT_HDR and struct.unpack("!II", val) == (netns.NF_ACCEPT, 42)
    padded = netns._attr(netns.NFQA_CFG_PARAMS, struct.pack("!IB", 0, netns.NFQNL_COPY_META))
    assert len(padded) % 4 == 0 and struct.unpack_from("=H", padded)[0] == 9


def test_cli_specs_parse_and_reject():
    assert netns_cmd._parse_partition("r1@1.5+2") == netns_cmd._parse_partition("r1@1500ms+2s") == ("r1", 1.5, 2.0)
    assert netns_cmd._parse_link("world:delay=20ms,loss=0.1") == ("world", {"delay_ms": 20.0, "loss": 0.1})
    for bad in ("r1", "r1@x+1", "r1@1+0", "r1@-1+1"):
        with pytest.raises(argparse.ArgumentTypeError):
            netns_cmd._parse_partition(bad)
    with pytest.raises(argparse.ArgumentTypeError):
        netns_cmd._parse_link("r0:bandwidth=1")
    topo = netns.Topology(3, run_id="0x000")
    assert [m.name for m in netns_cmd._members_for(["coordinator", "rover2", "world"], topo)] == ["coord", "r2", "world"]
    with pytest.raises(ValueError):
        netns_cmd._members_for(["r3"], topo)


def test_summary_counts_retransmits_per_process():
    s = {"stats": {"world": {"sent": {"retransmits:vision": 3, "k/vision": 9}},
                   "coordinator": {"sent": {"retransmits:cmd": 2, "retransmits:cmd-on-report": 1}},
                   "rover/0": {"sent": {"k/obs": 4}}}}
    assert netns_cmd.count_retransmits(s) == {"world": 3, "coordinator": 3}

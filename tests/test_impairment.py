"""Link impairment and the retransmission timeout, without processes: the seeded fates,
their statistics, and the settings' errors."""
from __future__ import annotations

import re
import statistics
import time

import pytest

from lunarfleet.launcher import configure_parser, impairment_from_args
from radio import wire
from radio.impairment import (DelayLine, ImpairedPublisher, ImpairmentConfig, ImpairmentError, LinkChannel, LinkSpec,
                              Outage, parse_duration, parse_link_override, parse_outage)
from radio.reliability import ECHO_GAP_S, Echo, RtoEstimator

N = 20000


def fates(spec: LinkSpec, n: int = N, seed: int = 1, link: str = "world->rover/0"):
    ch = LinkChannel(spec, seed, link)
    return [ch.fate() for _ in range(n)]


def test_the_same_seed_and_link_give_the_same_fates_and_others_differ():
    spec = LinkSpec(delay_s=0.02, jitter_s=0.005, loss=0.1, duplicate=0.05, reorder=0.05)
    assert fates(spec, 500) == fates(spec, 500)
    assert fates(spec, 500) != fates(spec, 500, link="world->rover/1")
    assert fates(spec, 500) != fates(spec, 500, seed=2)


def test_independent_loss_rate_is_the_setting():
    lost = sum(what == "lost" for _, what in fates(LinkSpec(loss=0.1)))
    assert abs(lost / N - 0.1) < 4 * (0.1 * 0.9 / N) ** 0.5  # 4 sigma


def test_gilbert_elliott_mean_loss_and_bursts():
    spec = LinkSpec(burst_p=0.02, burst_r=0.25, burst_loss=1.0)
    seq = [what == "lost" for _, what in fates(spec, 100000)]
    assert abs(sum(seq) / len(seq) - spec.mean_loss) < 0.012
    runs, k = [], 0
    for x in seq + [False]:
        if x:
            k += 1
        elif k:
            runs.append(k)
            k = 0
    assert abs(statistics.mean(runs) - 1 / spec.burst_r) < 0.4  # bursts last 1/r messages on average
    independent = [what == "lost" for _, what in fates(LinkSpec(loss=spec.mean_loss), 100000)]
    pairs = lambda s: sum(a and b for a, b in zip(s, s[1:])) / max(sum(s), 1)  # noqa: E731
    assert pairs(seq) > 3 * pairs(independent)  # a loss follows a loss far more often than at random


def test_jitter_distributions():
    uni = [d[0] for d, what in fates(LinkSpec(delay_s=0.02, jitter_s=0.005)) if what == "ok"]
    assert 0.015 <= min(uni) and max(uni) <= 0.025 and abs(statistics.mean(uni) - 0.02) < 2e-4
    norm = [d[0] for d, what in fates(LinkSpec(delay_s=0.02, jitter_s=0.005, jitter_dist="normal"))]
    assert abs(statistics.mean(norm) - 0.02) < 3e-4 and abs(statistics.stdev(norm) - 0.005) < 3e-4
    assert min(norm) >= 0.0


def test_duplication_and_reordering():
    out = fates(LinkSpec(delay_s=0.01, duplicate=0.1, reorder=0.1, reorder_s=0.02))
    dup = [d for d, what in out if what == "duplicated"]
    reo = [d for d, what in out if what == "reordered"]
    assert all(len(d) == 2 for d in dup) and abs(len(dup) / N - 0.09) < 0.01  # duplicated unless reordered first
    assert all(d == [pytest.approx(0.03)] for d in reo) and abs(len(reo) / N - 0.1) < 0.01


def test_no_setting_no_effect():
    assert not LinkSpec().active and not ImpairmentConfig().active
    assert {what for _, what in fates(LinkSpec(), 100)} == {"ok"}


def test_per_link_overrides_layer_default_kind_rover():
    cfg = ImpairmentConfig.parse({"delay": "20ms", "loss": 0.1},
                                 {"coordinator->rover": {"loss": 0.2}, "coordinator->rover/1": {"delay": "50ms"}}, seed=3)
    assert cfg.spec("world->rover/0") == LinkSpec(delay_s=0.02, loss=0.1)
    assert cfg.spec("coordinator->rover/0") == LinkSpec(delay_s=0.02, loss=0.2)
    assert cfg.spec("coordinator->rover/1") == LinkSpec(delay_s=0.05, loss=0.2)
    assert ImpairmentConfig.from_json(cfg.to_json()) == cfg


def test_keys_name_their_links():
    k = wire.Keys("lunar/x")
    assert [k.link_of(k.vision(1)), k.link_of(k.obs(1)), k.link_of(k.cmd(0)), k.link_of(k.act(2))] == \
        ["world->rover/1", "rover/1->coordinator", "coordinator->rover/0", "rover/2->world"]
    assert k.link_of(k.control) is None and k.link_of(k.event) is None  # the control plane is never impaired


@pytest.mark.parametrize("text, seconds", [("20ms", 0.02), ("1.5s", 1.5), ("300us", 3e-4), ("7", 0.007), (5, 0.005)])
def test_durations(text, seconds):
    assert parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize("bad, words", [
    ({"loss": 1.5}, "loss=1.5 is not a probability"),
    ({"delay": "20 parsecs"}, "not a duration"),
    ({"delay": "-5ms"}, "not a duration"),
    ({"jitter_dist": "cauchy"}, "jitter_dist 'cauchy'"),
    ({"burst": "0.1"}, "expected 'p,r' or 'p,r,h'"),
    ({"burst": "0.1,0"}, "burst_r must be > 0"),
    ({"latency": "5ms"}, "unknown setting 'latency'"),
])
def test_bad_settings_are_refused_by_name(bad, words):
    with pytest.raises(ImpairmentError, match=words):
        ImpairmentConfig.parse(bad)


def test_link_override_syntax():
    assert parse_link_override("rover/1->world:loss=0.2,burst=0.05,0.5,delay=5ms") == \
        ("rover/1->world", {"loss": "0.2", "burst": "0.05,0.5", "delay": "5ms"})
    for bad in ("rover->moon:loss=0.1", "rover->world", "world->rover:loss"):
        with pytest.raises(ImpairmentError):
            ImpairmentConfig.parse(links=dict([parse_link_override(bad)]))


def test_launch_flags_and_file_make_one_config(tmp_path):
    import argparse
    f = tmp_path / "imp.json5"
    f.write_text('{seed: 9, default: {delay: "5ms", loss: 0.01}, links: {"rover->world": {loss: 0.3}}}')
    p = argparse.ArgumentParser()
    configure_parser(p)
    args = p.parse_args(["--impair", str(f), "--delay", "20ms", "--burst", "0.01,0.5", "--link",
                         "coordinator->rover/1:reorder=0.1"])
    cfg = impairment_from_args(args)
    assert cfg.seed == 9 and cfg.default.delay_s == 0.02 and cfg.default.loss == 0.01 and cfg.default.burst_p == 0.01
    assert cfg.spec("rover/0->world").loss == 0.3 and cfg.spec("coordinator->rover/1").reorder == 0.1
    f.write_text('{default: {delay: "5ms"}, linkz: {}}')
    with pytest.raises(ImpairmentError, match="expected keys seed, default, links"):
        impairment_from_args(p.parse_args(["--impair", str(f)]))


def test_rto_follows_the_median_round_trip_and_backs_off():
    rto = RtoEstimator(0.2, 0.05, 1.0)
    assert rto.rto == 0.2
    for _ in range(20):
        rto.sample(0.08)
    assert rto.rto == pytest.approx(0.12)
    for _ in range(5):  # a few late answers (another timer repaired a loss) do not move it
        rto.sample(0.9)
    assert rto.rto == pytest.approx(0.12)
    rto.backoff()
    assert rto.rto == pytest.approx(0.18)
    for _ in range(10):
        rto.backoff()
    assert rto.rto == 1.0
    for _ in range(40):
        rto.sample(0.001)
    assert rto.rto == 0.05  # never below min
    with pytest.raises(ValueError):
        RtoEstimator(0.01, 0.05, 1.0)


def test_launch_refuses_a_bad_impairment_at_start():
    from tests.fleet_helpers import run_cli
    r = run_cli("launch", "--loss", "2", "--episodes", "1", timeout=60)
    assert r.returncode == 2 and "argument --loss: 2 is invalid: must be <= 1" in r.stderr
    r = run_cli("launch", "--link", "rover->world:loss=1.5", timeout=60)
    assert r.returncode == 2 and "loss=1.5 is not a probability" in r.stderr
    r = run_cli("launch", "--link", "rover->moon:loss=0.1", timeout=60)
    assert r.returncode == 2 and "expected LINK:KEY=VALUE" in r.stderr


def test_a_repeat_is_answered_each_time_unless_the_run_sends_copies():
    """Without copies every repeated request is a re-send, answered again however soon it comes (its first
    answer may be the lost message); where the run sends copies, once per ECHO_GAP_S."""
    assert ImpairmentConfig.parse({"duplicate": 0.1}).duplicates()
    assert ImpairmentConfig.parse(links={"world->rover/1": {"duplicate": 0.2}}).duplicates()
    assert not ImpairmentConfig.parse({"loss": 0.1}).duplicates()
    re_sends, copies = Echo(0.0), Echo(ECHO_GAP_S)
    assert [re_sends.due(7) for _ in range(3)] == [True, True, True]
    assert [copies.due(7) for _ in range(3)] == [True, False, False] and copies.due(8)


@pytest.mark.parametrize("text, cut, spared", [
    ("coordinator->rover/0@1s+2s", ["coordinator->rover/0"], ["coordinator->rover/1", "rover/0->coordinator"]),
    ("world->*@5s+1s", ["world->rover/0", "world->rover/7"], ["rover/0->world", "coordinator->rover/0"]),
    ("*->rover/1@0+1s", ["world->rover/1", "coordinator->rover/1"], ["world->rover/0", "rover/1->world"]),
    ("rover->world@0+1s", ["rover/0->world", "rover/3->world"], ["world->rover/0"]),
    ("rover/1->*@0+1s", ["rover/1->world", "rover/1->rovers", "rover/1->coordinator"], ["rover/10->world"]),
    ("*@0+1s", ["world->rover/0", "rover/2->rovers"], []),
])
def test_an_outage_cuts_the_links_it_names_and_no_other(text, cut, spared):
    cfg = ImpairmentConfig().with_outage(parse_outage(text))
    o = cfg.outages[0]
    assert all(cfg.spec(link).outages == ((o.start_s, o.start_s + o.duration_s),) for link in cut)
    assert not any(cfg.spec(link).active for link in spared)
    assert cfg.active and ImpairmentConfig.from_json(cfg.to_json()) == cfg


def test_outage_syntax():
    assert parse_outage(" coordinator->rover/0@1s+2s") == Outage("coordinator->rover/0", 1.0, 2.0)
    assert parse_outage("world->*@500ms+1.5s") == Outage("world->*", 0.5, 1.5)
    for bad, words in (("world->*", "expected LINK@START+DURATION"), ("world->*@1s", "expected"),
                       ("rover->moon@1s+1s", "names no link"), ("coordinator->world@1s+1s", "names no link"),
                       ("world->rover/x@1s+1s", "names no link"), ("world->*@1s+0s", "DURATION must be > 0"),
                       ("world->*@-1s+1s", "negative"), ("world->*@1s+ever", "DURATION 'ever' is not a duration")):
        with pytest.raises(ImpairmentError, match=re.escape(words)):
            parse_outage(bad)


class Sink:
    def __init__(self) -> None:
        self.got: list[bytes] = []

    def put(self, data: bytes, attachment: bytes | None = None) -> None:
        self.got.append(data)


def test_an_outage_drops_in_its_window_from_the_first_message_then_the_link_recovers():
    """The clock starts at the process's first message on an impaired link; what the link is sent in the
    window is counted as the outage's, and what comes after it goes through."""
    from collections import Counter
    from tests.fleet_helpers import wait_for

    line, counts, sink = DelayLine(), Counter(), Sink()
    cfg = ImpairmentConfig().with_outage(parse_outage("world->rover/1@0+50ms"))
    pub = ImpairedPublisher(sink, LinkChannel(cfg.spec("world->rover/1"), 0, "world->rover/1"), "world->rover/1",
                            line, counts)
    pub.put(b"first")
    assert sink.got == [] and counts == {"world->rover:outage": 1}

    def delivered() -> bool:
        pub.put(b"later")
        return bool(sink.got)

    wait_for(delivered, 10, "the link to recover")
    assert sink.got == [b"later"] and counts["world->rover:ok"] == 1 and counts["world->rover:outage"] >= 1
    assert line.since_first(time.monotonic()) >= 0.05  # the process's one clock, from its first message


def test_an_impairment_file_takes_outages(tmp_path):
    f = tmp_path / "imp.json5"
    f.write_text('{outages: ["world->*@5s+1s"]}')
    assert ImpairmentConfig.load(f).outages == (Outage("world->*", 5.0, 1.0),)
    f.write_text('{outages: ["world->moon@5s+1s"]}')
    with pytest.raises(ImpairmentError, match=re.escape(f"impairment file {f}: outage 'world->moon@5s+1s': 'world->moon' "
                                                       "names no link")):
        ImpairmentConfig.load(f)

"""The processes' wait for each other counts from the last one that came up, so a fleet still gathering on a
slow machine is not stopped, and one that stopped gathering fails naming who is missing."""
from __future__ import annotations

import threading
import time

import pytest
import zenoh

from radio import wire
from radio.session import Presence, SessionError
from tests.test_trust import plain_config
from lunarfleet.fleet import free_port


@pytest.fixture
def session():
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as listener, zenoh.open(plain_config(port)) as joiner:
        yield listener, joiner


def _come_up(session: zenoh.Session, keys: wire.Keys, roles: list[str], every_s: float, tokens: list) -> None:
    for role in roles:
        time.sleep(every_s)
        tokens.append(session.liveliness().declare_token(keys.alive(role)))


def test_a_fleet_that_keeps_coming_up_is_waited_for_beyond_the_timeout(session):
    listener, joiner = session
    keys = wire.Keys("lunar/presence-test")
    presence, tokens = Presence(listener, keys), []
    roles = [f"rover{i}" for i in range(6)]
    t = threading.Thread(target=_come_up, args=(joiner, keys, roles, 0.4, tokens))
    t0 = time.monotonic()
    t.start()
    presence.wait_for(roles, timeout=1.5, who="world")  # 6 x 0.4 s = 2.4 s in all, never 1.5 s without progress
    t.join()
    assert time.monotonic() - t0 > 1.5 and set(roles) <= presence.alive


def test_a_fleet_that_stops_coming_up_fails_naming_the_missing(session):
    listener, joiner = session
    keys = wire.Keys("lunar/presence-test2")
    presence, tokens = Presence(listener, keys), []
    _come_up(joiner, keys, ["rover0"], 0.0, tokens)
    t0 = time.monotonic()
    with pytest.raises(SessionError, match=r"since the last process came up .*for rover1"):
        presence.wait_for(["rover0", "rover1"], timeout=1.0, who="world")
    assert 0.9 < time.monotonic() - t0 < 5.0

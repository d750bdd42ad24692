"""A re-send timer that learns from every answer: the answer names the send it answers, so a late
answer to the first send after a re-send went out is a sample (not dropped by Karn's rule) and backs
the timer off at once; an answer naming no send keeps Karn's rule."""
from __future__ import annotations

import time

from radio.reliability import Resender, RtoEstimator
from radio.wire import Counters
from tests.fleet_helpers import wait_for


def test_a_late_answer_to_the_first_send_backs_the_timer_off_to_it():
    counters, sends = Counters("test"), []
    r = Resender(counters, "cmd", initial_s=0.02, min_s=0.01, max_s=2.0)
    r.arm(1, sends.append)
    wait_for(lambda: sends, 5, "a re-send")
    time.sleep(0.05)
    rtt = r.answered(1, echo=0)  # the first send's answer, after the re-send: spurious
    assert sends[0] == 1 and rtt is not None and rtt >= 0.05
    assert counters.sent["spurious:cmd"] == 1 and r.rto.rto >= 1.5 * rtt


def test_an_answer_to_the_re_send_is_a_sample_and_one_naming_none_is_not():
    counters, sends = Counters("test"), []
    r = Resender(counters, "vision", initial_s=0.02, min_s=0.01, max_s=2.0)
    r.arm(1, sends.append)
    wait_for(lambda: sends, 5, "a re-send")
    assert r.answered(1, echo=sends[-1]) is not None and not counters.sent["spurious:vision"]
    r.arm(2, sends.append)
    wait_for(lambda: len(sends) >= 2, 5, "a re-send")
    assert r.answered(2) is None  # re-sent, and the answer does not say which: ambiguous


def test_the_floor_a_spurious_re_send_raised_decays_with_the_samples_after_it():
    est = RtoEstimator(0.05, 0.005, 2.0)
    for _ in range(10):
        est.sample(0.01)
    est.spurious(0.2)
    assert est.rto >= 0.3
    for _ in range(60):
        est.sample(0.01)
    assert est.rto < 0.1

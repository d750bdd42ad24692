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
    r.hold(True)  # no further re-send between reading the latest and answering it (a loaded machine)
    assert r.answered(1, echo=r.tries) is not None and not counters.sent["spurious:vision"]
    r.hold(False)
    before = len(sends)  # the first request may have been re-sent more than once on a loaded machine
    r.arm(2, sends.append)
    wait_for(lambda: 2 in sends[before:], 5, "a re-send of the second request")
    assert r.answered(2) is None  # re-sent, and the answer does not say which: ambiguous


def test_the_floor_a_spurious_re_send_raised_outlasts_the_samples_after_it_and_a_repair_halves_it():
    est = RtoEstimator(0.05, 0.005, 2.0)
    for _ in range(10):
        est.sample(0.01)
    est.spurious(0.2)
    assert est.rto >= 0.3
    for _ in range(60):
        est.sample(0.01)
    assert est.rto >= 0.28  # a busy machine's tail comes back within hundreds of decisions: so does the floor
    est.repaired(0.01)  # a re-send answered, not the send before it: a real loss, waiting less pays
    est.repaired(0.01)
    assert est.rto < 0.1


def test_a_re_send_the_caller_makes_is_numbered_and_its_answer_is_no_late_one():
    """The coordinator re-sends its command when the rover reports again (the world re-sent its vision):
    that send may be the one that repairs a lost act, so it is numbered, and its answer is not taken for
    a late answer to the first send."""
    counters = Counters("test")
    r = Resender(counters, "cmd", initial_s=1.0, min_s=0.5, max_s=2.0)
    r.arm(1, lambda k: None)
    assert r.resend_number(2) is None and r.resend_number(1) == 1 and r.tries == 1
    assert r.answered(1, echo=1) is not None
    assert not counters.sent["spurious:cmd"] and r.rto.floor == 0


def test_a_late_answer_that_waited_on_another_senders_repair_neither_backs_off_nor_samples():
    """Under loss the world's visions are late when the coordinator repaired a lost command (and its
    command's answer when the world repaired a lost vision): the answer names that repair, and the
    timer does not take another timer's timeout for this machine's speed."""
    counters, sends = Counters("test"), []
    r = Resender(counters, "vision", initial_s=0.02, min_s=0.01, max_s=2.0)
    r.arm(1, sends.append)
    wait_for(lambda: sends, 5, "a re-send")
    assert r.answered(1, echo=0, repaired=True) is None
    assert not counters.sent["spurious:vision"] and r.rto.floor == 0 and not r.rto.samples


def test_a_rovers_re_sent_report_answered_by_the_first_command_backs_its_timer_off():
    """The rover re-sends its report while its command does not come; the command's first send (try 0)
    answers the first report, so after a re-send it says the re-send was spurious (a busy machine)."""
    counters, sends = Counters("test"), []
    r = Resender(counters, "obs", initial_s=0.02, min_s=0.01, max_s=2.0)
    r.arm(1, sends.append)
    wait_for(lambda: sends, 5, "a re-send")
    assert r.answered(1, 0) is not None and counters.sent["spurious:obs"] == 1

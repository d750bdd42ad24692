"""Retransmission for the decision protocol: one outstanding request per sender, re-sent
on a timeout until it is answered.

Every send of a request is numbered (0 the first, k the k-th re-send) and the answer names the
send it answers (as TCP's timestamps do: `radio.wire`'s `try`, echoed down the loop), so an
answer to the first send that comes after a re-send went out is still a round-trip sample, not
one Karn's rule must drop: the timer learns the heavy tail of a busy machine, not only its fast
answers. Such an answer also says the re-send was spurious (it was not answered sooner than the
original), and the timer backs off to it at once (`RtoEstimator.spurious`); the floor that sets
decays slowly with the samples that follow (a busy machine's tail comes back), and halves when a
re-send is what got answered (a real loss: there, patience only delays the repair). An answer late
because another sender's re-send repaired a loss further down the loop says so (`repaired`) and
teaches nothing: under loss such answers had each timer back off to the other's timeout, a spiral
(`benchmarks/bench_resends.py`). Requests whose answers name no send keep Karn's rule.

The decision loop is stop-and-wait (decision d+1 cannot start before d is applied), so
each sender has at most one request in flight: the world its visions of the pending
decision, the coordinator its command, the rover its report while it waits for a
command. The timeout is 1.5x the median round trip of the last answered requests
that were never re-sent (Karn's rule), clamped to [min_s, max_s]: quick on loopback,
patient over a 20 ms link. Not TCP's srtt + 4·rttvar (RFC 6298), because here a clean
request's answer can still be late — another sender's timer repaired a loss further
down the loop — and those samples made rttvar, hence the timeout, balloon to a second;
the median ignores them while they are fewer than half. Each timeout backs off 1.5x, not
2x: a radio link loses messages at random, not from congestion.

A receiver answers a repeated request again (a re-sent vision with a report, a re-sent
command with its act) because its first answer may have been lost. In a run that sends copies
of a message (`--copies`, duplicating links) it answers at most once per `ECHO_GAP_S`: copies
arrive within a few ms of each other, and answering every copy would multiply the traffic at
each hop. Without copies every repeat is a re-send and is answered: a gap there would leave a
re-send inside it unanswered, and its loss unrepaired, until the sender's timer (5 ms at the
least) had backed off past the gap.
"""
from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from .wire import Counters

log = logging.getLogger("lunarfleet.reliability")
ECHO_GAP_S = 0.02  # copies of one message arrive closer together than this


class Echo:
    """Answers a repeated request at most once per `gap_s` (per request tag): ECHO_GAP_S where the
    run sends copies (`Node.echo_gap_s`), 0 where every repeat is a re-send."""

    def __init__(self, gap_s: float = ECHO_GAP_S) -> None:
        self.gap_s = gap_s
        self._tag: Any = None
        self._at = 0.0

    def due(self, tag: Any) -> bool:
        now = time.monotonic()
        if tag == self._tag and now - self._at < self.gap_s:
            return False
        self._tag, self._at = tag, now
        return True


class RtoEstimator:
    """Retransmission timeout: 1.5x the median of the recent round trips, at least 1.5x the floor
    that spurious re-sends raised, backed off 1.5x per timeout until the next sample. A sample is
    only kept: the median is taken when the timeout is next read (arming the next request, after
    its put), not on the answer's critical path."""

    WINDOW = 31
    # The floor is the busy machine's tail, which the median of 31 does not see: it must outlast the
    # gaps between tail events (halving in ~700 samples, a re-send's floor covers ~400 decisions:
    # at 0.97 a busy machine's clean links re-sent 13-15% of decisions, at 0.999 about 2%). A lost
    # request repaired by its re-send halves it: there, waiting longer only delays the repair
    # (at 0.999 alone, 10% loss ran at a third of the speed).
    FLOOR_DECAY = 0.999  # per sample
    FLOOR_ON_REPAIR = 0.5

    def __init__(self, initial_s: float, min_s: float, max_s: float, backoff: float = 1.5):
        if not 0 < min_s <= initial_s <= max_s:
            raise ValueError(f"retransmission timeouts must satisfy 0 < min ({min_s}) <= initial ({initial_s}) "
                             f"<= max ({max_s})")
        self.min_s, self.max_s, self.factor = min_s, max_s, backoff
        self.samples: deque[float] = deque(maxlen=self.WINDOW)
        self._rto, self._fresh = initial_s, True
        self.floor = 0.0  # the round trip of the last answer a re-send did not beat, decaying

    @property
    def rto(self) -> float:
        if not self._fresh:
            est = 1.5 * max(statistics.median(self.samples), self.floor)
            self._rto, self._fresh = min(self.max_s, max(self.min_s, est)), True
        return self._rto

    def sample(self, rtt: float) -> None:
        self.samples.append(rtt)
        self.floor *= self.FLOOR_DECAY
        self._fresh = False

    def spurious(self, rtt: float) -> None:
        """An earlier send was answered after a re-send went out, `rtt` after it: the timeout was too
        short for this machine now; back off to it at once (the median alone would wait for half the
        window to be that slow)."""
        self.samples.append(rtt)
        self.floor = max(self.floor, rtt)
        self._fresh = False

    def repaired(self, rtt: float) -> None:
        """A re-send was answered, not the sends before it: a loss, repaired; wait less for the next."""
        self.samples.append(rtt)
        self.floor *= self.FLOOR_ON_REPAIR
        self._fresh = False

    def backoff(self) -> None:
        self._rto = min(self.max_s, self.rto * self.factor)


class Resender:
    """Re-sends the one outstanding request until `answered` (or `clear`) is called.

    `arm(tag, send)` records a request that was just sent (send 0); a background thread calls
    `send(k)` for its k-th re-send each time the timeout passes, counting `retransmits:<name>` in
    the counters; `answered(tag, echo)` takes the send the answer names (`spurious:<name>` counts
    answers to a send older than the latest). `hold(True)` pauses it (nobody to answer: a peer's
    liveliness is gone) without forgetting the request; `hold(False)` re-sends at once.

    The hot path never wakes the thread: idle, it looks every `min_s / 2`, sooner than any
    armed deadline, so `arm` and `answered` only take the lock (a wake-up per decision cost
    each hop a thread switch and a GIL hand-over: benchmarks/bench_fleet.py).
    """

    def __init__(self, counters: Counters, name: str, initial_s: float = 0.2, min_s: float = 0.02,
                 max_s: float = 1.0):
        self.counters, self.name = counters, name
        self.rto = RtoEstimator(initial_s, min_s, max_s)
        self._cond = threading.Condition()
        self._tag: Any = None
        self._send: Callable[[int], None] | None = None
        self._sent_at: list[float] = []  # when each send of the outstanding request went out
        self._deadline = 0.0
        self._tries = 0
        self._held = False
        self._wake_at = float("inf")  # when the thread will look next
        self.poll_s = min_s / 2  # an idle thread looks this often: arming needs no wake-up
        threading.Thread(target=self._run, name=f"resend-{name}", daemon=True).start()

    @property
    def tries(self) -> int:
        """The number of the latest send of the outstanding request (0: not re-sent)."""
        return self._tries

    def arm(self, tag: Any, send: Callable[[int], None]) -> None:
        with self._cond:
            self._tag, self._send, self._tries = tag, send, 0
            self._sent_at = [time.monotonic()]
            self._deadline = self._sent_at[0] + self.rto.rto
            if self._deadline < self._wake_at:  # rare: an idle thread looks again within poll_s < min_s,
                self._cond.notify()  # so the hot path never switches threads to arm a request

    def answered(self, tag: Any, echo: int | None = None, repaired: bool = False) -> float | None:
        """The request `tag` was answered, by an answer to its send number `echo` (None: the answer
        does not say): stop re-sending; its round trip in s (None if tag is not outstanding, or if the
        answer names no send and the request was re-sent, so the sample would be ambiguous).
        `repaired`: the answer came through another sender's re-send further down the loop (a loss
        repaired there), so a late answer to an earlier send says nothing of this machine's speed:
        it is no spurious re-send and no sample (under loss such answers raised the floor to the other
        timer's timeout, and each timer's to the other's)."""
        with self._cond:
            if self._send is None or self._tag != tag:
                return None
            self._send = None
            if echo is None or not 0 <= echo < len(self._sent_at):
                echo = 0 if self._tries == 0 else None  # Karn's rule
            if echo is None:
                return None
            rtt = time.monotonic() - self._sent_at[echo]
            if echo < self._tries and repaired:
                return None
            if echo < self._tries:
                self.rto.spurious(rtt)
                self.counters.sent[f"spurious:{self.name}"] += 1
            elif echo > 0:
                self.rto.repaired(rtt)
            else:
                self.rto.sample(rtt)
            return rtt

    def resend_number(self, tag: Any) -> int | None:
        """A re-send of the outstanding request `tag` that the caller makes itself (a peer asked again),
        numbered as the next send, so that the answer it brings is a sample of its own and not a late
        answer to an earlier send; None if `tag` is not outstanding."""
        with self._cond:
            if self._send is None or self._tag != tag:
                return None
            self._tries += 1
            self._sent_at.append(time.monotonic())
            return self._tries

    def clear(self) -> None:
        with self._cond:
            self._send = None

    def hold(self, held: bool) -> None:
        with self._cond:
            if held == self._held:
                return  # the coordinator confirms it every decision: no thread switch for that
            if not held and self._send is not None:
                self._deadline = time.monotonic()  # the peer is back: re-send now
            self._held = held
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while self._send is None or self._held or time.monotonic() < self._deadline:
                    idle = self._send is None or self._held
                    now = time.monotonic()
                    self._wake_at = now + self.poll_s if idle else self._deadline
                    self._cond.wait(self._wake_at - now if idle else max(self._deadline - now, 0))
                self._wake_at = float("inf")
                send, tag = self._send, self._tag
                self._tries += 1
                tries = self._tries
                self._sent_at.append(time.monotonic())
                self.rto.backoff()
                self._deadline = time.monotonic() + self.rto.rto
            self.counters.sent[f"retransmits:{self.name}"] += 1
            if tries == 1 or tries % 10 == 0:
                log.info("%s %s: no answer, re-sent (try %d, next timeout %.0f ms)", self.name, tag, tries,
                         self.rto.rto * 1e3)
            try:
                send(tries)
            except Exception as e:  # noqa: BLE001 - a closing session: the process is ending
                log.debug("re-send failed: %s", e)

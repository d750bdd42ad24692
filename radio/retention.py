"""What the world keeps for the recorder: each numbered world message until the recorder says it
is on disk (`recorder/ack`), so that nothing of the world is lost to the recording.

A message can miss the recorder: it was dead, or restarted and not yet subscribed, or Zenoh dropped
it on a full queue (a put's default congestion control drops: a burst of 20,000 1.5 KiB puts lost a
quarter here). So each one is kept until acknowledged and re-sent to the recorder, as backfill:
- when a (re)started recorder asks for everything its files lack (`resend`);
- when an acknowledgement shows the recorder has newer messages and a kept one is over
  OVERLOOKED_S old (a flush is 200 ms: it was lost, not late);
- when the run ends (`drain`): its last messages have no later acknowledgement to show them lost.
Backfill goes out from its own thread on a blocking publisher: the burst re-sent at a restart must
not be dropped by the very congestion it repairs, nor block Zenoh's callback thread.
"""
from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any

from . import wire

OVERLOOKED_S = 1.0  # a kept message this much older than the recorder's newest acknowledged ones is re-sent
DRAIN_RESEND_S = 0.5  # while draining: re-send what is still kept this often (more than a recorder flush)
log = logging.getLogger("lunarfleet.retention")


class Retention:
    """The kept messages (seq -> key, bytes, when kept) and the thread that re-sends them."""

    def __init__(self, backfill_pub: Any, counters: wire.Counters, sender: str):
        self.pub, self.counters, self.sender = backfill_pub, counters, sender
        self._kept: dict[int, tuple[str, bytes, float]] = {}
        self._cond = threading.Condition()
        self._out: queue.SimpleQueue[list[tuple[int, str, bytes]]] = queue.SimpleQueue()
        threading.Thread(target=self._sender, name="backfill", daemon=True).start()

    def __len__(self) -> int:
        with self._cond:
            return len(self._kept)

    def keep(self, seq: int, key: str, data: bytes) -> None:
        with self._cond:
            self._kept[seq] = (key, data, time.monotonic())

    def resend(self, todo: list[tuple[int, str, bytes]]) -> None:
        """Keep these (a restarted world's journaled messages the recorder lacks) and re-send them."""
        now = time.monotonic()
        with self._cond:
            self._kept.update({seq: (k, d, now) for seq, k, d in todo})
        self._out.put(todo)

    def acked(self, seqs: list[int], resend: bool) -> int:
        """The recorder has `seqs` on disk: forget them; re-send what it asked for (`resend`: all the
        rest) or overlooked. Returns how many were re-sent."""
        with self._cond:
            for seq in seqs:
                self._kept.pop(seq, None)
            todo = sorted(self._kept.items()) if resend else self._overlooked(seqs)
            self._cond.notify_all()
        self._send_later(todo)
        return len(todo)

    def _send_later(self, items: list[tuple[int, tuple[str, bytes, float]]]) -> None:
        """Kept messages (seq, (key, bytes, when)) to the backfill thread."""
        if items:
            self._out.put([(seq, k, d) for seq, (k, d, _) in items])

    def _overlooked(self, acked: list[int]) -> list[tuple[int, tuple[str, bytes, float]]]:
        """Kept messages older than everything just acknowledged, and kept for OVERLOOKED_S."""
        if not acked:
            return []
        oldest, now = min(acked), time.monotonic()
        return sorted((seq, v) for seq, v in self._kept.items() if seq < oldest and now - v[2] > OVERLOOKED_S)

    def drain(self, timeout: float) -> int:
        """Wait until the recorder holds every kept message, re-sending what it lacks every
        DRAIN_RESEND_S, at most `timeout` s; returns how many it still lacks (0: the recording is whole)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._kept:
                left = deadline - time.monotonic()
                if left <= 0 or self._cond.wait_for(lambda: not self._kept, min(DRAIN_RESEND_S, left)):
                    break
                self._send_later(sorted(self._kept.items()))
            missing = len(self._kept)
        if missing:
            log.warning("the recorder still lacks %d world messages after %.1f s", missing, timeout)
        return missing

    def _sender(self) -> None:
        while True:
            for seq, k, d in self._out.get():
                self.pub.put(wire.encode("backfill", wire.NO_DECISION, {"key": k, "seq": seq, "data": d}, self.sender))
                self.counters.sent["backfill"] += 1

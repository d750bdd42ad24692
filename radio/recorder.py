"""The recorder process: every message of a run, as sent, into MCAP (SPEC §6). The file is
written by `radio.mcap_writer` and read back, whole or as a killed recorder left it, by
`radio.mcap_reader`; this module is the process around them.

One channel per key expression (topic = the key), message encoding `msgpack`, the
wire bytes untouched (bad input too: it is evidence), log time = receive time and
publish time = the sender's timestamp, a JSON Schema per message kind, and run
metadata; beside them the same run in Foxglove's schemas (`radio.foxglove_channels`:
/map, /scene, /decision, /values, /response, /events), so the file opens in the Foxglove app as it
is (`replay --verify` reads only the wire channels). Chunks are small (16 KiB) and zstd-compressed, and the open chunk is
flushed every --flush-ms, so a SIGKILL loses at most that much; SIGINT / SIGTERM
(or the coordinator's `exit`) finalise the file with its summary and index.

Nothing of the world is lost to a recorder crash: every world message carries the world's
sequence number (its Zenoh attachment, stored as the MCAP message's `sequence`); after each
flush the recorder acknowledges the numbers it has put on disk (`recorder/ack`), and the
world keeps every message until then (`radio.retention`: what the recorder overlooked is re-sent,
and the run's counters wait until it holds everything). A restarted recorder (`--resume-from` the files of
its predecessors) acknowledges what those files hold and asks for the rest, which the world
re-sends as `world/backfill`; it records each under its own key, once (duplicates by
sequence number are dropped), so the files together hold every world message once.

    python -m radio.recorder out/run.mcap -e tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh

from . import wire
from .lifecycle import RECORDING_FAILED, Shutdown, add_subcommand, main_of, run_process
from .cli_types import non_negative_int, non_negative_ms, positive_int, positive_ms
from .mcap_reader import is_world_key, read_recording
from .mcap_writer import McapSink, versions
from .session import Node, SessionError, add_zenoh_args

ROLE = "recorder"


class Recorder:
    def __init__(self, node: Node, sink: McapSink, resumed: set[int]):
        self.node, self.sink, self.keys = node, sink, node.keys
        # the default ring (RING_CAPACITY): a Zenoh ring keeps the memory of every slot it has filled, ~260 B
        # each beyond the payload, so 65,536 slots grew a long run's recorder by ~25 MiB once it had seen
        # that many messages; 8,192 are 10 s of a paper run, and what overflows the world re-sends (backfill)
        self.sub = node.subscriber(self.keys.everything)
        self.stats_pub = node.publisher(self.keys.stats(ROLE))
        self.ack_pub = node.publisher(self.keys.recorder_ack)
        self.counters = node.counters
        self._resumed = sorted(resumed)
        sink.on_flushed = self._ack
        node.presence.on_change = self._on_presence
        if "world" in node.presence.alive:  # seen before the callback was set (a second ask is harmless)
            self._on_presence("world", True)
        self.live = node.session.liveliness().declare_subscriber(self.keys.all_alive, self._liveliness, history=True)

    def _ack(self, seqs: list[int], resend: bool = False) -> None:
        body = {"seqs": seqs, "resend": resend, "high": self.sink.high}
        self.ack_pub.put(wire.encode("ack", wire.NO_DECISION, body, ROLE))
        self.counters.sent[self.keys.recorder_ack] += 1

    def _on_presence(self, role: str, alive: bool) -> None:
        """The world is up (it declared its ack subscriber before its token): acknowledge what the
        files of this recorder's predecessors hold, and ask for the rest — once the request can
        reach it (a put made before the route to the subscriber exists is lost silently), off
        Zenoh's callback thread."""
        if role == "world" and alive:
            threading.Thread(target=self._ask_for_the_rest, name="resend", daemon=True).start()

    def _ask_for_the_rest(self, wait_s: float = 5.0) -> None:
        deadline = time.monotonic() + wait_s
        while not self.ack_pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.005)
        self._ack(self._resumed, resend=True)

    def on_sample(self, key: str, data: bytes, attachment) -> None:
        """One sample: recorded under its key (a valid backfill under the key it carries)."""
        if key == self.keys.backfill:
            msg = wire.receive_from(key, data, "backfill", "world", self.counters)
            if isinstance(msg, wire.Msg):
                if is_world_key(self.keys, msg.body["key"]):
                    self.sink.write(msg.body["key"], msg.body["data"], time.time_ns(), msg.body["seq"])
                    return
                self.counters.drop(key, "not_the_world", f"backfill of a key not the world's: {msg.body['key']!r:.40}")
        self.sink.write(key, data, time.time_ns(), wire.seq_of_attachment(attachment))

    def on_control(self, key: str, data: bytes) -> bool:
        """The coordinator's control, checked as every receiver checks it: `finish` answered with
        the recorder's counters and what it wrote; True on `exit`, after which the recorder drains."""
        msg = wire.receive_from(key, data, "control", "coordinator", self.counters)
        if isinstance(msg, str):
            return False
        if msg.body["op"] == "finish":
            snap = self.counters.snapshot()
            counters = snap | {"recv": snap["recv"] | dict(self.sink.counts),
                               "duplicates": {"world": self.sink.duplicates} if self.sink.duplicates else {}}
            self.stats_pub.put(wire.finish_answer(msg, ROLE, counters))
        return msg.body["op"] == "exit"

    def _liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        body = {"key": key, "alive": sample.kind == zenoh.SampleKind.PUT}
        self.sink.write(key, wire.encode("liveliness", wire.NO_DECISION, body, ROLE), time.time_ns())

    def run(self, drain_s: float) -> None:
        """Record until SIGINT / SIGTERM, or until drain_s after the coordinator's `exit`.

        A signal interrupts only the wait for a sample, never a write nor the finalising of
        the file (a second signal is ignored: see `install_shutdown_handlers`), so the
        writer's state is whole when the file is finalised.
        """
        stop, waiting = [False], [False]

        def on_signal(signum, _frame):
            if stop[0]:
                return
            stop[0] = True
            if waiting[0]:
                raise Shutdown(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        deadline = None
        while not stop[0] and (deadline is None or time.monotonic() < deadline):
            waiting[0] = True
            if stop[0]:  # a signal between the loop's check and here: it raised nothing
                break
            try:
                sample = self.sub.recv() if deadline is None else self.sub.try_recv()
            finally:
                waiting[0] = False
            if sample is None:
                time.sleep(0.005)
                continue
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            self.on_sample(key, data, sample.attachment)
            if self.sink.failed is not None:
                return
            if key == self.keys.control and self.on_control(key, data):
                deadline = time.monotonic() + drain_s


# ---- reading, with recovery ----------------------------------------------------------------


# ---- the process ---------------------------------------------------------------------------
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("output", type=Path, help="the .mcap file to write")
    p.add_argument("--meta", default="{}", help="JSON object of run metadata to store (config, seeds, policy, ...)")
    p.add_argument("--resume-from", action="append", default=[], type=Path, metavar="FILE.mcap",
                   help="a crashed predecessor's file (repeatable): what it holds is not recorded again, the world "
                        "re-sends the rest")
    # the MCAP writer keeps an index entry (~0.3 KB) per chunk until the file closes: big chunks keep a long run's few
    p.add_argument("--chunk-kib", type=positive_int, default=256, help="chunk size before compression (KiB)")
    p.add_argument("--flush-ms", type=positive_ms, default=200.0, help="close the open chunk at least this often")
    p.add_argument("--drain-ms", type=non_negative_ms, default=500.0,
                   help="keep recording this long after the run's exit")
    p.add_argument("--nice", type=non_negative_int, default=5,
                   help="lower the recorder's CPU priority by this much: it is off the decision path and its "
                        "ring buffer lets it catch up, so on a busy machine the fleet gets the CPU first")
    add_zenoh_args(p, decision_loop=False)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    add_subcommand(sub, "record", "record every message of a run to MCAP", __doc__, configure_parser)


def run(args: argparse.Namespace) -> int:
    def work(closing: ExitStack) -> None:
        if args.nice > 0:
            os.nice(args.nice)
        try:
            extra = json.loads(args.meta)
        except json.JSONDecodeError as e:
            raise ValueError(f"--meta is not a JSON object: {e}") from None
        if not isinstance(extra, dict):
            raise ValueError("--meta must be a JSON object")
        resumed: set[int] = set()
        for prev in args.resume_from:
            if not prev.is_file():
                raise ValueError(f"--resume-from {prev}: no such file")
            resumed |= {seq for _, seq in read_recording(prev).world_seqs()}
        node = Node(args, ROLE)
        closing.callback(node.close)
        run_meta = {"prefix": node.keys.prefix, "argv": json.dumps(sys.argv), "versions": json.dumps(versions()),
                    "zenoh_config": str(node.conf), "schema_version": str(wire.SCHEMA_VERSION),
                    "started_ns": str(time.time_ns())}
        run_meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()})
        sink = McapSink(args.output, node.keys, run_meta, args.chunk_kib * 1024, args.flush_ms / 1e3, seen=resumed)
        closing.callback(sink.close)
        recorder = Recorder(node, sink, resumed)
        node.announce()
        print(f"READY {ROLE}", flush=True)
        recorder.run(args.drain_ms / 1e3)
        if sink.failed is not None:
            print(f"error: cannot write {args.output}: {sink.failed.strerror or sink.failed}", file=sys.stderr, flush=True)
            return RECORDING_FAILED

    return run_process(ROLE, args.verbose, work, errors=(SessionError, ValueError, OSError))


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m radio.recorder", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())

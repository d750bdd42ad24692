"""The recorder: every message of a run, as sent, into MCAP (SPEC §6) — and the reader
that gets back what a killed recorder left.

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

`read_recording` reads a file front to back with the mcap library's stream reader, which
needs no footer, so a killed recorder's file reads up to its last complete record: every
chunk whose CRC holds, the damaged ones counted and skipped, and how much of the file that
covers; of a finalised file it checks the data section's and the summary's CRCs too.

    python -m radio.recorder out/run.mcap -e tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import io
import json
import logging
import os
import platform
import signal
import sys
import threading
import time
import zlib
from collections import Counter
from contextlib import ExitStack
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Callable

import zenoh
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import FOOTER_SIZE
from mcap.records import Channel, Chunk, DataEnd, Footer, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from . import wire
from .foxglove_channels import TOPICS, FoxgloveView, topic
from .lifecycle import RECORDING_FAILED, Shutdown, add_subcommand, main_of, run_process
from .cli_types import non_negative_int, non_negative_ms, positive_int, positive_ms
from .session import Node, SessionError, add_zenoh_args

ROLE = "recorder"
MAGIC = b"\x89MCAP0\r\n"
RUN_METADATA = "lunarfleet.run"
END_METADATA = "lunarfleet.recorder"
log = logging.getLogger("lunarfleet.recorder")


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("lunarfleet", "eclipse-zenoh", "mcap", "msgpack", "numpy"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


WORLD_KINDS = frozenset({"vision", "start", "map", "event", "result", "sync"})


def is_world_key(keys: wire.Keys, key: str) -> bool:
    """Keys the world alone puts on, numbered by its sequence (the MCAP `sequence` of their messages)."""
    return keys.kind_of(key) in WORLD_KINDS or key == keys.stats("world")


class McapSink:
    """An MCAP writer fed from two threads (samples, liveliness) and flushed on a timer;
    `on_flushed` gets the world sequence numbers each flush put on disk."""

    def __init__(self, path: Path, keys: wire.Keys, run_meta: dict[str, str], chunk_size: int, flush_s: float,
                 on_flushed: Callable[[list[int]], None] = lambda seqs: None, seen: set[int] | None = None):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.keys, self.flush_s, self.on_flushed = keys, flush_s, on_flushed
        self.seen: set[int] = set(seen or ())  # world sequence numbers on disk (this file or its predecessors')
        self.high = max(self.seen, default=0)  # the highest of them
        self._written: list[int] = []  # ... of which not yet flushed
        self.duplicates = 0
        self._file = open(path, "wb")  # Writer.flush() pushes it to the OS
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._writer.start(profile="", library=f"lunarfleet {versions()['lunarfleet']}")
        self._writer.add_metadata(RUN_METADATA, run_meta)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[int] = Counter()
        self.counts: Counter[str] = Counter()
        self._view = FoxgloveView(keys)  # Foxglove's channels beside the wire's: the file opens in Foxglove as it is
        self._fox: dict[str, int] = {}
        self._fox_schemas: dict[str, int] = {}
        for name in TOPICS:
            self._fox_channel(name)
        self._lock = threading.Lock()
        self._dirty = False
        self._closed = False
        self.failed: OSError | None = None  # the write that failed (a full disk): nothing is written after it
        threading.Thread(target=self._flusher, name="flush", daemon=True).start()

    def _fox_channel(self, name: str) -> int:
        """A Foxglove topic's channel (a rover's belief: registered with its first message)."""
        cid = self._fox.get(name)
        if cid is None:
            t = topic(name)
            sid = self._fox_schemas.get(t.schema.name)
            if sid is None:
                sid = self._fox_schemas[t.schema.name] = self._writer.register_schema(t.schema.name, t.schema.encoding,
                                                                                       t.schema.data)
            cid = self._fox[name] = self._writer.register_channel(name, t.message_encoding, sid)
        return cid

    def _channel(self, key: str) -> int:
        cid = self._channels.get(key)
        if cid is None:
            kind = self.keys.kind_of(key)
            sid = 0
            if kind is not None:
                sid = self._schemas.get(kind, 0)
                if not sid:
                    sid = self._writer.register_schema(f"lunarfleet.{kind}", "jsonschema",
                                                       json.dumps(wire.json_schema(kind)).encode())
                    self._schemas[kind] = sid
            cid = self._writer.register_channel(key, wire.MESSAGE_ENCODING, sid, {"kind": kind or ""})
            self._channels[key] = cid
        return cid

    def write(self, key: str, data: bytes, log_time: int, world_seq: int = 0) -> None:
        """Record one message; on a world key its sequence is the world's number (0: none, e.g. a
        forgery), recorded once."""
        publish_time = wire.publish_time(data)
        if publish_time is None:
            publish_time = log_time  # not ours to judge: recorded as received
        world = is_world_key(self.keys, key)
        with self._lock:
            if self._closed:
                return
            if world and world_seq:
                if world_seq in self.seen:
                    self.duplicates += 1  # a copy (--copies) or a re-sent backfill of what is on disk:
                    self._written.append(world_seq)  # acknowledged again (the world re-sends it if an ack was lost)
                    return
                self.seen.add(world_seq)
                self.high = max(self.high, world_seq)
                self._written.append(world_seq)
            try:
                self._add(key, data, log_time, publish_time, world_seq if world else None)
            except OSError as e:
                self._fail(e)
                return
            self.counts[key] += 1
            self._dirty = True

    def _add(self, key: str, data: bytes, log_time: int, publish_time: int, world_seq: int | None) -> None:
        """The message on its channel (its sequence: the world's number on a world key, else the
        channel's count), and its Foxglove view beside it."""
        cid = self._channel(key)
        self._seq[cid] += 1
        self._writer.add_message(cid, log_time, data, publish_time, self._seq[cid] if world_seq is None else world_seq)
        for name, payload in self._view.feed(key, data, log_time):
            fid = self._fox_channel(name)
            self._seq[fid] += 1
            self._writer.add_message(fid, log_time, payload, log_time, self._seq[fid])

    def _fail(self, e: OSError) -> None:
        """A write failed (the disk is full, or the file may grow no more): stop writing. What reached
        the disk stays readable up to its last whole chunk; the recorder stops the fleet's recording."""
        self.failed, self._closed = e, True
        log.error("cannot write %s: %s", self._file.name, e.strerror or e)

    def _flusher(self) -> None:
        while True:
            time.sleep(self.flush_s)
            with self._lock:
                if self._closed:
                    return
                if self._dirty:
                    try:
                        self._writer.flush()
                    except OSError as e:
                        self._fail(e)
                        return
                    self._dirty = False
                flushed, self._written = self._written, []
            if flushed:
                self.on_flushed(flushed)

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                try:
                    self._writer.add_metadata(END_METADATA, {"counts": json.dumps(dict(self.counts)),
                                                             "finished_ns": str(time.time_ns())})
                    self._writer.finish()
                except OSError as e:
                    self._fail(e)
            try:
                self._file.close()
            except OSError:  # after a failed write: what is still buffered cannot reach the disk either
                pass


class Recorder:
    def __init__(self, node: Node, sink: McapSink, resumed: set[int]):
        self.node, self.sink, self.keys = node, sink, node.keys
        self.sub = node.subscriber(self.keys.everything, capacity=1 << 16)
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
@dataclass
class Recording:
    """What a linear scan of an MCAP file recovered."""

    path: str
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[Message] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # the footer and closing magic are there
    bytes_total: int = 0
    bytes_recovered: int = 0  # up to the end of the last complete record
    chunks: int = 0
    bad_chunks: int = 0
    # data section / summary CRC mismatches (finalised files), or a record of the data section that
    # does not parse (its bytes are damaged, so the data section's CRC cannot hold)
    crc_errors: list[str] = field(default_factory=list)
    orphans: int = 0  # messages whose channel record was lost (in a bad chunk): dropped
    note: str = ""
    mcap: bool = True  # False: the file does not begin with MCAP's magic (empty, or something else)

    def topic(self, m: Message) -> str:
        return self.channels[m.channel_id].topic

    def wire_messages(self) -> list[Message]:
        """The fleet's own messages (msgpack wire channels), not the Foxglove view written beside them:
        what the recorder counts and what verification checks."""
        return [m for m in self.messages if self.channels[m.channel_id].message_encoding == wire.MESSAGE_ENCODING]

    def by_kind(self, kind: str) -> list[tuple[Message, wire.Msg]]:
        """The valid messages of one kind (channel metadata names the kind), decoded."""
        out = []
        for m in self.messages:
            if self.channels[m.channel_id].metadata.get("kind") == kind:
                try:
                    out.append((m, wire.decode(m.data, kind)))
                except wire.WireError:
                    pass
        return out

    def describe(self) -> str:
        if self.bytes_total == 0:
            return f"{self.path}: empty (0 bytes): no MCAP data"
        if not self.mcap:
            return f"{self.path}: not an MCAP file ({self.bytes_total} bytes, no MCAP magic at its start)"
        pct = 100.0 * self.bytes_recovered / self.bytes_total if self.bytes_total else 0.0
        state = "complete" if self.complete else f"INCOMPLETE (recovered by linear scan: {self.note})"
        crc = f"; CRC FAILED: {', '.join(self.crc_errors)}" if self.crc_errors else ""
        crc += f"; {self.orphans} messages of unknown channels" if self.orphans else ""
        return (f"{self.path}: {state}; {len(self.messages)} messages on {len(self.channels)} channels, "
                f"{self.chunks} chunks ({self.bad_chunks} bad), {self.bytes_recovered}/{self.bytes_total} bytes "
                f"({pct:.1f}%) readable{crc}")

    def keys(self, default: str = "lunar/default") -> wire.Keys:
        """The key expressions of the recorded run (its prefix is in the run metadata)."""
        return wire.Keys(self.metadata.get(RUN_METADATA, {}).get("prefix", default))

    def world_seqs(self) -> list[tuple[str, int]]:
        """(topic, world sequence number) of every numbered world message."""
        keys = self.keys()
        return [(t, m.sequence) for m in self.messages
                if m.sequence > 0 and is_world_key(keys, t := self.topic(m))]


def merge_recordings(recs: list[Recording]) -> Recording:
    """Several files of one run (a crashed recorder's and its restarts') as one recording: channels
    renumbered, a world message held by two files kept once (the first), metadata of the first
    file, complete if the last file is."""
    out = Recording(" + ".join(r.path for r in recs), complete=bool(recs) and recs[-1].complete)
    topics: dict[str, int] = {}
    seen: set[tuple[str, int]] = set()
    for rec in recs:
        for name, md in rec.metadata.items():
            out.metadata.setdefault(name, md)
        keys = rec.keys()
        for m in rec.messages:
            ch = rec.channels[m.channel_id]
            if m.sequence > 0 and is_world_key(keys, ch.topic):
                if (ch.topic, m.sequence) in seen:
                    continue
                seen.add((ch.topic, m.sequence))
            if ch.topic not in topics:
                topics[ch.topic] = len(topics) + 1
                out.channels[topics[ch.topic]] = Channel(id=topics[ch.topic], topic=ch.topic, schema_id=ch.schema_id,
                                                         message_encoding=ch.message_encoding, metadata=ch.metadata)
            out.messages.append(Message(channel_id=topics[ch.topic], log_time=m.log_time, data=m.data,
                                        publish_time=m.publish_time, sequence=m.sequence))
        out.bytes_total += rec.bytes_total
        out.bytes_recovered += rec.bytes_recovered
        out.chunks += rec.chunks
        out.bad_chunks += rec.bad_chunks
        out.crc_errors += rec.crc_errors
        out.orphans += rec.orphans
    return out


class _WholeReads(io.BytesIO):
    """A file in memory whose reads are whole or empty. The mcap library's stream hands a short
    read back as it is (a record cut by a killed writer would come back truncated, as if whole)
    and raises `EndOfFile` only on an empty one: so a short read is made an empty one."""

    def __init__(self, data: bytes) -> None:
        super().__init__(data)
        self._size = len(data)

    def read(self, size: int | None = -1) -> bytes:
        if size is None or not 0 <= size <= self._size - self.tell():
            return b""
        return super().read(size)


def _keep(rec: Recording, record: McapRecord) -> None:
    """One schema, channel, message or metadata record into the recording (the rest is index)."""
    if isinstance(record, Schema):
        rec.schemas[record.id] = record
    elif isinstance(record, Channel):
        rec.channels[record.id] = record
    elif isinstance(record, Message):
        rec.messages.append(record)
    elif isinstance(record, Metadata):
        rec.metadata[record.name] = record.metadata


def _keep_chunk(rec: Recording, chunk: Chunk) -> None:
    """A chunk's records, if it decompresses, its CRC holds and its records parse; else it is
    counted bad and skipped whole, and the reading goes on with the next record."""
    rec.chunks += 1
    try:
        records = breakup_chunk(chunk, validate_crc=True)
    except Exception as e:  # noqa: BLE001 - decompression, CRC and record errors alike mean a damaged chunk
        rec.bad_chunks += 1
        log.warning("chunk %d unreadable: %s", rec.chunks, e)
        return
    for record in records:
        _keep(rec, record)


def _declared_end(buf: bytes, at: int) -> int:
    """Where the record at `at` ends by its own length field (opcode, then a u64 length): past
    the end of the file if the file is cut inside it."""
    if at + 9 > len(buf):
        return len(buf) + 1
    return at + 9 + int.from_bytes(buf[at + 1:at + 9], "little")


def _damaged(rec: Recording, why: str) -> bool:
    """The record at `bytes_recovered` is damaged, not cut: the reading ends there, and the data
    section counts as failed (its CRC, which the library checks only at its end, cannot hold),
    so that no reading of a damaged file passes for a merely cut one."""
    rec.note = f"record at offset {rec.bytes_recovered} unreadable: {why}"
    rec.crc_errors.append("data section")
    return False


def _read_data_section(rec: Recording, buf: bytes, stream: _WholeReads) -> bool:
    """Every record from the magic to the data end, front to back, as the mcap library's stream
    reader gives them (it needs no footer: what a killed recorder left reads the same way);
    `bytes_recovered` follows the end of the last complete record. True if the data end record
    was reached; else `note` says where the reading stopped.

    The library trusts the fields inside a record over the record's own length (a damaged
    inner length reads on into the next records), so each record must end where its length
    says; and a record that lies whole in the file but cannot be read is damage, not a cut."""
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True)  # the data section's CRC, at its end
    try:
        for record in reader.records:
            if stream.tell() != _declared_end(buf, rec.bytes_recovered):
                return _damaged(rec, f"{type(record).__name__} does not end where its length says")
            rec.bytes_recovered = stream.tell()
            if isinstance(record, DataEnd):
                return True
            if isinstance(record, Chunk):
                _keep_chunk(rec, record)
            else:
                _keep(rec, record)
    except CRCValidationError:  # only the data end record raises it here: the chunks are checked apart
        rec.bytes_recovered = stream.tell()
        rec.crc_errors.append("data section")
        return True
    except InvalidMagic:
        rec.note, rec.mcap = "not an MCAP file (bad magic)", False
    except EndOfFile:  # a read past the end of the file: a cut, unless the record's own length fits
        if _declared_end(buf, rec.bytes_recovered) <= len(buf):
            return _damaged(rec, "it reads past its own length")
        at_end = rec.bytes_recovered == len(buf)
        rec.note = "no data end record" if at_end else f"record at offset {rec.bytes_recovered} cut short"
    except (McapError, ValueError) as e:
        return _damaged(rec, str(e))
    else:
        rec.note = "no data end record"
    return False


def _summary_errors(buf: bytes, stream: _WholeReads, data_end: int) -> list[str]:
    """What fails of a finalised file's summary: its footer (read where the library's seeking
    reader reads it, at the end, and pointing inside the file) and the summary CRC, which the
    library never checks: it covers the summary section up to the footer's own CRC field."""
    footer_at = len(buf) - len(MAGIC) - FOOTER_SIZE
    if footer_at < data_end:
        return ["footer"]
    stream.seek(footer_at)
    try:
        footer = next(StreamReader(stream, skip_magic=True).records)
    except (StopIteration, McapError, ValueError):
        return ["footer"]
    if not isinstance(footer, Footer) or not data_end <= (footer.summary_start or footer_at) <= footer_at:
        return ["footer"]
    summary = buf[footer.summary_start or footer_at:footer_at + FOOTER_SIZE - 4]
    return ["summary"] if footer.summary_crc and zlib.crc32(summary) != footer.summary_crc else []


def read_recording(path: str | Path) -> Recording:
    """Every complete record of an MCAP file, in file order, whether or not it was finalised; of a
    finalised one its CRCs checked too (a chunk's, the data section's, the summary's)."""
    buf = Path(path).read_bytes()
    rec = Recording(str(path), bytes_total=len(buf), bytes_recovered=len(MAGIC) if buf.startswith(MAGIC) else 0)
    stream = _WholeReads(buf)
    if _read_data_section(rec, buf, stream):
        rec.complete = buf.endswith(MAGIC)
        if rec.complete:
            rec.bytes_recovered = len(buf)
            rec.crc_errors += _summary_errors(buf, stream, stream.tell())
        else:
            rec.note = "the summary after the data end is cut short"
    known = [m for m in rec.messages if m.channel_id in rec.channels]
    rec.orphans, rec.messages = len(rec.messages) - len(known), known
    return rec


# ---- the process ---------------------------------------------------------------------------
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("output", type=Path, help="the .mcap file to write")
    p.add_argument("--meta", default="{}", help="JSON object of run metadata to store (config, seeds, policy, ...)")
    p.add_argument("--resume-from", action="append", default=[], type=Path, metavar="FILE.mcap",
                   help="a crashed predecessor's file (repeatable): what it holds is not recorded again, the world "
                        "re-sends the rest")
    p.add_argument("--chunk-kib", type=positive_int, default=16, help="chunk size before compression (KiB)")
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

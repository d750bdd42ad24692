"""The recorder: every message of a run, as sent, into MCAP (SPEC §6) — and the reader
that gets back what a killed recorder left.

One channel per key expression (topic = the key), message encoding `msgpack`, the
wire bytes untouched (bad input too: it is evidence), log time = receive time and
publish time = the sender's timestamp, a JSON Schema per message kind, and run
metadata; beside them the same run in Foxglove's schemas (`radio.foxglove_channels`:
/map, /scene, /decision, /response, /events), so the file opens in the Foxglove app as it
is (`replay --verify` reads only the wire channels). Chunks are small (16 KiB) and zstd-compressed, and the open chunk is
flushed every --flush-ms, so a SIGKILL loses at most that much; SIGINT / SIGTERM
(or the coordinator's `exit`) finalise the file with its summary and index.

The mcap library cannot read a file without its footer, so `read_recording` scans
records linearly and keeps every complete one (chunks whose CRC checks), and says
how much of the file that covers.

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
import struct
import sys
import threading
import time
import zlib
from collections import Counter
from contextlib import ExitStack
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import lz4.frame
import zenoh
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from . import wire
from .foxglove_channels import TOPICS, FoxgloveView
from .lifecycle import Shutdown, add_subcommand, main_of, run_process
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


class McapSink:
    """An MCAP writer fed from two threads (samples, liveliness) and flushed on a timer."""

    def __init__(self, path: Path, keys: wire.Keys, run_meta: dict[str, str], chunk_size: int, flush_s: float):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.keys, self.flush_s = keys, flush_s
        self._file = open(path, "wb")  # Writer.flush() pushes it to the OS
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"lunarfleet {versions()['lunarfleet']}")
        self._writer.add_metadata(RUN_METADATA, run_meta)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[int] = Counter()
        self.counts: Counter[str] = Counter()
        self._view = FoxgloveView(keys)  # Foxglove's channels beside the wire's: the file opens in Foxglove as it is
        self._fox = {t.name: self._writer.register_channel(t.name, t.message_encoding, self._writer.register_schema(
            t.schema.name, t.schema.encoding, t.schema.data)) for t in TOPICS.values()}
        self._lock = threading.Lock()
        self._dirty = False
        self._closed = False
        threading.Thread(target=self._flusher, name="flush", daemon=True).start()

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

    def write(self, key: str, data: bytes, log_time: int) -> None:
        publish_time = wire.publish_time(data)
        if publish_time is None:
            publish_time = log_time  # not ours to judge: recorded as received
        with self._lock:
            if self._closed:
                return
            cid = self._channel(key)
            self._seq[cid] += 1
            self._writer.add_message(cid, log_time, data, publish_time, self._seq[cid])
            self.counts[key] += 1
            for topic, payload in self._view.feed(key, data, log_time):
                self._seq[self._fox[topic]] += 1
                self._writer.add_message(self._fox[topic], log_time, payload, log_time, self._seq[self._fox[topic]])
            self._dirty = True

    def _flusher(self) -> None:
        while True:
            time.sleep(self.flush_s)
            with self._lock:
                if self._closed:
                    return
                if self._dirty:
                    self._writer.flush()
                    self._dirty = False

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.add_metadata(END_METADATA, {"counts": json.dumps(dict(self.counts)),
                                                     "finished_ns": str(time.time_ns())})
            self._writer.finish()
            self._file.close()


class Recorder:
    def __init__(self, node: Node, sink: McapSink):
        self.node, self.sink, self.keys = node, sink, node.keys
        self.sub = node.subscriber(self.keys.everything, capacity=1 << 16)
        self.stats_pub = node.publisher(self.keys.stats(ROLE))
        self.live = node.session.liveliness().declare_subscriber(self.keys.all_alive, self._liveliness, history=True)

    def _liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        body = {"key": key, "alive": sample.kind == zenoh.SampleKind.PUT}
        self.sink.write(key, wire.encode("liveliness", wire.NO_DECISION, body, ROLE), time.time_ns())

    def run(self, drain_s: float) -> None:
        """Record until SIGINT / SIGTERM, or until drain_s after the coordinator's `exit`.

        A signal interrupts only the wait for a sample, never a write, so the writer's
        state is whole when the file is finalised.
        """
        stop, waiting = [False], [False]

        def on_signal(signum, _frame):
            stop[0] = True
            if waiting[0]:
                raise Shutdown(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
        deadline = None
        while not stop[0] and (deadline is None or time.monotonic() < deadline):
            waiting[0] = True
            sample = self.sub.recv() if deadline is None else self.sub.try_recv()
            waiting[0] = False
            if sample is None:
                time.sleep(0.005)
                continue
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            self.sink.write(key, data, time.time_ns())
            if key == self.keys.control:
                try:
                    op = wire.decode(data, "control").body["op"]
                except wire.WireError:
                    continue
                if op == "finish":
                    counters = {"recv": dict(self.sink.counts), "sent": {}, "dropped": {}, "duplicates": {}}
                    self.stats_pub.put(wire.encode("stats", wire.NO_DECISION,
                                                   {"role": ROLE, "counters": counters}, ROLE))
                elif op == "exit":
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
    note: str = ""

    def topic(self, m: Message) -> str:
        return self.channels[m.channel_id].topic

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
        pct = 100.0 * self.bytes_recovered / self.bytes_total if self.bytes_total else 0.0
        state = "complete" if self.complete else f"INCOMPLETE (recovered by linear scan: {self.note})"
        return (f"{self.path}: {state}; {len(self.messages)} messages on {len(self.channels)} channels, "
                f"{self.chunks} chunks ({self.bad_chunks} bad), {self.bytes_recovered}/{self.bytes_total} bytes "
                f"({pct:.1f}%) readable")


def _records(buf: bytes, start: int) -> tuple[list[tuple[int, bytes]], int, str]:
    """(opcode, body) of each complete record from start; the end offset; why the scan stopped."""
    out, off, n = [], start, len(buf)
    while off < n:
        if n - off < 9:
            return out, off, f"{n - off} stray bytes at offset {off}"
        op, length = struct.unpack_from("<BQ", buf, off)
        if off + 9 + length > n:
            return out, off, f"record (opcode 0x{op:02x}) at offset {off} cut short"
        out.append((op, buf[off + 9: off + 9 + length]))
        off += 9 + length
        if op == Opcode.DATA_END:
            break
    return out, off, ""


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    if chunk.compression == "lz4":
        return lz4.frame.decompress(chunk.data)
    if chunk.compression == "":
        return chunk.data
    raise ValueError(f"unknown chunk compression {chunk.compression!r}")


def read_recording(path: str | Path) -> Recording:
    """Every complete record of an MCAP file, in file order, whether or not it was finalised."""
    buf = Path(path).read_bytes()
    rec = Recording(str(path), bytes_total=len(buf))
    if buf[:8] != MAGIC:
        rec.note = "not an MCAP file (bad magic)"
        return rec

    def take(op: int, body: bytes) -> None:
        s = ReadDataStream(io.BytesIO(body))
        if op == Opcode.SCHEMA:
            sc = Schema.read(s)
            rec.schemas[sc.id] = sc
        elif op == Opcode.CHANNEL:
            ch = Channel.read(s)
            rec.channels[ch.id] = ch
        elif op == Opcode.MESSAGE:
            rec.messages.append(Message.read(s, len(body)))
        elif op == Opcode.METADATA:
            md = Metadata.read(s)
            rec.metadata[md.name] = md.metadata

    records, end, why = _records(buf, 8)
    for op, body in records:
        if op != Opcode.CHUNK:
            take(op, body)
            continue
        rec.chunks += 1
        try:
            chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
            data = _decompress(chunk)
            if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
                raise ValueError("CRC mismatch")
        except Exception as e:  # noqa: BLE001 - a damaged chunk is skipped, the scan goes on
            rec.bad_chunks += 1
            log.warning("chunk %d unreadable: %s", rec.chunks, e)
            continue
        inner, _, inner_why = _records(data, 0)
        if inner_why:
            rec.bad_chunks += 1
        for iop, ibody in inner:
            take(iop, ibody)
    rec.bytes_recovered = end
    rec.complete = bool(not why and records and records[-1][0] == Opcode.DATA_END and buf.endswith(MAGIC))
    if rec.complete:
        rec.bytes_recovered = len(buf)
    rec.note = why or ("" if rec.complete else "no data end record")
    return rec


# ---- the process ---------------------------------------------------------------------------
def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("output", type=Path, help="the .mcap file to write")
    p.add_argument("--meta", default="{}", help="JSON object of run metadata to store (config, seeds, policy, ...)")
    p.add_argument("--chunk-kib", type=int, default=16, help="chunk size before compression (KiB)")
    p.add_argument("--flush-ms", type=float, default=200.0, help="close the open chunk at least this often")
    p.add_argument("--drain-ms", type=float, default=500.0, help="keep recording this long after the run's exit")
    p.add_argument("--nice", type=int, default=5,
                   help="lower the recorder's CPU priority by this much: it is off the decision path and its "
                        "ring buffer lets it catch up, so on a busy machine the fleet gets the CPU first")
    add_zenoh_args(p)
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
        node = Node(args, ROLE)
        closing.callback(node.close)
        run_meta = {"prefix": node.keys.prefix, "argv": json.dumps(sys.argv), "versions": json.dumps(versions()),
                    "zenoh_config": str(node.conf), "schema_version": str(wire.SCHEMA_VERSION),
                    "started_ns": str(time.time_ns())}
        run_meta.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in extra.items()})
        sink = McapSink(args.output, node.keys, run_meta, args.chunk_kib * 1024, args.flush_ms / 1e3)
        closing.callback(sink.close)
        recorder = Recorder(node, sink)
        node.announce()
        print(f"READY {ROLE}", flush=True)
        recorder.run(args.drain_ms / 1e3)

    return run_process(ROLE, args.verbose, work, errors=(SessionError, ValueError, OSError))


def main(argv: list[str] | None = None) -> int:
    return main_of("python -m radio.recorder", __doc__, configure_parser, argv)


if __name__ == "__main__":
    sys.exit(main())

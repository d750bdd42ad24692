"""Writing a recording: the recorder's MCAP file (`radio.recorder` is the process around it), one
channel per key expression with the wire bytes untouched, the Foxglove view beside them, chunks
flushed on a timer so that a killed recorder loses at most one flush. The reading half is
`radio.mcap_reader`, as in the mcap library's reader/writer split.
"""
from __future__ import annotations

import json
import logging
import platform
import threading
import time
from collections import Counter
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Callable

from mcap.writer import CompressionType, IndexType, Writer

from . import wire
from .foxglove_channels import TOPICS, FoxgloveView, topic
from .mcap_reader import END_METADATA, RUN_METADATA, is_world_key

log = logging.getLogger("lunarfleet.recorder")
INDEXES = IndexType.ALL & ~IndexType.MESSAGE  # chunk, attachment and metadata indexes


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("lunarfleet", "eclipse-zenoh", "mcap", "msgpack", "numpy"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


class SeqSet:
    """A set of the world's sequence numbers in memory of the size of its gaps, not of the run: the
    world numbers its messages 1, 2, 3, ... and re-sends the recorder any it has not acknowledged, so
    every number up to `floor` is in and only the ones past a gap are kept one by one."""

    def __init__(self, seqs: set[int] = frozenset()):
        self.floor, self._above = 0, set()
        for seq in sorted(seqs):
            self.add(seq)

    def __contains__(self, seq: int) -> bool:
        return seq <= self.floor or seq in self._above

    def add(self, seq: int) -> None:
        if seq in self:
            return
        self._above.add(seq)
        while self.floor + 1 in self._above:
            self.floor += 1
            self._above.remove(self.floor)


class McapSink:
    """An MCAP writer fed from two threads (samples, liveliness) and flushed on a timer;
    `on_flushed` gets the world sequence numbers each flush put on disk."""

    def __init__(self, path: Path, keys: wire.Keys, run_meta: dict[str, str], chunk_size: int, flush_s: float,
                 on_flushed: Callable[[list[int]], None] = lambda seqs: None, seen: set[int] | None = None):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.keys, self.flush_s, self.on_flushed = keys, flush_s, on_flushed
        self.seen = SeqSet(seen or set())  # world sequence numbers on disk (this file or its predecessors')
        self.high = max(seen or (), default=0)  # the highest of them
        self._written: list[int] = []  # ... of which not yet flushed
        self.duplicates = 0
        self._file = open(path, "wb")  # Writer.flush() pushes it to the OS
        # no message indexes: the writer keeps each chunk's index entry until the file closes, and with the
        # per-channel message index offsets that entry is ~1.5 KB (~0.3 KB without), one per flush, 5 a second
        # for a run's whole length; readers find a chunk's channels by reading it (chunks are 256 KiB)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              index_types=INDEXES, enable_data_crcs=True)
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

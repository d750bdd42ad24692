"""Reading a recording back: the MCAP files the recorder (`radio.recorder`) writes, read whole or
as a killed recorder left them, and the files of one run's restarts merged into one. What replay,
the launcher, the Foxglove export and the recorder itself (resuming from its predecessors' files)
read with; the writing half is `radio.mcap_writer`, as in the mcap library's reader/writer split.

`read_recording` reads a file front to back with the mcap library's stream reader, which
needs no footer, so a killed recorder's file reads up to its last complete record: every
chunk whose CRC holds, the damaged ones counted and skipped, and how much of the file that
covers; of a finalised file it checks the data section's and the summary's CRCs too. The file is
mapped, not read into memory, and `on_message` takes each message as it is read instead of the
recording keeping it: so a check of a run of any length (the launcher's) holds what it counts, not
the run.
"""
from __future__ import annotations

import logging
import mmap
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import FOOTER_SIZE
from mcap.records import Channel, Chunk, DataEnd, Footer, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

from . import wire

MAGIC = b"\x89MCAP0\r\n"
RUN_METADATA = "lunarfleet.run"
END_METADATA = "lunarfleet.recorder"
log = logging.getLogger("lunarfleet.recorder")


def is_world_key(keys: wire.Keys, key: str) -> bool:
    """Keys the world alone puts on, numbered by its sequence (the MCAP `sequence` of their messages)."""
    return keys.kind_of(key) in wire.WORLD_KINDS or key == keys.stats("world")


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
    message_count: int = 0  # messages read (kept in `messages`, or handed to `on_message`)
    on_message: Callable[["Recording", Message], None] | None = field(default=None, repr=False, compare=False)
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
        return (f"{self.path}: {state}; {self.message_count} messages on {len(self.channels)} channels, "
                f"{self.chunks} chunks ({self.bad_chunks} bad), {self.bytes_recovered}/{self.bytes_total} bytes "
                f"({pct:.1f}%) readable{crc}")

    def keys(self, default: str = "lunar/default") -> wire.Keys:
        """The key expressions of the recorded run (its prefix is in the run metadata)."""
        return wire.Keys(self.metadata.get(RUN_METADATA, {}).get("prefix", default))

    def world_seq(self, m: Message, keys: wire.Keys) -> tuple[str, int] | None:
        """(topic, world sequence number) of `m` if it is a numbered world message of the run `keys` name."""
        t = self.topic(m)
        return (t, m.sequence) if m.sequence > 0 and is_world_key(keys, t) else None

    def world_seqs(self) -> list[tuple[str, int]]:
        """(topic, world sequence number) of every numbered world message."""
        keys = self.keys()
        return [s for m in self.messages if (s := self.world_seq(m, keys)) is not None]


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
    out.message_count = len(out.messages)
    return out


class _WholeReads:
    """A file's bytes (mapped) read as a stream whose reads are whole or empty. The mcap library's
    stream hands a short read back as it is (a record cut by a killed writer would come back
    truncated, as if whole) and raises `EndOfFile` only on an empty one: so a short read is made an
    empty one."""

    def __init__(self, data: bytes | mmap.mmap) -> None:
        self._data, self._size, self._at = data, len(data), 0

    def read(self, size: int | None = -1) -> bytes:
        if size is None or not 0 <= size <= self._size - self._at:
            return b""
        self._at += size
        return self._data[self._at - size:self._at]

    def tell(self) -> int:
        return self._at

    def seek(self, at: int) -> None:
        self._at = at


def _keep(rec: Recording, record: McapRecord) -> None:
    """One schema, channel, message or metadata record into the recording (the rest is index)."""
    if isinstance(record, Schema):
        rec.schemas[record.id] = record
    elif isinstance(record, Channel):
        rec.channels[record.id] = record
    elif isinstance(record, Message):
        if record.channel_id not in rec.channels:  # channel records come before their messages
            rec.orphans += 1
            return
        rec.message_count += 1
        if rec.on_message is None:
            rec.messages.append(record)
        else:
            rec.on_message(rec, record)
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


def read_recording(path: str | Path,
                   on_message: Callable[[Recording, Message], None] | None = None) -> Recording:
    """Every complete record of an MCAP file, in file order, whether or not it was finalised; of a
    finalised one its CRCs checked too (a chunk's, the data section's, the summary's). With
    `on_message`, each message goes to it as it is read (its channel known) and `messages` stays
    empty."""
    with open(path, "rb") as f:
        size = Path(path).stat().st_size
        buf = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
    try:
        return _read(Recording(str(path), bytes_total=len(buf), on_message=on_message), buf)
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()


def _read(rec: Recording, buf: bytes | mmap.mmap) -> Recording:
    rec.bytes_recovered = len(MAGIC) if buf[:len(MAGIC)] == MAGIC else 0
    stream = _WholeReads(buf)
    if _read_data_section(rec, buf, stream):
        rec.complete = buf[len(buf) - len(MAGIC):] == MAGIC
        if rec.complete:
            rec.bytes_recovered = len(buf)
            rec.crc_errors += _summary_errors(buf, stream, stream.tell())
        else:
            rec.note = "the summary after the data end is cut short"
    rec.on_message = None
    return rec

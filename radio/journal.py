"""An append-only journal of wire messages: what a restarted process rebuilds its state from.

Each record is one message's wire bytes as sent (or, for a message it took, as received), framed
as: length (u32), the world's sequence number it went out with (u64, 0 for none), the bytes, and
a CRC32 of sequence and bytes. A process killed mid-write leaves a torn last record; reading stops
at the first record that is short or fails its CRC, and `open_journal` cuts the file there before
appending, so the next record never lands behind garbage.

Records are written with one `os.write` on an O_APPEND descriptor, not fsynced by default: the
fault is a killed process, whose writes are already in the kernel's page cache and survive it.
fsync (`fsync=True`) buys only survival of an OS crash, which takes the whole fleet down with it
(and costs a disk flush per record; benchmarks/bench_fleet.py measures both).
"""
from __future__ import annotations

import os
import struct
import tempfile
import zlib
from array import array
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

_HEAD = struct.Struct("<IQ")  # length of the bytes, sequence number
_CRC = struct.Struct("<I")


class Record(NamedTuple):
    seq: int
    data: bytes


def frame(seq: int, data: bytes) -> bytes:
    """One record's bytes in the file."""
    body = _HEAD.pack(len(data), seq) + data
    return body + _CRC.pack(zlib.crc32(body[4:]))


def read_journal(path: Path) -> tuple[list[Record], int]:
    """Every whole record of the file, in order, and the byte length they cover (a torn or
    damaged tail after it is not part of the journal)."""
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        return [], 0
    out, pos = [], 0
    while pos + _HEAD.size <= len(buf):
        n, seq = _HEAD.unpack_from(buf, pos)
        end = pos + _HEAD.size + n + _CRC.size
        if end > len(buf) or _CRC.unpack_from(buf, end - _CRC.size)[0] != zlib.crc32(buf[pos + 4:end - _CRC.size]):
            break
        out.append(Record(seq, buf[pos + _HEAD.size:end - _CRC.size]))
        pos = end
    return out, pos


class Journal:
    """The open journal: appends one record per call, in one write."""

    def __init__(self, path: Path, fsync: bool = False):
        self.path, self.fsync = path, fsync
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    def append(self, seq: int, data: bytes) -> None:
        os.write(self._fd, frame(seq, data))
        if self.fsync:
            os.fsync(self._fd)

    def close(self) -> None:
        os.close(self._fd)


def open_journal(path: Path, fsync: bool = False) -> tuple[Journal, list[Record]]:
    """The journal at `path` for appending, and the records it already holds (a restart's);
    a torn tail is cut off first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    records, good = read_journal(path)
    if path.exists() and path.stat().st_size != good:
        os.truncate(path, good)
    return Journal(path, fsync), records


class Spool:
    """Messages kept on disk instead of in memory, read back by index: a long run's finished results,
    which the world re-sends to a restarted coordinator, in an unnamed temporary file (gone with the
    process) with 8 bytes of memory per message for its end offset."""

    def __init__(self, items: Iterable[bytes] = ()):
        self._file = tempfile.TemporaryFile()
        self._ends = array("q", [0])
        for data in items:
            self.append(data)

    def append(self, data: bytes) -> None:
        os.pwrite(self._file.fileno(), data, self._ends[-1])
        self._ends.append(self._ends[-1] + len(data))

    def __len__(self) -> int:
        return len(self._ends) - 1

    def __getitem__(self, k: int) -> bytes:
        k = range(len(self))[k]  # a negative index counts from the end; IndexError past it
        return os.pread(self._file.fileno(), self._ends[k + 1] - self._ends[k], self._ends[k])

    def __iter__(self) -> Iterator[bytes]:
        return (self[k] for k in range(len(self)))

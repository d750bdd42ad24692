"""The world's journal (radio/journal.py): records read back in order, a torn or damaged tail
(a process killed mid-write) cut off before the next append, never read as a record."""
from __future__ import annotations

from pathlib import Path

from radio.journal import Record, frame, open_journal, read_journal


def test_records_read_back_in_order(tmp_path: Path) -> None:
    journal, held = open_journal(tmp_path / "j")
    assert held == []
    for seq in range(5):
        journal.append(seq, b"x" * seq)
    journal.close()
    assert read_journal(tmp_path / "j")[0] == [Record(seq, b"x" * seq) for seq in range(5)]


def test_a_torn_last_record_is_cut_off_at_every_length(tmp_path: Path) -> None:
    whole = frame(1, b"first") + frame(2, b"second")
    last = frame(3, b"third, torn")
    for cut in range(len(last)):
        path = tmp_path / f"j{cut}"
        path.write_bytes(whole + last[:cut])
        journal, held = open_journal(path)
        assert held == [Record(1, b"first"), Record(2, b"second")], cut
        journal.append(4, b"after")  # lands where the torn record began, not behind it
        journal.close()
        assert read_journal(path)[0][-1] == Record(4, b"after") and path.stat().st_size == len(whole + frame(4, b"after"))


def test_a_damaged_record_ends_the_journal(tmp_path: Path) -> None:
    data = bytearray(frame(1, b"good") + frame(2, b"flipped") + frame(3, b"after"))
    data[len(frame(1, b"good")) + 14] ^= 0xFF
    (tmp_path / "j").write_bytes(bytes(data))
    assert read_journal(tmp_path / "j")[0] == [Record(1, b"good")]

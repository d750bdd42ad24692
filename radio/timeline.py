"""Where a decision's time goes inside the processes: monotonic timestamps at the phase
boundaries of the decision path (a message taken from Zenoh, decided, about to be put), one file
per process, written at exit only when LUNARFLEET_TIMELINE names a directory. The clock is
CLOCK_MONOTONIC, one for every process of the host, so `benchmarks/timeline.py` can join the
files by decision id and split each decision into its hops and its in-process phases. Off, a
mark costs one test of a module global."""
from __future__ import annotations

import atexit
import os
import time
from pathlib import Path

ENV = "LUNARFLEET_TIMELINE"
DIR = os.environ.get(ENV)
_marks: list[tuple[int, str, int]] = []


def mark(name: str, did: int, t_ns: int | None = None) -> None:
    """Phase `name` of decision `did` reached now (or at `t_ns`, a time.perf_counter_ns taken earlier)."""
    if DIR:
        _marks.append((time.perf_counter_ns() if t_ns is None else t_ns, name, did))


def start(role: str) -> None:
    """Write this process's marks at exit, to DIR/<role>-<pid>.tsv."""
    if DIR:
        atexit.register(_write, Path(DIR) / f"{role.replace('/', '-')}-{os.getpid()}.tsv")


def _write(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(f"{t}\t{name}\t{did}\n" for t, name, did in _marks))

"""The one fleet starter: a child process per role, as `launch`, `netns` and `experiment` start them.

A `Child` is one role's command line and log: started dying with its launcher
(`radio.lifecycle.die_with_parent`), waited for until it prints `READY <role>`, polled for its
exit code and peak memory, restarted into the same log. A `Fleet` stops its children the one way:
SIGTERM, then SIGKILL after a grace period, the recorder last so it records the others' goodbyes.
What a run does around them (which children, when a death is fatal) is the launcher's.
"""
from __future__ import annotations

import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from radio.lifecycle import die_with_parent

READY_TIMEOUT_S = 30.0  # what a first child (router, world, viewer) may take to say READY


class FleetError(RuntimeError):
    """A child that failed to start or died when it must not; the message ends with its log tail."""


class Interrupted(Exception):
    """SIGINT / SIGTERM to the launcher during a run: it stops the fleet, then leaves with 130."""


@contextmanager
def interrupted_by_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise Interrupted inside the block (where the launcher can stop its
    children), the previous handlers back after it."""
    def interrupt(signum: int, _frame: object) -> None:
        raise Interrupted(signal.Signals(signum).name)

    old = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mib(pid: int, field: str = "VmRSS") -> float:
    """A process's resident memory (MiB): all of it (VmRSS), or its private part alone (RssAnon: what
    it allocated, without the pages of shared libraries it has touched, such as Zenoh's 33 MB one)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


@dataclass
class Child:
    """One fleet process: its role, its full command line, its log (stdout and stderr)."""

    role: str
    argv: list[str]
    log: Path
    cwd: Path | None = None
    proc: subprocess.Popen | None = None
    rss_peak: float = 0.0
    anon_peak: float = 0.0  # of RssAnon
    rc: int | None = None
    restarts: int = 0
    log_from: int = 0  # where this start's lines begin in the log

    def start(self, env: dict[str, str]) -> None:
        """Start it; a first start begins the log afresh (a READY left there by an earlier run in
        the same folder must not count), a restart appends to it (the crash stays readable)."""
        self.rc = None
        with open(self.log, "ab" if self.restarts else "wb") as out:
            self.log_from = out.tell()
            self.proc = subprocess.Popen(self.argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env=env, cwd=self.cwd, preexec_fn=die_with_parent)

    def restart(self, env: dict[str, str]) -> None:
        self.restarts += 1
        self.start(env)

    def poll(self) -> int | None:
        if self.proc is not None and self.rc is None:
            self.rss_peak = max(self.rss_peak, rss_mib(self.proc.pid))
            self.anon_peak = max(self.anon_peak, rss_mib(self.proc.pid, "RssAnon"))
            self.rc = self.proc.poll()
        return self.rc

    def text(self, since_start: bool = False) -> str:
        """The log, every start's (a crash stays readable), or only this start's (a restart's READY is
        not its predecessor's)."""
        try:
            with open(self.log, "rb") as f:
                f.seek(self.log_from if since_start else 0)
                return f.read().decode(errors="replace")
        except OSError:
            return ""

    def ready(self, marker: str = "READY") -> bool:
        """Whether this start has printed `READY <role>` (or a line starting with `marker`)."""
        return (f"READY {self.role}" if marker == "READY" else marker) in self.text(since_start=True)

    def tail(self, n: int = 15) -> str:
        return "\n".join(self.text().splitlines()[-n:])

    def wait_ready(self, timeout: float = READY_TIMEOUT_S, marker: str = "READY") -> None:
        """Until it prints `READY <role>` (or a line starting with `marker`); FleetError if it exits or takes longer."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.ready(marker):
                return
            if self.poll() is not None:
                raise FleetError(f"{self.role} exited with {self.rc} at start:\n{self.tail()}")
            time.sleep(0.01)
        raise FleetError(f"{self.role} not ready after {timeout:.0f} s:\n{self.tail()}")


@dataclass
class Fleet:
    """The children of one run and how to stop them."""

    children: list[Child] = field(default_factory=list)

    def wait(self, children: list[Child], timeout: float) -> bool:
        """Whether every one of `children` exited within `timeout` s."""
        deadline = time.monotonic() + timeout
        while any(c.poll() is None for c in children):
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    def stop(self, grace_s: float) -> None:
        """SIGTERM the fleet (the recorder last, so it records the others' goodbyes), then SIGKILL."""
        first = [c for c in self.children if c.role != "recorder" and c.proc is not None]
        last = [c for c in self.children if c.role == "recorder" and c.proc is not None]
        for group in (first, last):
            for c in group:
                if c.poll() is None:
                    c.proc.send_signal(signal.SIGTERM)
            if not self.wait(group, grace_s):
                for c in group:
                    if c.poll() is None:
                        c.proc.kill()
                self.wait(group, 2.0)
        for c in self.children:
            if c.proc is not None:
                c.proc.wait()
                c.rc = c.proc.returncode

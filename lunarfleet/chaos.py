"""Crashes as an experiment: `launch --kill-every DURATION` SIGKILLs one random fleet process of
the chosen roles about that often — the intervals drawn uniformly from 0.5x to 1.5x the period,
the victims drawn from the processes alive at that moment, all from the run's seed, so a chaos
run can be repeated — and counts what it killed, per role.

A kill never strikes a fleet that has not recovered from the one before: its victim must be back
(restarted, running, and READY where its role says so) and the fleet must have moved on (a new
decision, applied or taken) since it. A period shorter than a restart would otherwise kill each
comeback before it could do anything, and the run would never end. After the recovery the fleet
plays undisturbed for at least as long as the recovery took, and at least half a period (the
shortest interval the schedule draws): a kill due sooner is deferred to then, so however slow
the machine, the fleet is up at least half the time; the summary counts the deferred kills."""
from __future__ import annotations

import random
import signal
import subprocess
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lunarfleet.fleet import Child

KINDS = ("world", "coordinator", "rover", "recorder", "viewer")  # every role a restart brings back
READY_KINDS = ("world", "recorder", "viewer")  # those that print READY <role> once they serve: back means that

Mark = tuple[int, int, int, int]  # how far the fleet is, as the launcher sees it (`progress_mark`)


def kind_of(role: str) -> str:
    """'rover/3' -> 'rover'; the fixed roles are their own kind."""
    return role.split("/", 1)[0]


def parse_kinds(text: str) -> tuple[str, ...]:
    """--kill-roles: ValueError in one line for a role chaos cannot kill."""
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"--kill-roles {text!r}: choose among {', '.join(KINDS)}, comma-separated")
    return kinds


def progress_mark(journal: Path, where: dict[str, Any]) -> Mark:
    """How far the fleet is: the world's journal (it grows by every decision the world applies, in
    either fleet mode; a restarted world only cuts a torn tail off it), then the coordinator's
    progress (episodes done, episode, decision taken; no decision in decentralized mode). Higher is
    further; a restarted coordinator may report less for a while, which the schedule ignores."""
    try:
        journaled = journal.stat().st_size
    except OSError:  # --no-journal, or no episode started yet
        journaled = 0
    decision = where.get("decision")
    return (journaled, where.get("episodes_done", 0), where.get("episode") or 0, -1 if decision is None else decision)


@dataclass
class Down:
    """The last kill, until the fleet has recovered from it."""

    victim: Child
    restarts: int  # the victim's restarts when it was killed: back means one more at least
    at: float  # when (monotonic s)
    mark: Mark  # the furthest the fleet had been by then
    due: float  # when the next kill would come were the fleet back already


@dataclass
class Chaos:
    period_s: float
    kinds: tuple[str, ...]
    rng: random.Random
    due: float | None = None  # when the next kill is (monotonic s); None: not armed yet
    kills: Counter[str] = field(default_factory=Counter)  # per role ('rover/1', 'coordinator', ...)
    victims: set[int] = field(default_factory=set)  # pids it killed: their deaths are planned, not bugs
    down: Down | None = None  # the last kill, while the fleet has not recovered from it
    furthest: Mark | None = None  # the highest progress mark seen
    deferred: int = 0  # kills that fell due before the fleet had recovered from the one before
    recoveries: list[float] = field(default_factory=list)  # s from each kill to the fleet's recovery

    @classmethod
    def of(cls, period_s: float, kinds: tuple[str, ...], seed: int) -> "Chaos":
        return cls(period_s, kinds, random.Random(f"chaos-{seed}"))

    def interval(self) -> float:
        return self.period_s * self.rng.uniform(0.5, 1.5)

    def tick(self, children: list[Child], now: float, mark: Mark) -> Child | None:
        """Kill one child if a kill is due, the fleet has recovered from the last one, and one of the
        chosen roles is alive: the one killed."""
        self.furthest = mark if self.furthest is None else max(self.furthest, mark)
        if self.down is not None:
            if not self.recovered():
                return None
            self.resume(now)
        if self.due is None:
            self.due = now + self.interval()
        if now < self.due:
            return None
        alive = [c for c in children if kind_of(c.role) in self.kinds and c.proc is not None and c.poll() is None]
        if not alive:
            self.due = now + self.interval()
            return None
        victim = self.rng.choice(alive)
        self.victims.add(victim.proc.pid)
        victim.proc.send_signal(signal.SIGKILL)
        try:  # reaped now, so that the launcher's same look restarts it: the run may end right after
            victim.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        self.kills[victim.role] += 1
        self.down = Down(victim, victim.restarts, now, self.furthest, now + self.interval())
        self.due = None
        return victim

    def recovered(self) -> bool:
        """Whether the last victim is back and the fleet has moved on since its kill."""
        d = self.down
        v = d.victim
        back = v.restarts > d.restarts and v.poll() is None and (kind_of(v.role) not in READY_KINDS or v.ready())
        return back and self.furthest > d.mark

    def resume(self, now: float) -> None:
        """The fleet has recovered: the next kill as drawn, unless that leaves the fleet up for less
        than the recovery took or half a period (then it is deferred to that)."""
        d = self.down
        soonest = now + max(self.period_s * 0.5, now - d.at)
        self.recoveries.append(now - d.at)
        self.deferred += d.due < soonest
        self.due, self.down = max(d.due, soonest), None

    def planned(self, c: Child) -> bool:
        return c.proc is not None and c.proc.pid in self.victims

    def deferred_text(self) -> str:
        """One line on the kills the fleet's recoveries held back ('' if none was)."""
        if not self.deferred:
            return ""
        r = self.recoveries
        return (f"chaos: {self.deferred} of {sum(self.kills.values())} kills deferred until the fleet had recovered "
                f"from the one before and played as long again (recovery mean {sum(r) / len(r):.2f} s, max {max(r):.2f} s)")

    def summary(self, children: list[Child]) -> dict:
        """Kills per role and per kind, and the restarts per kind beside them (every kill comes back
        with --restart-on-crash; a child may also have died on its own); the kills deferred for the
        fleet's recovery and how long recoveries took (the run's last kill may not have one)."""
        by_kind, restarts = Counter(), Counter()
        for role, n in self.kills.items():
            by_kind[kind_of(role)] += n
        for c in children:
            restarts[kind_of(c.role)] += c.restarts
        r = self.recoveries
        return {"kill_every_s": self.period_s, "roles": list(self.kinds), "kills": dict(sorted(self.kills.items())),
                "kills_by_kind": dict(by_kind), "kills_total": sum(self.kills.values()),
                "restarts_by_kind": {k: n for k, n in restarts.items() if n},
                "deferred_for_recovery": self.deferred,
                "recovery_s": {"mean": round(sum(r) / len(r), 3), "max": round(max(r), 3)} if r else None}

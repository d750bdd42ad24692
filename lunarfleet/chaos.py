"""Crashes as an experiment: `launch --kill-every DURATION` SIGKILLs one random fleet process of
the chosen roles about that often — the intervals drawn uniformly from 0.5x to 1.5x the period,
the victims drawn from the processes alive at that moment, all from the run's seed, so a chaos
run can be repeated — and counts what it killed, per role."""
from __future__ import annotations

import random
import signal
import subprocess
from collections import Counter
from dataclasses import dataclass, field

from lunarfleet.fleet import Child

KINDS = ("world", "coordinator", "rover", "recorder", "viewer")  # every role a restart brings back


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


@dataclass
class Chaos:
    period_s: float
    kinds: tuple[str, ...]
    rng: random.Random
    due: float | None = None  # when the next kill is (monotonic s); None: not armed yet
    kills: Counter[str] = field(default_factory=Counter)  # per role ('rover/1', 'coordinator', ...)
    victims: set[int] = field(default_factory=set)  # pids it killed: their deaths are planned, not bugs

    @classmethod
    def of(cls, period_s: float, kinds: tuple[str, ...], seed: int) -> "Chaos":
        return cls(period_s, kinds, random.Random(f"chaos-{seed}"))

    def tick(self, children: list[Child], now: float) -> Child | None:
        """Kill one child if a kill is due (and one of the chosen roles is alive): the one killed."""
        if self.due is None:
            self.due = now + self.period_s * self.rng.uniform(0.5, 1.5)
        if now < self.due:
            return None
        self.due = now + self.period_s * self.rng.uniform(0.5, 1.5)
        alive = [c for c in children if kind_of(c.role) in self.kinds and c.proc is not None and c.poll() is None]
        if not alive:
            return None
        victim = self.rng.choice(alive)
        self.victims.add(victim.proc.pid)
        victim.proc.send_signal(signal.SIGKILL)
        try:  # reaped now, so that the launcher's same look restarts it: the run may end right after
            victim.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass
        self.kills[victim.role] += 1
        return victim

    def planned(self, c: Child) -> bool:
        return c.proc is not None and c.proc.pid in self.victims

    def summary(self, children: list[Child]) -> dict:
        """Kills per role and per kind, and the restarts per kind beside them (every kill comes back
        with --restart-on-crash; a child may also have died on its own)."""
        by_kind, restarts = Counter(), Counter()
        for role, n in self.kills.items():
            by_kind[kind_of(role)] += n
        for c in children:
            restarts[kind_of(c.role)] += c.restarts
        return {"kill_every_s": self.period_s, "roles": list(self.kinds), "kills": dict(sorted(self.kills.items())),
                "kills_by_kind": dict(by_kind), "kills_total": sum(self.kills.values()),
                "restarts_by_kind": {k: n for k, n in restarts.items() if n}}

"""Link impairment (SPEC §6): what a lossy, slow radio link does to the fleet's messages.

Every directed link of the decision loop — world->rover, rover->coordinator,
coordinator->rover, rover->world, and in decentralized mode rover->rovers (one rover's share,
to every other rover), each also per rover (``world->rover/1``, ``rover/1->rovers``) — can be
given a fixed delay, a jitter (uniform or normal), independent loss, bursty loss
(Gilbert–Elliott), duplication and reordering. The sender's publisher applies it
(`radio.session.Node.publisher`), so no process knows it is impaired and nothing
else in the code spells it. The control plane (episode start, results, counters)
is not a radio link and is never impaired.

Each link has its own random stream, seeded from (seed, link name): the n-th message
on a link meets the same fate in every rerun, whatever the timing of the others.

    spec = ImpairmentConfig.parse(default={"delay": "20ms", "jitter": "5ms", "loss": 0.1},
                                  links={"coordinator->rover/1": {"loss": 0.3}}, seed=7)
"""
from __future__ import annotations

import hashlib
import heapq
import json
import math
import random
import re
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

import json5

from .cli_types import in_unit

LINKS = ("world->rover", "rover->coordinator", "coordinator->rover", "rover->world", "rover->rovers")
JITTER_DISTS = ("uniform", "normal")
_LINK_RE = re.compile(r"^(world->rover|rover->coordinator|coordinator->rover|rover->world|rover->rovers)$|"
                      r"^(world->rover/\d+|rover/\d+->coordinator|coordinator->rover/\d+|rover/\d+->world|"
                      r"rover/\d+->rovers)$")


class ImpairmentError(ValueError):
    """A bad impairment setting; the message names it."""


def parse_duration(text: str | float | int, what: str = "duration") -> float:
    """Seconds from '20ms', '1.5s', '300us' or a bare number of milliseconds (`cli_types.in_unit`)."""
    try:
        value = float(text) * 1e-3 if isinstance(text, (int, float)) and not isinstance(text, bool) \
            else in_unit(str(text), "s", bare="ms")
    except (ValueError, OverflowError):
        raise ImpairmentError(f"{what} {text!r} is not a duration: use e.g. 20ms, 1.5s or 300us") from None
    if not math.isfinite(value):
        raise ImpairmentError(f"{what} {text!r} is not finite")
    if value < 0:
        raise ImpairmentError(f"{what} {text!r} is not a duration: it is negative")
    return value


@dataclass(frozen=True)
class LinkSpec:
    """What one directed link does to each message sent on it.

    Gilbert–Elliott: the link is in a good or a bad state; per message it goes good->bad
    with probability `burst_p` and bad->good with `burst_r`; a message is lost with
    probability `loss` in the good state and `burst_loss` in the bad one (mean loss
    = loss·r/(p+r) + burst_loss·p/(p+r)). A reordered message is held back `reorder_s`
    beyond its delay, so the messages after it overtake it.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    jitter_dist: str = "uniform"  # uniform: delay ± jitter; normal: N(delay, jitter), cut at 0
    loss: float = 0.0
    burst_p: float = 0.0
    burst_r: float = 1.0
    burst_loss: float = 1.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_s: float = 0.005

    def __post_init__(self) -> None:
        for name in ("loss", "burst_p", "burst_r", "burst_loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ImpairmentError(f"{name}={v} is not a probability in [0, 1]")
        if self.burst_p > 0 and self.burst_r <= 0:
            raise ImpairmentError("burst_r must be > 0 when burst_p > 0 (the link would stay bad forever)")
        for name in ("delay_s", "jitter_s", "reorder_s"):
            if getattr(self, name) < 0:
                raise ImpairmentError(f"{name}={getattr(self, name)} is negative")
        if self.jitter_dist not in JITTER_DISTS:
            raise ImpairmentError(f"jitter_dist {self.jitter_dist!r} is not one of {JITTER_DISTS}")

    @property
    def active(self) -> bool:
        return bool(self.delay_s or self.jitter_s or self.loss or self.burst_p or self.duplicate or self.reorder)

    @property
    def mean_loss(self) -> float:
        if not self.burst_p:
            return self.loss
        bad = self.burst_p / (self.burst_p + self.burst_r)
        return self.loss * (1 - bad) + self.burst_loss * bad


# user-facing names (flags, config files) -> LinkSpec fields; durations parsed
_FIELD_ALIASES = {"delay": "delay_s", "jitter": "jitter_s", "reorder_delay": "reorder_s", "dist": "jitter_dist"}
_DURATION_FIELDS = {"delay_s", "jitter_s", "reorder_s"}
_SPEC_FIELDS = {f.name for f in fields(LinkSpec)}


FLAGS = "flags"  # `where` for settings given as command-line flags: errors then name the flag (--delay ...)


def _label(where: str, key: str) -> str:
    return f"--{key}" if where == FLAGS else f"{where}: {key}"


def _overrides(d: dict[str, Any], where: str) -> dict[str, Any]:
    """LinkSpec field values from a user dict (aliases, durations, 'burst': 'p,r[,h]'); `where`
    names the source in errors (a link, a file's `default`, or FLAGS)."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        if key == "burst":
            parts = [p for p in str(value).split(",") if p.strip()] if not isinstance(value, (list, tuple)) else value
            if len(parts) not in (2, 3):
                raise ImpairmentError(f"{_label(where, 'burst')} {value!r}: expected 'p,r' or 'p,r,h' (Gilbert–Elliott)")
            try:
                nums = [float(p) for p in parts]
            except ValueError:
                raise ImpairmentError(f"{_label(where, 'burst')} {value!r}: not numbers") from None
            out.update(burst_p=nums[0], burst_r=nums[1], **({"burst_loss": nums[2]} if len(nums) == 3 else {}))
            continue
        name = _FIELD_ALIASES.get(key, key)
        if name not in _SPEC_FIELDS:
            raise ImpairmentError(f"{where}: unknown setting {key!r} (known: delay, jitter, dist, loss, burst, "
                                  "duplicate, reorder, reorder_delay)")
        if name in _DURATION_FIELDS:
            out[name] = parse_duration(value, _label(where, key))
        elif name == "jitter_dist":
            out[name] = str(value)
        else:
            try:
                out[name] = float(value)
            except (TypeError, ValueError):
                raise ImpairmentError(f"{_label(where, key)} {value!r} is not a number") from None
    return out


def parse_link_override(text: str) -> tuple[str, dict[str, Any]]:
    """'coordinator->rover/1:loss=0.3,delay=50ms' -> (link, settings)."""
    link, sep, settings = text.partition(":")
    link = link.strip()
    if not sep or not _LINK_RE.match(link):
        raise ImpairmentError(f"--link {text!r}: expected LINK:KEY=VALUE,... with LINK one of {', '.join(LINKS)} "
                              "(optionally per rover, e.g. world->rover/1 or rover/1->world)")
    d: dict[str, Any] = {}
    for item in _split_settings(settings):
        k, eq, v = item.partition("=")
        if not eq:
            raise ImpairmentError(f"--link {text!r}: {item!r} is not KEY=VALUE")
        d[k.strip()] = v.strip()
    return link, d


def _split_settings(settings: str) -> list[str]:
    """'loss=0.1,burst=0.05,0.5,delay=5ms' -> ['loss=0.1', 'burst=0.05,0.5', 'delay=5ms']."""
    items: list[str] = []
    for part in settings.split(","):
        if "=" in part or not items:
            items.append(part)
        else:
            items[-1] += "," + part  # a burst tuple's later numbers
    return [i for i in items if i.strip()]


@dataclass(frozen=True)
class ImpairmentConfig:
    """The impairment of a run: a default for the four link kinds, overrides per link
    kind or per rover's link, and the seed."""

    default: LinkSpec = LinkSpec()
    links: dict[str, dict[str, Any]] = field(default_factory=dict)  # link -> LinkSpec field overrides
    seed: int = 0

    @classmethod
    def parse(cls, default: dict[str, Any] | None = None, links: dict[str, dict[str, Any]] | None = None,
              seed: int = 0) -> "ImpairmentConfig":
        base = LinkSpec(**_overrides(default or {}, "default"))
        parsed = {}
        for link, d in (links or {}).items():
            if not _LINK_RE.match(link):
                raise ImpairmentError(f"link {link!r} is unknown: use one of {', '.join(LINKS)}, "
                                      "optionally per rover (world->rover/1, rover/1->coordinator, ...)")
            parsed[link] = _overrides(d, link)
        cfg = cls(base, parsed, int(seed))
        for link in parsed:  # validate every combination now, not at the first message
            cfg.spec(link)
        return cfg

    @classmethod
    def load(cls, path: str | Path) -> "ImpairmentConfig":
        """A JSON5 file: {seed: 7, default: {delay: "20ms", ...}, links: {"rover->world": {loss: 0.2}}}."""
        try:
            d = json5.loads(Path(path).read_text())
        except OSError as e:
            raise ImpairmentError(f"impairment file {path}: {e}") from None
        except ValueError as e:
            raise ImpairmentError(f"impairment file {path} is not valid JSON5: {e}") from None
        if not isinstance(d, dict) or set(d) - {"seed", "default", "links"}:
            raise ImpairmentError(f"impairment file {path}: expected keys seed, default, links; got {sorted(d)}")
        return cls.parse(d.get("default"), d.get("links"), d.get("seed", 0))

    def with_default(self, settings: dict[str, Any], where: str = "default") -> "ImpairmentConfig":
        """This config with some default settings replaced (user names and units, as in a file)."""
        return ImpairmentConfig(replace(self.default, **_overrides(settings, where)), self.links, self.seed)

    def with_link(self, link: str, settings: dict[str, Any]) -> "ImpairmentConfig":
        """This config with a link's overrides extended (user names and units)."""
        parsed = ImpairmentConfig.parse(links={link: settings}).links[link]
        cfg = ImpairmentConfig(self.default, {**self.links, link: {**self.links.get(link, {}), **parsed}}, self.seed)
        cfg.spec(link)
        return cfg

    def duplicates(self) -> bool:
        """Whether any link of the run may deliver a message twice."""
        return self.default.duplicate > 0 or any(d.get("duplicate", 0) > 0 for d in self.links.values())

    def to_json(self) -> str:
        return json.dumps({"seed": self.seed, "default": asdict(self.default), "links": self.links})

    @classmethod
    def from_json(cls, text: str) -> "ImpairmentConfig":
        d = json.loads(text)
        return cls(LinkSpec(**d["default"]), d["links"], d["seed"])

    def spec(self, link: str) -> LinkSpec:
        """The spec of one concrete link ('world->rover/1'): default, then the link kind's
        overrides, then the rover's."""
        generic = re.sub(r"/\d+", "", link)
        s = self.default
        for name in (generic, link):
            if name in self.links:
                s = replace(s, **self.links[name])
        return s

    @property
    def active(self) -> bool:
        return self.default.active or any(self.spec(link).active for link in self.links)

    def describe(self) -> dict[str, Any]:
        """For summaries and recordings: every setting in user units."""
        def user(s: LinkSpec) -> dict[str, Any]:
            return {"delay_ms": s.delay_s * 1e3, "jitter_ms": s.jitter_s * 1e3, "jitter_dist": s.jitter_dist,
                    "loss": s.loss, "burst": [s.burst_p, s.burst_r, s.burst_loss] if s.burst_p else None,
                    "mean_loss": round(s.mean_loss, 6), "duplicate": s.duplicate, "reorder": s.reorder}
        return {"seed": self.seed, "default": user(self.default),
                "links": {link: user(self.spec(link)) for link in self.links}}


NO_IMPAIRMENT = ImpairmentConfig()


class LinkChannel:
    """One link's seeded random fate per message: the delays of the copies delivered
    (none: lost; two: duplicated)."""

    def __init__(self, spec: LinkSpec, seed: int, link: str):
        self.spec = spec
        digest = hashlib.sha256(f"{seed}:{link}".encode()).digest()
        self.rng = random.Random(int.from_bytes(digest[:8], "little"))
        self.bad = False

    def _delay(self) -> float:
        s, rng = self.spec, self.rng
        if not s.jitter_s:
            return s.delay_s
        if s.jitter_dist == "normal":
            return max(0.0, rng.gauss(s.delay_s, s.jitter_s))
        return max(0.0, s.delay_s + rng.uniform(-s.jitter_s, s.jitter_s))

    def fate(self) -> tuple[list[float], str]:
        """(delays of the delivered copies, what happened: ok | lost | duplicated | reordered)."""
        s, rng = self.spec, self.rng
        if s.burst_p:
            self.bad = (rng.random() >= s.burst_r) if self.bad else (rng.random() < s.burst_p)
        p_loss = s.burst_loss if self.bad else s.loss
        # draw every number every time, so one setting never shifts another's stream
        lost, dup, reo = rng.random() < p_loss, rng.random() < s.duplicate, rng.random() < s.reorder
        d1, d2 = self._delay(), self._delay()
        if lost:
            return [], "lost"
        if reo:
            return [d1 + s.reorder_s], "reordered"
        if dup:
            return [d1, d2], "duplicated"
        return [d1], "ok"


class DelayLine:
    """One thread per process that delivers delayed messages at their due time."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._cond = threading.Condition()
        self._seq = 0
        threading.Thread(target=self._run, name="delay-line", daemon=True).start()

    def at(self, due: float, fn: Callable[[], None]) -> None:
        with self._cond:
            self._seq += 1
            heapq.heappush(self._heap, (due, self._seq, fn))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._heap or self._heap[0][0] > time.monotonic():
                    self._cond.wait(None if not self._heap else self._heap[0][0] - time.monotonic())
                _, _, fn = heapq.heappop(self._heap)
            try:
                fn()
            except Exception:  # noqa: BLE001 - a put on a closing session: nothing to deliver to
                pass


class ImpairedPublisher:
    """A publisher whose puts meet their link's fate: lost, delayed, duplicated, reordered.
    Same `put` as zenoh.Publisher; the fates are counted per link kind."""

    def __init__(self, pub: Any, channel: LinkChannel, link: str, line: DelayLine, counts: Counter):
        self._pub, self._ch, self._line, self._counts = pub, channel, line, counts
        self._kind = re.sub(r"/\d+", "", link)

    def put(self, data: bytes, attachment: bytes | None = None) -> None:
        delays, what = self._ch.fate()
        self._counts[f"{self._kind}:{what}"] += 1
        now = time.monotonic()
        for d in delays:
            if d <= 0:
                self._pub.put(data, attachment=attachment)
            else:
                self._line.at(now + d, lambda: self._pub.put(data, attachment=attachment))

    def undeclare(self) -> None:
        self._pub.undeclare()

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
on a link meets the same fate in every rerun, whatever the timing of the others. An outage
(`--outage LINK@START+DURATION`) cuts a link, a link kind or every link out of or into one
side for a window counted from the run's first decision; the link then recovers.

The fault flags are declared once, in `FAULTS`: launch's flags (`add_fault_args`), the run's
config from their values (`impairment_from`) and the experiment's axes are derived from it, so
a new fault is one entry there (and what it does, here).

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
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from fnmatch import fnmatchcase
from functools import partial
from pathlib import Path
from typing import Any, Callable

import json5

from .cli_types import in_unit, non_negative_int, probability
from .wire import HOPS

# the link kinds (every rover's link of one kind), from the wire's one table of routes
LINKS = tuple(hop.replace("/{i}", "") for hop in HOPS.values())
JITTER_DISTS = ("uniform", "normal")
# a link kind, or one rover's link of it ('world->rover/1', 'rover/1->world')
_LINK_RE = re.compile("^(" + "|".join([re.escape(k) for k in LINKS] + [
    re.escape(hop.format(i="<i>")).replace("<i>", r"\d+") for hop in HOPS.values()]) + ")$")
# an outage's link: a link, or every link out of or into one side ('world->*', '*->rover/1'), or '*'
_SIDE = "|".join(sorted(re.escape(side.replace("/{i}", "")) + (r"(/\d+)?" if "{i}" in side else "")
                        for side in {side for hop in HOPS.values() for side in hop.split("->")}))
_OUTAGE_LINK_RE = re.compile(rf"^(\*|(\*|{_SIDE})->(\*|{_SIDE}))$")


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
    # (from, until) in s on the process's outage clock (`DelayLine.since_first`): the link carries nothing then
    outages: tuple[tuple[float, float], ...] = ()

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
        return bool(self.delay_s or self.jitter_s or self.loss or self.burst_p or self.duplicate or self.reorder
                    or self.outages)

    def down(self, t: float) -> bool:
        """Whether the link is cut at `t` on the outage clock."""
        return any(start <= t < end for start, end in self.outages)

    @property
    def mean_loss(self) -> float:
        if not self.burst_p:
            return self.loss
        bad = self.burst_p / (self.burst_p + self.burst_r)
        return self.loss * (1 - bad) + self.burst_loss * bad


# user-facing names (flags, config files) -> LinkSpec fields; durations parsed
_FIELD_ALIASES = {"delay": "delay_s", "jitter": "jitter_s", "reorder_delay": "reorder_s", "dist": "jitter_dist"}
_DURATION_FIELDS = {"delay_s", "jitter_s", "reorder_s"}
_SPEC_FIELDS = {f.name for f in fields(LinkSpec)} - {"outages"}  # an outage is no link setting: `Outage`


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


@dataclass(frozen=True)
class Outage:
    """A window in which a link carries nothing: from `start_s` for `duration_s`, counted from the run's
    first decision (each process's first message on an impaired link: a start-up's length, which depends on
    the machine, is not part of it); then the link recovers. `link` is a link, a link kind, every link out
    of or into one side (world->*, *->rover/1) or every link (*)."""

    link: str
    start_s: float
    duration_s: float

    def covers(self, link: str) -> bool:
        """Whether one concrete link ('rover/1->world') is cut by this outage."""
        return fnmatchcase(link, self.link) or fnmatchcase(re.sub(r"/\d+", "", link), self.link)

    def __str__(self) -> str:
        return f"{self.link}@{self.start_s:g}s+{self.duration_s:g}s"


def parse_outage(text: str, where: str = "--outage") -> Outage:
    """'coordinator->rover/0@1s+2s' -> Outage; ImpairmentError naming `where` and what is wrong."""
    link, at, when = text.strip().rpartition("@")
    start, plus, duration = when.partition("+")
    example = "e.g. coordinator->rover/0@1s+2s, or world->*@5s+1s for every link out of the world"
    if not at or not plus:
        raise ImpairmentError(f"{where} {text!r}: expected LINK@START+DURATION, {example}")
    if not _OUTAGE_LINK_RE.match(link) or not any(fnmatchcase(k, re.sub(r"/\d+", "", link)) for k in LINKS):
        raise ImpairmentError(f"{where} {text!r}: {link!r} names no link: use one of {', '.join(LINKS)}, one rover's "
                              "(coordinator->rover/0), every link out of or into one side (world->*, *->rover/1), or *")
    outage = Outage(link, parse_duration(start, f"{where} {text!r}: START"),
                    parse_duration(duration, f"{where} {text!r}: DURATION"))
    if outage.duration_s <= 0:
        raise ImpairmentError(f"{where} {text!r}: DURATION must be > 0")
    return outage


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
    """The impairment of a run: a default for every link kind, overrides per link
    kind or per rover's link, the seed, and the outages."""

    default: LinkSpec = LinkSpec()
    links: dict[str, dict[str, Any]] = field(default_factory=dict)  # link -> LinkSpec field overrides
    seed: int = 0
    outages: tuple[Outage, ...] = ()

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
        """A JSON5 file: {seed: 7, default: {delay: "20ms", ...}, links: {"rover->world": {loss: 0.2}},
        outages: ["world->*@5s+1s"]}."""
        try:
            d = json5.loads(Path(path).read_text())
        except OSError as e:
            raise ImpairmentError(f"impairment file {path}: {e}") from None
        except ValueError as e:
            raise ImpairmentError(f"impairment file {path} is not valid JSON5: {e}") from None
        if not isinstance(d, dict) or set(d) - {"seed", "default", "links", "outages"}:
            raise ImpairmentError(f"impairment file {path}: expected keys seed, default, links, outages; got {sorted(d)}")
        cfg = cls.parse(d.get("default"), d.get("links"), d.get("seed", 0))
        for text in d.get("outages", []):
            cfg = cfg.with_outage(parse_outage(str(text), f"impairment file {path}: outage"))
        return cfg

    def with_default(self, settings: dict[str, Any], where: str = "default") -> "ImpairmentConfig":
        """This config with some default settings replaced (user names and units, as in a file)."""
        return replace(self, default=replace(self.default, **_overrides(settings, where)))

    def with_link(self, link: str, settings: dict[str, Any]) -> "ImpairmentConfig":
        """This config with a link's overrides extended (user names and units)."""
        parsed = ImpairmentConfig.parse(links={link: settings}).links[link]
        cfg = replace(self, links={**self.links, link: {**self.links.get(link, {}), **parsed}})
        cfg.spec(link)
        return cfg

    def with_outage(self, outage: Outage) -> "ImpairmentConfig":
        """This config with one more outage."""
        return replace(self, outages=self.outages + (outage,))

    def duplicates(self) -> bool:
        """Whether any link of the run may deliver a message twice."""
        return self.default.duplicate > 0 or any(d.get("duplicate", 0) > 0 for d in self.links.values())

    def to_json(self) -> str:
        default = {k: v for k, v in asdict(self.default).items() if k in _SPEC_FIELDS}
        return json.dumps({"seed": self.seed, "default": default, "links": self.links,
                           "outages": [asdict(o) for o in self.outages]})

    @classmethod
    def from_json(cls, text: str) -> "ImpairmentConfig":
        d = json.loads(text)
        return cls(LinkSpec(**d["default"]), d["links"], d["seed"], tuple(Outage(**o) for o in d["outages"]))

    def spec(self, link: str) -> LinkSpec:
        """The spec of one concrete link ('world->rover/1'): default, then the link kind's
        overrides, then the rover's; and the windows of the outages that cut it."""
        generic = re.sub(r"/\d+", "", link)
        s = self.default
        for name in (generic, link):
            if name in self.links:
                s = replace(s, **self.links[name])
        return replace(s, outages=tuple((o.start_s, o.start_s + o.duration_s) for o in self.outages if o.covers(link)))

    @property
    def active(self) -> bool:
        return self.default.active or any(self.spec(link).active for link in self.links) or bool(self.outages)

    def describe(self) -> dict[str, Any]:
        """For summaries and recordings: every setting in user units."""
        def user(s: LinkSpec) -> dict[str, Any]:
            return {"delay_ms": s.delay_s * 1e3, "jitter_ms": s.jitter_s * 1e3, "jitter_dist": s.jitter_dist,
                    "loss": s.loss, "burst": [s.burst_p, s.burst_r, s.burst_loss] if s.burst_p else None,
                    "mean_loss": round(s.mean_loss, 6), "duplicate": s.duplicate, "reorder": s.reorder}
        return {"seed": self.seed, "default": user(self.default),
                "links": {link: user(self.spec(link)) for link in self.links},
                "outages": [{"link": o.link, "start_s": o.start_s, "duration_s": o.duration_s} for o in self.outages]}


NO_IMPAIRMENT = ImpairmentConfig()


# ---- the fault flags ---------------------------------------------------------------------------
EVERY_LINK, NAMED_LINK = "every decision link", "the links its value names"


def _from_file(cfg: ImpairmentConfig, path: Path) -> ImpairmentConfig:
    """--impair FILE: the base the later flags change (first in FAULTS, so `cfg` is still NO_IMPAIRMENT)."""
    return ImpairmentConfig.load(path)


def _setting(name: str, cfg: ImpairmentConfig, value: Any) -> ImpairmentConfig:
    return cfg.with_default({name: value}, where=FLAGS)


def _link(cfg: ImpairmentConfig, text: str) -> ImpairmentConfig:
    return cfg.with_link(*parse_link_override(text))


def _outage(cfg: ImpairmentConfig, text: str) -> ImpairmentConfig:
    return cfg.with_outage(parse_outage(text))


def _seed(cfg: ImpairmentConfig, seed: int) -> ImpairmentConfig:
    return replace(cfg, seed=seed)


@dataclass(frozen=True)
class Fault:
    """One fault flag of a run: launch's flag and help (`add_fault_args`), how its value changes the run's
    impairment (`apply`, in `impairment_from`), the links it applies to, and, where `lunarfleet experiment`
    sweeps it, the axis of that name (a field of the sweep's Point) and its default values there."""

    flag: str
    apply: Callable[[ImpairmentConfig, Any], ImpairmentConfig]
    help: str
    parse: Callable[[str], Any] | None = None  # argparse's type; None: the text, which `apply` reads (and names)
    link: str | None = EVERY_LINK  # EVERY_LINK, NAMED_LINK, or None: no link's (the seed)
    point: str | None = None  # the experiment axis and sweep Point field; None: not swept
    sweep: str = "none"  # the experiment's default values of the axis ('none': the flag not given)
    repeat: bool = False  # given once per value, each applied in turn; an experiment point's values ','-separated
    commas: bool = False  # a value holds commas: the experiment's points are ';'-separated
    options: Mapping[str, Any] = field(default_factory=dict)  # more of argparse's keywords (metavar, choices)

    @property
    def dest(self) -> str:
        return self.flag.removeprefix("--").replace("-", "_")


# applied in this order: the file first, then the default's settings, the links' overrides, the outages, the seed
FAULTS: tuple[Fault, ...] = (
    Fault("--impair", _from_file, "impairment config (JSON5: seed, default, links, outages); the flags below "
                                  "change it", parse=Path, link=NAMED_LINK, options={"metavar": "FILE"}),
    Fault("--delay", partial(_setting, "delay"), "fixed one-way delay per message, e.g. 20ms",
          point="delay", sweep="0,10ms,20ms"),
    Fault("--jitter", partial(_setting, "jitter"), "jitter around the delay, e.g. 5ms", point="jitter", sweep="0"),
    Fault("--jitter-dist", partial(_setting, "dist"), "uniform: delay +- jitter; normal: N(delay, jitter), cut at 0",
          options={"choices": JITTER_DISTS}),
    Fault("--loss", partial(_setting, "loss"), "independent loss probability per message", parse=probability,
          point="loss", sweep="0,0.05,0.1"),
    Fault("--burst", partial(_setting, "burst"), "Gilbert-Elliott bursty loss: good->bad P, bad->good R, loss in "
                                                 "the bad state H (default 1)",
          point="burst", commas=True, options={"metavar": "P,R[,H]"}),
    Fault("--duplicate", partial(_setting, "duplicate"), "probability a message is delivered twice", parse=probability),
    Fault("--reorder", partial(_setting, "reorder"), "probability a message is held back and overtaken",
          parse=probability),
    Fault("--link", _link, "per-link override, e.g. 'rover->world:loss=0.2' or 'coordinator->rover/1:delay=50ms' "
                           "(repeatable)", link=NAMED_LINK, repeat=True, options={"metavar": "LINK:K=V,..."}),
    Fault("--outage", _outage, "the link carries nothing from START for DURATION, counted from the run's first "
                               "decision, then recovers: 'coordinator->rover/0@1s+2s', or 'world->*@5s+1s' for every "
                               "link out of the world (repeatable; docs/faults.md)",
          link=NAMED_LINK, point="outage", repeat=True, options={"metavar": "LINK@START+DURATION"}),
    Fault("--impair-seed", _seed, "seed of the links' random fates (default: the file's, or 0)",
          parse=non_negative_int, link=None),
)


def add_fault_args(group: Any) -> None:
    """FAULTS' flags, into an argparse parser or group (launch's faults group)."""
    for f in FAULTS:
        options = {"help": f.help, **f.options} | ({"type": f.parse} if f.parse else {}) \
            | ({"action": "append", "default": []} if f.repeat else {})
        group.add_argument(f.flag, dest=f.dest, **options)


def impairment_from(source: object) -> ImpairmentConfig:
    """The run's impairment from the fault flags' values: `source`'s attributes by each flag's dest, as
    argparse leaves them (None, or absent: not given; a list for a repeatable flag), applied in FAULTS'
    order; ImpairmentError names a bad setting by its flag."""
    cfg = NO_IMPAIRMENT
    for f in FAULTS:
        value = getattr(source, f.dest, None)
        for v in (value or []) if f.repeat else ([] if value is None else [value]):
            cfg = f.apply(cfg, v)
    return cfg


def faults_text() -> str:
    """Which fault flags cut which links, for launch's help."""
    on = lambda where: ", ".join(f.flag for f in FAULTS if f.link == where)  # noqa: E731
    return f"link impairment: {on(EVERY_LINK)} on {EVERY_LINK} ({', '.join(LINKS)}); {on(NAMED_LINK)} on the links " \
           "their values name"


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
    """One thread per process that delivers delayed messages at their due time; and the process's
    outage clock."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._cond = threading.Condition()
        self._seq = 0
        self._first: float | None = None
        threading.Thread(target=self._run, name="delay-line", daemon=True).start()

    def since_first(self, now: float) -> float:
        """Seconds since the process's first message on an impaired link (the run's first decision, give
        or take its hops): the clock outages count on, the same in every process of the run to within
        milliseconds, however long each took to start."""
        if self._first is None:
            self._first = now
        return now - self._first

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
    """A publisher whose puts meet their link's fate: lost, delayed, duplicated, reordered, or cut
    by an outage. Same `put` as zenoh.Publisher; the fates are counted per link kind."""

    def __init__(self, pub: Any, channel: LinkChannel, link: str, line: DelayLine, counts: Counter):
        self._pub, self._ch, self._line, self._counts = pub, channel, line, counts
        self._kind = re.sub(r"/\d+", "", link)

    def put(self, data: bytes, attachment: bytes | None = None) -> None:
        delays, what = self._ch.fate()  # drawn in an outage too: the messages after it meet their usual fates
        now = time.monotonic()
        if self._ch.spec.down(self._line.since_first(now)):
            delays, what = [], "outage"
        self._counts[f"{self._kind}:{what}"] += 1
        for d in delays:
            if d <= 0:
                self._pub.put(data, attachment=attachment)
            else:
                self._line.at(now + d, lambda: self._pub.put(data, attachment=attachment))

    def undeclare(self) -> None:
        self._pub.undeclare()

"""A log-bucketed histogram (DDSketch / HdrHistogram style) of a run's response times.

A run of any length keeps its response times in memory of a fixed size instead of one number per
decision: a value v > 0 lands in bucket ceil(log(v) / log(gamma)), and a bucket answers with the one
value whose relative distance to every value it covers is at most `ACCURACY`, so each order statistic,
and any interpolation between two of them (numpy's default percentile), is known to within that
relative error. Zero has a bucket of its own, negative values mirror the positive ones, and the exact
count, sum, min and max ride along (the summary's n, mean and max are exact).

Histograms add (`merge`): an episode's, a run's, a sweep point's over its shards. Serialised
(`to_dict`) as the non-empty buckets' indices and counts, a few hundred pairs at most.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import Any

ACCURACY = 0.005  # relative error of every quantile: half the 1% promised, the rest for float rounding
_GAMMA = (1 + ACCURACY) / (1 - ACCURACY)
_LOG_GAMMA = math.log(_GAMMA)


def _index(v: float) -> int:
    """The bucket of a positive value: (gamma^(i-1), gamma^i]."""
    return math.ceil(math.log(v) / _LOG_GAMMA)


def _value(i: int) -> float:
    """The value bucket i answers with: within ACCURACY of each value it covers."""
    return 2 * _GAMMA ** i / (_GAMMA + 1)


class Histogram:
    """Counts of values by log bucket; quantiles within ACCURACY relative error."""

    def __init__(self, values: Iterable[float] = ()):
        self.n, self.sum, self.zero = 0, 0.0, 0
        self.min, self.max = math.inf, -math.inf
        self.pos: Counter[int] = Counter()
        self.neg: Counter[int] = Counter()  # by the bucket of -v
        self.extend(values)

    def add(self, v: float, count: int = 1) -> None:
        self.n += count
        self.sum += v * count
        self.min, self.max = min(self.min, v), max(self.max, v)
        if v > 0:
            self.pos[_index(v)] += count
        elif v < 0:
            self.neg[_index(-v)] += count
        else:
            self.zero += count

    def extend(self, values: Iterable[float]) -> None:
        for v in values:
            self.add(v)

    def merge(self, other: "Histogram") -> "Histogram":
        """Add `other`'s counts into this one (returned, for chaining)."""
        self.n, self.sum, self.zero = self.n + other.n, self.sum + other.sum, self.zero + other.zero
        self.min, self.max = min(self.min, other.min), max(self.max, other.max)
        self.pos.update(other.pos)
        self.neg.update(other.neg)
        return self

    def _buckets(self) -> Iterator[tuple[float, int]]:
        """(value, count) in ascending order of value."""
        for i in sorted(self.neg, reverse=True):
            yield -_value(i), self.neg[i]
        if self.zero:
            yield 0.0, self.zero
        for i in sorted(self.pos):
            yield _value(i), self.pos[i]

    def _order_stats(self, ranks: list[int]) -> dict[int, float]:
        """The value of each 0-based rank (ascending ranks), clamped to the exact min and max."""
        out: dict[int, float] = {}
        want = iter(sorted(set(ranks)))
        r = next(want, None)
        seen = 0
        for value, count in self._buckets():
            seen += count
            while r is not None and r < seen:
                out[r] = min(max(value, self.min), self.max)
                r = next(want, None)
        return out

    def quantiles(self, qs: Iterable[float]) -> list[float]:
        """numpy.percentile(values, 100 * q) for each q in [0, 1] (linear interpolation between the
        two order statistics around rank q * (n - 1)), each within ACCURACY; empty: ValueError."""
        if not self.n:
            raise ValueError("quantile of an empty histogram")
        qs = list(qs)
        spans = [(math.floor(q * (self.n - 1)), q * (self.n - 1)) for q in qs]
        stats = self._order_stats([r for lo, _ in spans for r in (lo, min(lo + 1, self.n - 1))])
        return [stats[lo] + (h - lo) * (stats[min(lo + 1, self.n - 1)] - stats[lo]) for lo, h in spans]

    def summary(self) -> dict[str, float]:
        """n, p50, p90, p99, max and mean (empty: n = 0), as `worldsim.run.summarize_us` gives them."""
        if not self.n:
            return {"n": 0}
        p50, p90, p99 = self.quantiles([0.5, 0.9, 0.99])
        return {"n": self.n, "p50": round(p50, 1), "p90": round(p90, 1), "p99": round(p99, 1),
                "max": float(self.max), "mean": round(self.sum / self.n, 1)}

    def to_dict(self) -> dict[str, Any]:
        """Compact JSON: the exact n, sum, min and max, and [bucket index, count] per non-empty bucket."""
        out: dict[str, Any] = {"accuracy": ACCURACY, "n": self.n, "sum": self.sum}
        if self.n:
            out |= {"min": self.min, "max": self.max, "zero": self.zero,
                    "pos": [[i, c] for i, c in sorted(self.pos.items())],
                    "neg": [[i, c] for i, c in sorted(self.neg.items())]}
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Histogram":
        """The histogram `to_dict` wrote; ValueError for one of another accuracy (its buckets differ)."""
        if d.get("accuracy") != ACCURACY:
            raise ValueError(f"a histogram of accuracy {d.get('accuracy')!r}, this reader buckets at {ACCURACY}")
        h = cls()
        h.n, h.sum = int(d["n"]), float(d["sum"])
        if h.n:
            h.min, h.max, h.zero = d["min"], d["max"], int(d["zero"])
            h.pos.update({int(i): int(c) for i, c in d["pos"]})
            h.neg.update({int(i): int(c) for i, c in d["neg"]})
        return h

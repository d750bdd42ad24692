"""The response-time histogram (worldsim.histogram): its p50/p90/p99 against numpy's percentiles of
the same heavy-tailed samples, within 1% relative error, whole, merged from parts and read back
from its JSON."""
from __future__ import annotations

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from worldsim.histogram import Histogram
from worldsim.run import summarize_us

QS = [0.5, 0.9, 0.99]


def heavy_tailed(seed: int, n: int, kind: str) -> np.ndarray:
    """Microsecond-like samples: lognormal, Pareto or a mix with a far tail; integers, as the fleet's are."""
    rng = np.random.default_rng(seed)
    if kind == "lognormal":
        x = rng.lognormal(7.0, 1.5, n)
    elif kind == "pareto":
        x = 200 * (1 + rng.pareto(1.1, n))
    else:
        x = np.where(rng.random(n) < 0.97, rng.normal(2000, 300, n), rng.lognormal(11, 1, n))
    return np.maximum(np.round(x), 0).astype(np.int64)


def assert_close(got: list[float], want: np.ndarray) -> None:
    for g, w in zip(got, want):
        assert abs(g - w) <= 0.01 * abs(w) + 1e-9, (got, list(want))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 3000), kind=st.sampled_from(["lognormal", "pareto", "mix"]))
def test_quantiles_within_one_percent_of_numpy(seed, n, kind):
    x = heavy_tailed(seed, n, kind)
    h = Histogram(x.tolist())
    assert_close(h.quantiles(QS), np.percentile(x, [100 * q for q in QS]))
    s, exact = h.summary(), summarize_us(x.tolist())
    assert (s["n"], s["max"], s["mean"]) == (exact["n"], exact["max"], exact["mean"])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), cuts=st.lists(st.integers(0, 2000), max_size=5))
def test_merged_parts_and_json_give_the_whole_ones_quantiles(seed, cuts):
    x = heavy_tailed(seed, 2000, "pareto")
    whole = Histogram(x.tolist())
    merged = Histogram()
    for part in np.split(x, sorted(cuts)):
        merged.merge(Histogram.from_dict(json.loads(json.dumps(Histogram(part.tolist()).to_dict()))))
    assert merged.to_dict() == whole.to_dict()
    assert merged.quantiles(QS) == whole.quantiles(QS)


def test_zero_negative_and_empty():
    x = [-500, -3, 0, 0, 1, 2, 40, 10**9]
    assert_close(Histogram(x).quantiles([0.0, 0.3, 0.5, 0.9, 1.0]), np.percentile(x, [0, 30, 50, 90, 100]))
    assert Histogram().summary() == {"n": 0}
    assert len(json.dumps(Histogram(heavy_tailed(1, 100_000, "lognormal").tolist()).to_dict())) < 20_000  # compact

"""otsm_rt.stats.Ring: window semantics, percentiles against numpy, no growth on push."""

from __future__ import annotations

import json
import math
import random
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt.stats import Ring


def filled(capacity: int, values) -> Ring:
    r = Ring(capacity)
    for v in values:
        r.push(v)
    return r


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 60),
       st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=1, max_size=200),
       st.lists(st.floats(0, 100), min_size=1, max_size=5))
def test_percentiles_match_numpy_over_the_window(capacity, values, qs):
    r = filled(capacity, values)
    window = values[-capacity:]
    expected = np.percentile(np.array(window), qs).tolist()
    got = r.percentiles(qs)
    assert got == pytest.approx(expected, rel=1e-12, abs=1e-9)
    assert r.count == len(window)
    assert r.max == max(window)
    assert r.min == min(window)
    assert r.total == len(values)
    assert r.max_all == max(values)
    assert r.values() == window
    assert r.last == values[-1]


def test_wrap_around_keeps_the_newest_samples():
    r = filled(5, range(1, 13))
    assert r.values() == [8.0, 9.0, 10.0, 11.0, 12.0]
    assert (r.count, r.total, r.max) == (5, 12, 12.0)
    assert r.percentiles([0, 50, 100]) == [8.0, 10.0, 12.0]


def test_max_all_survives_overwrite_but_window_max_does_not():
    r = Ring(3)
    r.push(1000.0)
    for v in (1.0, 2.0, 3.0):
        r.push(v)
    assert r.max == 3.0
    assert r.max_all == 1000.0


def test_summary_keys_and_values():
    data = [random.Random(7).random() for _ in range(1000)]
    r = filled(1000, data)
    s = r.summary()
    assert set(s) >= {"p50", "p90", "p99", "p999", "max", "count"}
    ref = np.percentile(data, [50, 90, 99, 99.9])
    assert [s["p50"], s["p90"], s["p99"], s["p999"]] == pytest.approx(ref.tolist())
    assert s["max"] == max(data)
    assert s["count"] == 1000
    assert s["p50"] <= s["p90"] <= s["p99"] <= s["p999"] <= s["max"]


def test_empty_ring():
    r = Ring(4)
    assert r.count == 0 and len(r) == 0 and r.total == 0
    assert all(math.isnan(x) for x in r.percentiles([50, 99]))
    assert math.isnan(r.max) and math.isnan(r.max_all) and math.isnan(r.mean())
    s = r.summary()
    assert s["count"] == 0
    assert s["p50"] is None and s["max"] is None
    json.dumps(s)  # JSON-serialisable (no NaN)


def test_clear():
    r = filled(4, [5.0, 6.0])
    r.clear()
    assert r.count == 0 and r.total == 0 and r.values() == []
    r.push(1.0)
    assert r.values() == [1.0] and r.max_all == 1.0


def test_single_sample_percentiles():
    r = filled(10, [42.0])
    assert r.percentiles([0, 50, 99.9, 100]) == [42.0] * 4


def test_mean():
    r = filled(3, [1.0, 2.0, 3.0, 10.0])
    assert r.mean() == pytest.approx(5.0)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "10", None])
def test_bad_capacity(bad):
    with pytest.raises(ValueError, match="capacity"):
        Ring(bad)


@pytest.mark.parametrize("q", [-0.1, 100.5, float("nan")])
def test_bad_percentile(q):
    with pytest.raises(ValueError, match="percentile"):
        filled(3, [1.0]).percentiles([q])


def test_push_never_grows_or_reallocates_the_buffer():
    """The per-cycle push: the same preallocated buffer, and no memory growth over many pushes."""
    r = Ring(1000)
    buf = r._buf
    addr, n = buf.buffer_info()
    x = 123.456
    for _ in range(2000):  # warm up (wrap once)
        r.push(x)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for _ in range(100_000):
            r.push(x)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert r._buf is buf and buf.buffer_info() == (addr, n)
    assert after - before < 1024  # no per-push retention (it would be >= 100_000 * 8 bytes)
    assert r.count == 1000 and r.total == 102_000

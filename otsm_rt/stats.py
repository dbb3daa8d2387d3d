"""Fixed-size ring of float samples with percentiles, for per-cycle latency/lateness figures.

Why a preallocated ``array('d')``: :meth:`Ring.push` runs once per control cycle, so it must be a
store plus index arithmetic -- no list growth, no numpy call, no allocation. Everything that
sorts (:meth:`Ring.percentiles`, :meth:`Ring.summary`) is O(n log n) and belongs off the hot
path (status reports, shutdown, benchmarks).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Sequence

__all__ = ["Ring", "count_ids", "format_id_counts", "parse_id_counts", "percentile_sorted"]

SUMMARY_QUANTILES: tuple[tuple[str, float], ...] = (
    ("p50", 50.0),
    ("p90", 90.0),
    ("p99", 99.0),
    ("p999", 99.9),
)


def percentile_sorted(values: Sequence[float], q: float) -> float:
    """Percentile ``q`` (0..100) of ascending ``values``, linear interpolation between ranks.

    Same definition as numpy's default (``method="linear"``): rank = q/100 * (n - 1).
    """
    n = len(values)
    if n == 0:
        return math.nan
    rank = q / 100.0 * (n - 1)
    lo = math.floor(rank)
    hi = min(lo + 1, n - 1)
    frac = rank - lo
    if frac == 0.0 or lo == hi:
        return float(values[lo])
    return values[lo] + (values[hi] - values[lo]) * frac


class Ring:
    """The last ``capacity`` samples, plus all-time max/total counters.

    Window statistics (:attr:`count`, :attr:`max`, :meth:`percentiles`) cover the samples still
    in the ring; :attr:`total` and :attr:`max_all` cover everything pushed since
    :meth:`clear`. Push finite numbers only (a NaN would make the order statistics meaningless).
    """

    __slots__ = ("_buf", "_cap", "_i", "_n", "_total", "_max_all", "_last")

    def __init__(self, capacity: int) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"Ring capacity must be a positive integer, got {capacity!r}")
        self._cap = capacity
        self._buf = array("d", bytes(8 * capacity))  # zero-filled, allocated once
        self._i = 0
        self._n = 0
        self._total = 0
        self._max_all = -math.inf
        self._last = math.nan

    def push(self, x: float) -> None:
        """Store one sample, overwriting the oldest once full. O(1), no allocation."""
        i = self._i
        self._buf[i] = x
        i += 1
        self._i = 0 if i == self._cap else i
        if self._n < self._cap:
            self._n += 1
        self._total += 1
        if x > self._max_all:
            self._max_all = x
        self._last = x

    def clear(self) -> None:
        """Forget all samples and the all-time counters (the buffer is kept)."""
        self._i = 0
        self._n = 0
        self._total = 0
        self._max_all = -math.inf
        self._last = math.nan

    @property
    def capacity(self) -> int:
        return self._cap

    @property
    def count(self) -> int:
        """Samples currently in the window (<= capacity)."""
        return self._n

    def __len__(self) -> int:
        return self._n

    @property
    def total(self) -> int:
        """Samples pushed since construction or :meth:`clear` (window overflow included)."""
        return self._total

    @property
    def last(self) -> float:
        """The most recent sample (NaN when empty)."""
        return self._last

    @property
    def max(self) -> float:
        """Largest sample in the window (NaN when empty). O(n)."""
        if self._n == 0:
            return math.nan
        return max(self._window())

    @property
    def min(self) -> float:
        """Smallest sample in the window (NaN when empty). O(n)."""
        if self._n == 0:
            return math.nan
        return min(self._window())

    @property
    def max_all(self) -> float:
        """Largest sample ever pushed, even if overwritten since (NaN when none). O(1)."""
        return math.nan if self._total == 0 else self._max_all

    def mean(self) -> float:
        """Mean of the window (NaN when empty). O(n)."""
        if self._n == 0:
            return math.nan
        return math.fsum(self._window()) / self._n

    def _window(self) -> array:
        if self._n < self._cap:
            return self._buf[: self._n]
        return self._buf

    def values(self) -> list[float]:
        """Window samples, oldest first (a copy)."""
        if self._n < self._cap:
            return self._buf[: self._n].tolist()
        i = self._i
        return self._buf[i:].tolist() + self._buf[:i].tolist()

    def percentiles(self, qs: Iterable[float]) -> list[float]:
        """Percentiles (each 0..100) of the window; NaN for each when empty. Sorts: off hot path."""
        qs = [float(q) for q in qs]
        for q in qs:
            if not 0.0 <= q <= 100.0:
                raise ValueError(f"percentile must be within 0..100, got {q!r}")
        if self._n == 0:
            return [math.nan] * len(qs)
        ordered = sorted(self._window())
        return [percentile_sorted(ordered, q) for q in qs]

    def summary(self) -> dict[str, float | int | None]:
        """``{p50, p90, p99, p999, max, count, total, max_all}``; None for values when empty.

        None rather than NaN so the dict serialises to valid JSON.
        """
        if self._n == 0:
            out: dict[str, float | int | None] = {k: None for k, _ in SUMMARY_QUANTILES}
            out.update(max=None, count=0, total=self._total,
                       max_all=None if self._total == 0 else self._max_all)
            return out
        ordered = sorted(self._window())
        out = {k: percentile_sorted(ordered, q) for k, q in SUMMARY_QUANTILES}
        out.update(max=ordered[-1], count=self._n, total=self._total, max_all=self._max_all)
        return out

    def __repr__(self) -> str:
        return f"Ring(capacity={self._cap}, count={self._n}, total={self._total})"


# --------------------------------------------------------------------------- frames by id


def count_ids(counts: dict[int, int], msgs: Iterable[object]) -> None:
    """Add one per message to ``counts[arbitration_id]`` (frames a node put on the bus)."""
    for m in msgs:
        aid = m.arbitration_id  # type: ignore[attr-defined]
        counts[aid] = counts.get(aid, 0) + 1


def format_id_counts(counts: dict[int, int]) -> str:
    """``{0x001: 5000, 0x006: 5}`` -> ``0x001:5000,0x006:5`` (``none`` when empty): the
    ``frames_sent``/``frames_out`` field of the stats lines, which a bench compares with what a
    recorder saw of each id."""
    return ",".join(f"0x{k:03X}:{v}" for k, v in sorted(counts.items())) or "none"


def parse_id_counts(text: str | None) -> dict[int, int]:
    """The inverse of :func:`format_id_counts`; ValueError on a malformed field."""
    if text is None or text in ("", "none"):
        return {}
    out: dict[int, int] = {}
    for item in text.split(","):
        k, sep, v = item.partition(":")
        if not sep:
            raise ValueError(f"not an id:count pair: {item!r}")
        out[int(k, 16)] = int(v)
    return out

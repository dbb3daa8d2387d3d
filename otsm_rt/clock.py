"""Monotonic clock and an absolute-deadline periodic scheduler.

Why absolute deadlines: ``sleep(period)`` after the work adds the work time and every wake-up
delay to the period, so a 1 kHz loop drifts by milliseconds per second. Sleeping until
``start + k*period`` on CLOCK_MONOTONIC (``clock_nanosleep`` with ``TIMER_ABSTIME``) keeps the
loop phase-locked to a fixed grid: lateness on one tick never shifts the next deadline. Integer
nanoseconds keep the grid exact for any number of ticks.

A tick that wakes one or more whole periods late has *missed* the grid points in between; the
scheduler counts them and resumes at the next grid point in the future, so there is never a
burst of back-to-back catch-up ticks.
"""

from __future__ import annotations

import ctypes
import errno
import os
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import NamedTuple, Protocol

__all__ = [
    "Clock",
    "FakeClock",
    "MonotonicClock",
    "PeriodicScheduler",
    "Tick",
]

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
NS_PER_S = 1_000_000_000


class Clock(Protocol):
    """What :class:`PeriodicScheduler` needs from a clock."""

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, t_ns: int) -> None: ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


def _load_clock_nanosleep() -> Callable[..., int] | None:
    """libc ``clock_nanosleep`` with argtypes set, or None where it is unavailable."""
    # CDLL(None) is the process's own symbol table, which holds libc on Linux; no ldconfig
    # subprocess at import time (ctypes.util.find_library would spawn one).
    for name in (None, "libc.so.6"):
        try:
            fn = ctypes.CDLL(name, use_errno=True).clock_nanosleep
            break
        except (OSError, AttributeError):
            continue
    else:
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec),
                   ctypes.POINTER(_Timespec)]
    fn.restype = ctypes.c_int
    return fn


_clock_nanosleep = _load_clock_nanosleep()


class MonotonicClock:
    """CLOCK_MONOTONIC: ``now_ns`` via :func:`time.monotonic_ns` (CLOCK_MONOTONIC on Linux),
    ``sleep_until_ns`` via ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)``.

    The timespec is allocated once per clock; an EINTR (a signal) retries with the same absolute
    deadline, and a Python signal handler that raises (KeyboardInterrupt) still propagates
    because control returns to the interpreter between retries. Without ``clock_nanosleep``
    (non-glibc platforms) it falls back to a relative :func:`time.sleep`.
    """

    __slots__ = ("_ts", "_ts_ref", "_fn")

    def __init__(self) -> None:
        self._ts = _Timespec()
        self._ts_ref = ctypes.pointer(self._ts)
        self._fn = _clock_nanosleep

    @property
    def uses_clock_nanosleep(self) -> bool:
        return self._fn is not None

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, t_ns: int) -> None:
        """Block until CLOCK_MONOTONIC >= ``t_ns``; returns at once for a past deadline."""
        fn = self._fn
        if fn is None:
            delay = t_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / NS_PER_S)
            return
        if t_ns <= 0:  # in the past by definition; a negative timespec would be EINVAL
            return
        ts = self._ts
        ts.tv_sec, ts.tv_nsec = divmod(t_ns, NS_PER_S)
        ref = self._ts_ref
        while True:
            rc = fn(CLOCK_MONOTONIC, TIMER_ABSTIME, ref, None)
            if rc == 0:
                return
            if rc == errno.EINTR:
                continue
            # EINVAL/ENOTSUP cannot happen for CLOCK_MONOTONIC with a valid timespec; raise rather
            # than spin.
            raise OSError(rc, f"clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME): {os.strerror(rc)}")


class FakeClock:
    """A clock the test drives: ``sleep_until_ns`` jumps time to the deadline (never back).

    Lateness injection models a slow wake-up: each sleep adds the next value from the queue
    given to :meth:`inject_lateness`, or ``lateness_fn(sleep_index)`` when set.
    """

    __slots__ = ("t", "sleeps", "_queue", "lateness_fn")

    def __init__(self, start_ns: int = 0,
                 lateness_fn: Callable[[int], int] | None = None) -> None:
        self.t = int(start_ns)
        self.sleeps = 0
        self._queue: deque[int] = deque()
        self.lateness_fn = lateness_fn

    def now_ns(self) -> int:
        return self.t

    def sleep_until_ns(self, t_ns: int) -> None:
        if t_ns > self.t:
            self.t = t_ns
        if self._queue:
            self.t += self._queue.popleft()
        elif self.lateness_fn is not None:
            self.t += int(self.lateness_fn(self.sleeps))
        self.sleeps += 1

    def advance(self, dt_ns: int) -> None:
        """Let time pass without sleeping (the loop body "working" for ``dt_ns``)."""
        if dt_ns < 0:
            raise ValueError(f"time cannot go backwards (advance by {dt_ns} ns)")
        self.t += int(dt_ns)

    def inject_lateness(self, lateness_ns: int | Iterable[int]) -> None:
        """Queue wake-up lateness for the next sleep(s), in order."""
        values = [lateness_ns] if isinstance(lateness_ns, int) else list(lateness_ns)
        for v in values:
            if v < 0:
                raise ValueError(f"lateness must be >= 0 ns, got {v}")
        self._queue.extend(int(v) for v in values)


class Tick(NamedTuple):
    """One scheduler wake-up.

    ``index`` is the grid index k (``deadline_ns == start_ns + k*period_ns``), so after missed
    periods it jumps by ``1 + missed``; ``missed`` counts the grid points this tick overslept
    (``lateness_ns // period_ns``), which the scheduler skips.
    """

    index: int
    deadline_ns: int
    woke_ns: int
    lateness_ns: int
    missed: int


class PeriodicScheduler:
    """Wake on the grid ``start_ns + k*period_ns``; count lateness and missed periods.

    ``start_ns=None`` puts the first deadline one period after construction, which leaves the
    caller a full period between creating the scheduler and the first :meth:`wait_next`.
    """

    __slots__ = ("period_ns", "clock", "start_ns", "_k", "ticks", "missed_total",
                 "last_lateness_ns", "max_lateness_ns")

    def __init__(self, period_ns: int, clock: Clock, start_ns: int | None = None) -> None:
        if isinstance(period_ns, bool) or not isinstance(period_ns, int) or period_ns <= 0:
            raise ValueError(f"period_ns must be a positive integer, got {period_ns!r}")
        self.period_ns = period_ns
        self.clock = clock
        self.start_ns = clock.now_ns() + period_ns if start_ns is None else int(start_ns)
        self._k = 0
        self.ticks = 0
        self.missed_total = 0
        self.last_lateness_ns = 0
        self.max_lateness_ns = 0

    @classmethod
    def from_period_s(cls, period_s: float, clock: Clock,
                      start_ns: int | None = None) -> PeriodicScheduler:
        """Config periods are seconds (``period_s``); the grid itself is integer ns."""
        period_ns = round(period_s * NS_PER_S)
        if not period_ns > 0:
            raise ValueError(f"period must be > 0 s, got {period_s!r}")
        return cls(period_ns, clock, start_ns)

    @property
    def next_index(self) -> int:
        return self._k

    @property
    def next_deadline_ns(self) -> int:
        return self.start_ns + self._k * self.period_ns

    def deadline_ns(self, k: int) -> int:
        return self.start_ns + k * self.period_ns

    def wait_next(self) -> Tick:
        """Sleep until the next grid point and report how late the wake-up was."""
        k = self._k
        period = self.period_ns
        deadline = self.start_ns + k * period
        clock = self.clock
        clock.sleep_until_ns(deadline)
        woke = clock.now_ns()
        lateness = woke - deadline
        missed = lateness // period if lateness >= period else 0
        self._k = k + 1 + missed
        self.ticks += 1
        self.missed_total += missed
        self.last_lateness_ns = lateness
        if lateness > self.max_lateness_ns:
            self.max_lateness_ns = lateness
        return Tick(k, deadline, woke, lateness, missed)

    def rephase(self, start_ns: int | None = None) -> None:
        """Start a new grid (after a deliberate pause); counters are kept."""
        self.start_ns = self.clock.now_ns() + self.period_ns if start_ns is None else int(start_ns)
        self._k = 0

"""otsm_rt.clock: the absolute-deadline grid, missed periods, no drift; the real clock's sleep."""

from __future__ import annotations

import random
import signal
import threading

import pytest

from otsm_rt.clock import FakeClock, MonotonicClock, PeriodicScheduler, Tick

P = 1_000_000  # 1 ms


def test_first_deadline_one_period_after_construction():
    clk = FakeClock(start_ns=5_000)
    s = PeriodicScheduler(P, clk)
    t = s.wait_next()
    assert t == Tick(index=0, deadline_ns=5_000 + P, woke_ns=5_000 + P, lateness_ns=0, missed=0)


def test_deadlines_lie_on_the_grid_even_with_work_in_the_loop():
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=10 * P)
    rng = random.Random(1)
    for k in range(500):
        t = s.wait_next()
        assert t.index == k
        assert t.deadline_ns == 10 * P + k * P
        assert t.missed == 0
        clk.advance(rng.randrange(0, P // 2))  # the loop body takes up to half a period
    assert s.ticks == 500 and s.missed_total == 0


def test_lateness_is_reported_and_does_not_shift_the_grid():
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    clk.inject_lateness([0, 300_000, 0])
    a, b, c = s.wait_next(), s.wait_next(), s.wait_next()
    assert (a.lateness_ns, b.lateness_ns, c.lateness_ns) == (0, 300_000, 0)
    assert (b.deadline_ns, c.deadline_ns) == (P, 2 * P)
    assert b.woke_ns == P + 300_000
    assert s.max_lateness_ns == 300_000 and s.last_lateness_ns == 0


def test_late_tick_counts_missed_periods_and_skips_to_the_next_future_grid_point():
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    s.wait_next()                            # k=0 on time
    clk.inject_lateness(2 * P + P // 2)      # k=1 wakes 2.5 periods late
    late = s.wait_next()
    assert late.index == 1 and late.deadline_ns == P
    assert late.lateness_ns == 2 * P + P // 2
    assert late.missed == 2                  # grid points 2 and 3 passed while asleep
    nxt = s.wait_next()
    assert nxt.index == 4 and nxt.deadline_ns == 4 * P   # phase-locked, in the future
    assert nxt.deadline_ns > late.woke_ns
    assert nxt.lateness_ns == 0 and nxt.missed == 0
    assert s.ticks == 3 and s.missed_total == 2


def test_no_catch_up_burst():
    """After a long stall, consecutive wake-ups are still at least one period apart."""
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    s.wait_next()
    clk.advance(50 * P + 1)                  # the loop body stalled for 50 periods
    ticks = [s.wait_next() for _ in range(5)]
    assert ticks[0].index == 1 and ticks[0].missed == 49   # grid points 2..50 overslept
    assert [t.index for t in ticks[1:]] == [51, 52, 53, 54]
    for prev, t in zip(ticks, ticks[1:], strict=False):
        assert t.deadline_ns > prev.woke_ns     # each next deadline lies in the future
        assert t.woke_ns - prev.woke_ns >= P - 1
        assert t.missed == 0 and t.lateness_ns == 0


@pytest.mark.parametrize(("late", "missed"), [
    (P - 1, 0), (P, 1), (P + 1, 1), (3 * P - 1, 2), (3 * P, 3),
])
def test_missed_is_floor_of_lateness_over_period(late, missed):
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    clk.inject_lateness(late)
    t = s.wait_next()
    assert t.missed == missed
    assert s.next_index == 1 + missed
    assert s.next_deadline_ns > t.woke_ns


def test_overrun_of_the_loop_body_counts_as_missed():
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    s.wait_next()
    clk.advance(int(3.2 * P))                 # work took 3.2 periods: deadline 1 long past
    t = s.wait_next()
    assert t.deadline_ns == P and t.missed == 2 and t.lateness_ns == int(2.2 * P)
    assert s.next_deadline_ns == 4 * P


def test_no_drift_over_a_million_ticks_with_jitter():
    """Random lateness below one period on every tick; the grid must stay exact.

    A relative ``sleep(period)`` loop would have drifted by the summed lateness (~hours of
    periods' worth here); an absolute grid ends exactly at start + N*period.
    """
    n = 1_000_000
    period = 999_983  # a prime, so no lucky cancellation
    rng = random.Random(42)
    jitter = [rng.randrange(0, period) for _ in range(4096)]
    clk = FakeClock(start_ns=123, lateness_fn=lambda i: jitter[i & 4095])
    s = PeriodicScheduler(period, clk, start_ns=7 * period)
    wait = s.wait_next
    off_grid = 0
    for _ in range(n):
        t = wait()
        if (t.deadline_ns - 7 * period) % period:
            off_grid += 1
    assert off_grid == 0
    assert s.ticks == n and s.missed_total == 0
    assert t.index == n - 1
    assert t.deadline_ns == 7 * period + (n - 1) * period
    assert s.max_lateness_ns == max(jitter)
    assert clk.now_ns() - t.deadline_ns == jitter[(n - 1) & 4095]


def test_rephase_starts_a_new_grid():
    clk = FakeClock()
    s = PeriodicScheduler(P, clk, start_ns=0)
    s.wait_next()
    clk.advance(10 * P + 123)
    s.rephase()
    t = s.wait_next()
    assert t.index == 0 and t.deadline_ns == 11 * P + 123
    assert t.missed == 0 and s.ticks == 2
    s.rephase(start_ns=100 * P)
    assert s.wait_next().deadline_ns == 100 * P


def test_from_period_s():
    s = PeriodicScheduler.from_period_s(0.001, FakeClock(), start_ns=0)
    assert s.period_ns == 1_000_000
    with pytest.raises(ValueError, match="period"):
        PeriodicScheduler.from_period_s(1e-12, FakeClock())


@pytest.mark.parametrize("bad", [0, -5, 1.5, True, None])
def test_bad_period(bad):
    with pytest.raises(ValueError, match="period_ns"):
        PeriodicScheduler(bad, FakeClock())


def test_fake_clock_validation():
    clk = FakeClock()
    with pytest.raises(ValueError):
        clk.advance(-1)
    with pytest.raises(ValueError):
        clk.inject_lateness(-1)
    clk.sleep_until_ns(-100)  # a past deadline never moves time backwards
    assert clk.now_ns() == 0


# ---------------------------------------------------------------- the real clock
def test_monotonic_clock_sleeps_until_the_absolute_deadline():
    clk = MonotonicClock()
    assert clk.uses_clock_nanosleep
    for _ in range(5):
        target = clk.now_ns() + 2_000_000
        clk.sleep_until_ns(target)
        assert clk.now_ns() >= target       # never early (no upper bound: noisy host)


def test_monotonic_clock_past_deadline_returns():
    clk = MonotonicClock()
    clk.sleep_until_ns(clk.now_ns() - 10_000_000)
    clk.sleep_until_ns(0)
    clk.sleep_until_ns(-5)  # never EINVAL for a negative deadline


def test_monotonic_scheduler_ticks_are_never_early():
    clk = MonotonicClock()
    s = PeriodicScheduler(500_000, clk)
    for k in range(20):
        t = s.wait_next()
        assert t.lateness_ns >= 0
        assert t.deadline_ns == s.start_ns + t.index * 500_000
        assert t.index >= k


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signals need the main thread")
def test_eintr_is_retried_until_the_deadline():
    """A signal interrupts clock_nanosleep; the sleep must resume, not return early."""
    calls = []
    old = signal.signal(signal.SIGALRM, lambda *_: calls.append(1))
    try:
        clk = MonotonicClock()
        target = clk.now_ns() + 60_000_000
        signal.setitimer(signal.ITIMER_REAL, 0.005, 0.005)  # several interruptions
        clk.sleep_until_ns(target)
        signal.setitimer(signal.ITIMER_REAL, 0)
        assert clk.now_ns() >= target
        assert calls  # the handler did run (so the sleep really was interrupted)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signals need the main thread")
def test_a_raising_signal_handler_propagates_out_of_the_sleep():
    class Stop(Exception):
        pass

    def handler(*_):
        raise Stop

    old = signal.signal(signal.SIGALRM, handler)
    try:
        clk = MonotonicClock()
        signal.setitimer(signal.ITIMER_REAL, 0.005)
        with pytest.raises(Stop):
            clk.sleep_until_ns(clk.now_ns() + 5_000_000_000)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)

"""FaultInjector on its own: each fault does what it claims, is counted, and is reproducible.

The end-to-end view (frames counted on a listener bus, detected by RxValidator) is in
tests/test_emulator.py; here the decisions themselves are checked, without a bus.
"""

from __future__ import annotations

import pytest

from otsm_rt import codec
from otsm_rt.codec import DecodeError, FaultKind, Reject
from otsm_rt.config import FaultConfig
from plant_emulator.faults import (
    CORRUPT,
    DROP,
    PASS,
    REPEAT,
    SILENT,
    FaultInjector,
    FaultPlan,
)

DT = 1e-3


def injector(seed: int | None = 7, period_s: float = DT, **faults) -> FaultInjector:
    return FaultInjector(FaultPlan.from_config(FaultConfig(**faults), period_s), period_s, seed)


def decisions(inj: FaultInjector, n: int, can_repeat: bool = True) -> list[int]:
    return [inj.decide(i, can_repeat) for i in range(n)]


def encoder_msg(counter: int = 0, position: float = 0.25):
    return codec.encode(codec.Encoder(position, -0.5, 0, counter), 3)


# ---------------------------------------------------------------------------------------------
def test_default_plan_is_inactive_and_passes_everything():
    inj = injector()
    assert not inj.plan.active
    assert set(decisions(inj, 2000)) == {PASS}
    out: list = []
    for i in range(100):
        inj.flood(i, False, out)
    assert out == []
    assert sum(inj.injected) == 0


@pytest.mark.parametrize("field,value", [
    ("drop_fraction", 0.1), ("delay_periods", 2), ("corrupt_crc_fraction", 0.1),
    ("repeat_counter_fraction", 0.1), ("silent_at_s", 1.0), ("flood_rate_hz", 10.0),
    ("ignore_commands", True),
])
def test_any_configured_fault_makes_the_plan_active(field, value):
    assert FaultPlan.from_config(FaultConfig(**{field: value}), DT).active


def test_silence_window_in_ticks():
    plan = FaultPlan.from_config(FaultConfig(silent_at_s=0.5, silent_for_s=0.25), DT)
    assert (plan.silent_from_tick, plan.silent_until_tick) == (500, 750)
    forever = FaultPlan.from_config(FaultConfig(silent_at_s=0.5, silent_for_s=0.0), DT)
    assert (forever.silent_from_tick, forever.silent_until_tick) == (500, None)
    inj = FaultInjector(forever, DT, 0)
    assert not inj.is_silent(499) and inj.is_silent(500) and inj.is_silent(10**9)


@pytest.mark.parametrize("field,kind,code", [
    ("drop_fraction", FaultKind.DROP, DROP),
    ("corrupt_crc_fraction", FaultKind.CORRUPT_CRC, CORRUPT),
    ("repeat_counter_fraction", FaultKind.REPEAT_COUNTER, REPEAT),
])
@pytest.mark.parametrize("fraction", [0.05, 0.3])
def test_fraction_is_respected_and_counted(field, kind, code, fraction):
    n = 20000
    inj = injector(seed=11, **{field: fraction})
    d = decisions(inj, n)
    hits = d.count(code)
    assert hits == inj.injected[kind]
    assert set(d) <= {PASS, code}
    # binomial: mean n*p, sd sqrt(n p (1-p)); 5 sd is a deterministic bound for a fixed seed
    sd = (n * fraction * (1 - fraction)) ** 0.5
    assert abs(hits - n * fraction) < 5 * sd


def test_same_seed_same_pattern_other_seed_other_pattern():
    kw = dict(drop_fraction=0.2, corrupt_crc_fraction=0.1, repeat_counter_fraction=0.1)
    a = decisions(injector(seed=5, **kw), 3000)
    b = decisions(injector(seed=5, **kw), 3000)
    c = decisions(injector(seed=6, **kw), 3000)
    assert a == b
    assert a != c


def test_unseeded_injector_still_injects():
    d = decisions(injector(seed=None, drop_fraction=0.5), 2000)
    assert 0 < d.count(DROP) < 2000


def test_streams_are_independent_and_one_fault_per_frame():
    """Enabling corruption/repeats never changes which frames are dropped; precedence is
    drop > repeat > corrupt, and the corrupt pattern is the same stream minus the frames a
    higher-precedence fault took."""
    n = 5000
    drop_only = decisions(injector(seed=3, drop_fraction=0.2), n)
    corrupt_only = decisions(injector(seed=3, corrupt_crc_fraction=0.2), n)
    repeat_only = decisions(injector(seed=3, repeat_counter_fraction=0.2), n)
    inj = injector(seed=3, drop_fraction=0.2, corrupt_crc_fraction=0.2,
                   repeat_counter_fraction=0.2)
    both = decisions(inj, n)
    dropped = {i for i, d in enumerate(drop_only) if d == DROP}
    repeated = {i for i, d in enumerate(repeat_only) if d == REPEAT}
    corrupted = {i for i, d in enumerate(corrupt_only) if d == CORRUPT}
    assert {i for i, d in enumerate(both) if d == DROP} == dropped
    assert {i for i, d in enumerate(both) if d == REPEAT} == repeated - dropped
    assert {i for i, d in enumerate(both) if d == CORRUPT} == corrupted - dropped - repeated
    assert (inj.injected[FaultKind.DROP] + inj.injected[FaultKind.REPEAT_COUNTER]
            + inj.injected[FaultKind.CORRUPT_CRC]) == sum(1 for d in both if d != PASS)


def test_repeat_needs_a_previous_valid_frame():
    inj = injector(repeat_counter_fraction=1.0)
    assert set(decisions(inj, 50, can_repeat=False)) == {PASS}
    assert inj.injected[FaultKind.REPEAT_COUNTER] == 0
    assert set(decisions(inj, 50, can_repeat=True)) == {REPEAT}


def test_silence_overrides_every_other_fault_and_is_counted():
    inj = injector(drop_fraction=0.5, corrupt_crc_fraction=0.5, silent_at_s=0.1,
                   silent_for_s=0.05)
    d = decisions(inj, 300)
    assert all(x == SILENT for x in d[100:150])
    assert SILENT not in d[:100] + d[150:]
    assert inj.injected[FaultKind.SILENT] == 50
    assert inj.injected[FaultKind.DROP] == d.count(DROP)


def test_corrupt_breaks_the_crc_for_certain_and_nothing_else():
    inj = injector(corrupt_crc_fraction=1.0)
    for i in range(2000):
        good = encoder_msg(i % 16, position=i * 1e-3)
        before = bytes(good.data)
        bad = inj.corrupt(good)
        assert bad.data[0] != before[0]
        assert bytes(bad.data[1:]) == before[1:]
        with pytest.raises(DecodeError) as e:
            codec.decode(bad)
        assert e.value.reason == Reject.BAD_CRC


@pytest.mark.parametrize("n", [1, 3, 10])
def test_delay_line_releases_each_frame_exactly_n_ticks_later(n):
    inj = injector(delay_periods=n)
    produced = {}
    released: dict[int, list] = {}
    for i in range(100):
        m = encoder_msg(i % 16, position=i * 1e-3) if i % 7 != 3 else None  # some ticks: none
        if m is not None:
            produced[i] = m
        out: list = []
        inj.delay(i, m, False, out)
        released[i] = out
    for i, m in produced.items():
        if i + n < 100:
            assert released[i + n] == [m]
    for i in range(100):
        if i - n not in produced:
            assert released[i] == []
    assert inj.injected[FaultKind.DELAY] == sum(1 for i in produced if i + n < 100)


def test_delay_after_missed_ticks_releases_what_fell_due():
    inj = injector(delay_periods=2)
    a, b = encoder_msg(0), encoder_msg(1)
    out: list = []
    inj.delay(0, a, False, out)
    inj.delay(1, b, False, out)
    assert out == []
    inj.delay(5, None, False, out)  # ticks 2..4 were missed: both are overdue
    assert out == [a, b]


def test_no_delay_passes_through_and_silence_suppresses():
    inj = injector()
    out: list = []
    m = encoder_msg()
    inj.delay(0, m, False, out)
    assert out == [m]
    out.clear()
    inj.delay(1, encoder_msg(1), True, out)
    assert out == []
    assert inj.injected[FaultKind.SILENT] == 1


def test_delayed_frames_falling_due_in_silence_are_suppressed_and_counted():
    inj = injector(delay_periods=3, silent_at_s=0.01, silent_for_s=0.005)  # ticks 10..14
    sent = 0
    for i in range(40):
        silent = inj.is_silent(i)
        d = inj.decide(i, True)
        m = None if d == SILENT else encoder_msg(i % 16)
        out: list = []
        inj.delay(i, m, silent, out)
        assert not (silent and out)
        sent += len(out)
    # produced: 40 - 5 silent; released in window 10..14: those of ticks 7..9 (suppressed);
    # still in the line at the end: ticks 37..39
    assert inj.injected[FaultKind.SILENT] == 5 + 3
    assert sent == inj.injected[FaultKind.DELAY] == 40 - 5 - 3 - 3


@pytest.mark.parametrize("rate,period_s", [(2500.0, 1e-3), (333.3, 1e-3), (1000.0, 1e-3),
                                           (50.0, 2.5e-4)])
def test_flood_rate_is_exact_and_spread_over_ticks(rate, period_s):
    inj = injector(period_s=period_s, flood_rate_hz=rate, flood_id=0x6AB)
    ticks = round(1.0 / period_s)
    per_tick = []
    frames = []
    for i in range(ticks):
        out: list = []
        inj.flood(i, False, out)
        per_tick.append(len(out))
        frames.extend(out)
    assert len(frames) == inj.injected[FaultKind.FLOOD] == int(rate)
    assert max(per_tick) <= int(rate * period_s) + 1  # no bursts beyond the rate
    assert all(f.arbitration_id == 0x6AB and not f.is_extended_id and f.dlc == 8
               for f in frames)


def test_flood_is_suppressed_in_silence_without_bursting_afterwards():
    inj = injector(flood_rate_hz=1000.0, silent_at_s=0.1, silent_for_s=0.1)
    counts = []
    for i in range(300):
        out: list = []
        inj.flood(i, inj.is_silent(i), out)
        counts.append(len(out))
    assert sum(counts[100:200]) == 0
    assert max(counts) == 1
    assert inj.injected[FaultKind.FLOOD] == 200


def test_counts_names_every_kind():
    inj = injector(ignore_commands=True)
    inj.ignore_command()
    inj.ignore_command()
    c = inj.counts()
    assert set(c) == {k.name.lower() for k in FaultKind}
    assert c["ignore_commands"] == 2

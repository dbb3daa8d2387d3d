"""The plant emulator in one process: EmulatorCore + run() over a bus, on both transports.

The ``transport`` fixture (tests/support/transport.py) runs each bus test on python-can's
``virtual`` bus and again on SocketCAN (vcan, marked ``vcan``). Time is a FakeClock, so a
simulated second takes milliseconds and nothing here depends on the machine's speed. A listener
bus on the same channel sees exactly what the emulator sends (each tick it reads as many frames
as the emulator sent, so a slow kernel cannot shift a frame to the next tick); a scripted
"controller" answers from the ``on_tick`` hook through a :class:`Sender`, whose ``send``
returns once the emulator's bus holds the frame, so its commands are drained at the next tick
like a real controller's. Counts of frames are compared with what the emulator claims
(``core.injected``) and with what :class:`RxValidator` detects on the receiving side.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Callable

import can
import pytest
from support.transport import FRAME_GUARD_S, Transport

from otsm_rt import codec
from otsm_rt.clock import FakeClock, PeriodicScheduler
from otsm_rt.codec import EmuFlag, EmuState, FaultKind, MsgType, Reject
from otsm_rt.config import FaultConfig, HarmonicConfig, PlantConfig
from otsm_rt.validate import RxValidator
from plant_emulator.emulator import ENCODER_CLIPPED, EmulatorCore, format_stats, run

NODE = 3
M, U = 0.1, 1.0
#: What the test's "controller" sends (the emulator sends none of these, see Bench.frames).
CONTROLLER_IDS = frozenset(codec.frame_id(NODE, t) for t in (
    MsgType.CONTROL, MsgType.FORCE_COMMAND, MsgType.SETPOINT, MsgType.CONTROLLER_STATUS,
    MsgType.CONTROLLER_REJECTS))


def make_cfg(**kw) -> PlantConfig:
    base = dict(node_id=NODE, mass=M, force_bound=U, initial_position=-1.0,
                initial_velocity=0.0, period_s=1e-3, seed=1, status_rate_hz=20.0)
    base.update(kw)
    return PlantConfig(**base)


class Rx:
    """One frame seen by the listener, with the grid index of the state it was sent at
    (``core.index``: the scheduler's tick index plus the periods that tick missed)."""

    __slots__ = ("tick", "msg", "type")

    def __init__(self, tick: int, msg: can.Message) -> None:
        self.tick = tick
        self.msg = msg
        node, self.type = codec.split_id(msg.arbitration_id) if msg.arbitration_id <= 0x7FF \
            else (None, None)


class Bench:
    """Emulator bus, listener bus and the controller's sender on *transport*, a FakeClock and a
    scheduler. The emulator's bus has no filters (what :class:`Sender` relies on)."""

    def __init__(self, cfg: PlantConfig, transport: Transport,
                 lateness: Callable[[int], int] | None = None) -> None:
        self.transport = transport
        self.emu_bus = transport.bus(receive_own_messages=False)
        self.bus = transport.bus(receive_own_messages=False)
        self.sender = transport.sender(CONTROLLER_IDS)
        self.core = EmulatorCore(cfg)
        self.period_ns = self.core.period_ns
        self.clock = FakeClock(0, lateness_fn=lateness)
        self.sched = PeriodicScheduler(self.period_ns, self.clock, start_ns=self.period_ns)
        self.frames: list[Rx] = []
        self.ticks: list = []
        self.cmd_ctr = codec.AliveCounter()
        self.commands_sent = 0

    def close(self) -> None:
        self.emu_bus.shutdown()
        self.bus.shutdown()
        self.sender.shutdown()

    def send(self, msg: can.Message) -> None:
        """Send as the controller: the emulator's next tick drains it."""
        self.sender.send(msg)

    def send_command(self, force: float, answers: int = 0, counter: int | None = None,
                     corrupt: bool = False) -> None:
        c = self.cmd_ctr.next() if counter is None else counter
        m = codec.encode(codec.ForceCommand(force, answers & 0x0F, counter=c), NODE)
        if corrupt:
            m.data[0] ^= 0x5A
        self.send(m)
        self.commands_sent += 1

    def run(self, duration_s: float, controller: Callable[[Bench, object, list[Rx]], None]
            | None = None, **kw) -> int:
        tx_errors = self.core.tx_errors

        def hook(tick, sent):
            nonlocal tx_errors
            self.ticks.append(tick)
            got = self._receive(len(sent) - (self.core.tx_errors - tx_errors))
            tx_errors = self.core.tx_errors
            self.frames.extend(got)
            if controller is not None:
                controller(self, tick, got)
        return run(self.emu_bus, self.core, self.sched, duration_s=duration_s, on_tick=hook, **kw)

    def _receive(self, n: int) -> list[Rx]:
        """The *n* frames the emulator sent this tick (the controller's own are skipped)."""
        got: list[Rx] = []
        while len(got) < n:
            m = self.bus.recv(timeout=FRAME_GUARD_S)
            assert m is not None, f"{n - len(got)} of {n} frames sent at tick {self.core.index} " \
                f"did not arrive on {self.transport}"
            if m.is_extended_id or m.arbitration_id not in CONTROLLER_IDS:
                got.append(Rx(self.core.index, m))
        return got

    # views --------------------------------------------------------------------------------
    def of(self, t: MsgType) -> list[Rx]:
        return [f for f in self.frames if f.type == t]

    def decoded(self, t: MsgType) -> list[tuple[int, object]]:
        return [(f.tick, codec.decode(f.msg)) for f in self.of(t)]


@pytest.fixture
def bench_factory(transport: Transport):
    """Benches on the test's transport, one on the bus at a time: a new one (the run under
    test after a reference run) closes the earlier ones' buses, whose frames stay readable."""
    made: list[Bench] = []

    def make(cfg: PlantConfig | None = None, **kw) -> Bench:
        for earlier in made:
            earlier.close()
        b = Bench(cfg or make_cfg(), transport, **kw)
        made.append(b)
        return b

    yield make
    for b in made:
        b.close()


def answer_each(force: Callable[[int], float] | float, until: int | None = None):
    """A controller that answers every Encoder frame (up to tick *until*) with force(tick)."""
    def ctl(b: Bench, tick, got: list[Rx]) -> None:
        if until is not None and tick.index > until:
            return
        for f in got:
            if f.type == MsgType.ENCODER:
                fr = codec.decode(f.msg)
                u = force(tick.index) if callable(force) else force
                b.send_command(u, answers=fr.counter)
    return ctl


# ---------------------------------------------------------------------------------------------
# Scheduling: frames at the period, grid deadlines, missed periods, no catch-up bursts
@pytest.mark.parametrize("period_us", [1000, 500, 250])
def test_one_encoder_frame_per_period(bench_factory, period_us):
    cfg = make_cfg(period_s=period_us * 1e-6, status_rate_hz=20.0)
    b = bench_factory(cfg)
    n = b.run(2.0)
    per_s = round(1e6 / period_us)
    assert n == 2 * per_s
    enc = b.decoded(MsgType.ENCODER)
    assert len(enc) == 2 * per_s
    # per simulated second (by the tick's grid deadline), exactly the tick rate
    by_second = Counter(int(b.sched.deadline_ns(t) - b.period_ns) // 1_000_000_000
                        for t, _ in enc)
    assert by_second == {0: per_s, 1: per_s}
    # one per tick, counters consecutive mod 16
    assert [t for t, _ in enc] == list(range(2 * per_s))
    assert all((fr.counter - prev.counter) % 16 == 1 for (_, prev), (_, fr) in
               zip(enc, enc[1:], strict=False))
    assert len(b.of(MsgType.EMULATOR_DEBUG)) == 2 * per_s
    assert len(b.of(MsgType.EMULATOR_STATUS)) == 40  # 20 Hz
    assert len(b.of(MsgType.EMULATOR_FAULTS)) == 40
    # every frame the emulator sent is valid for a receiver of this node
    v = RxValidator(NODE, [MsgType.ENCODER, MsgType.EMULATOR_DEBUG, MsgType.EMULATOR_STATUS,
                           MsgType.EMULATOR_FAULTS], max_delta=1)
    assert all(v.check(f.msg) is not None for f in b.frames)
    assert b.core.tx_frames == len(b.frames)


def test_deadlines_stay_on_the_grid_and_late_ticks_count_missed(bench_factory):
    p = 1_000_000
    late = {10: 3 * p + p // 2, 20: p // 3, 30: p, 40: 7 * p}  # sleep index -> lateness

    b = bench_factory(make_cfg(), lateness=lambda i: late.get(i, 0))
    b.run(0.2)
    ticks = b.ticks
    assert all(t.deadline_ns == b.sched.start_ns + t.index * p for t in ticks)
    assert all(t.lateness_ns == t.woke_ns - t.deadline_ns for t in ticks)
    missed = {t.index: t.missed for t in ticks if t.missed}
    # sleep 10 is grid index 10 and skips 3 points, so sleep s > 10 is index s + 3; sleep 30
    # (index 33) is exactly one period late: 1 missed; sleep 40 is index 44: 7 missed
    assert missed == {10: 3, 33: 1, 44: 7}
    assert [t.lateness_ns for t in ticks if t.index == 23] == [p // 3]
    assert b.core.missed_periods == b.sched.missed_total == 3 + 1 + 7
    assert b.core.late_ticks == 3
    # phase-locked: indices jump by 1 + missed, never a tick between grid points
    for a, c in zip(ticks, ticks[1:], strict=False):
        assert c.index == a.index + 1 + a.missed
    # no catch-up bursts: exactly one Encoder frame per wake-up, none for skipped grid points
    enc_ticks = [t for t, _ in b.decoded(MsgType.ENCODER)]
    assert enc_ticks == [t.index + t.missed for t in ticks]  # the state of the grid point now
    assert b.core.ticks == len(ticks) == 200 - 11
    assert b.core.lateness.max_all == 7 * p
    assert b.core.lateness.total == len(ticks)
    # a tick late by less than one period is late, not missed
    assert any(t.lateness_ns == p // 3 and t.missed == 0 for t in ticks)


def test_plant_time_follows_the_grid_across_missed_periods(bench_factory):
    """After missed periods the plant has integrated the skipped time: at every grid index the
    published state equals the one of a run that missed nothing (same held command, same
    time-dependent perturbation)."""
    cfg = make_cfg(perturbations=(HarmonicConfig(amplitude=0.5, omega=20.0),),
                   initial_velocity=0.5)
    ref = bench_factory(cfg)
    ref.run(0.5, controller=answer_each(0.3))
    late = {50: 5_500_000, 51: 2_000_000, 300: 40_000_000}
    lat = bench_factory(cfg, lateness=lambda i: late.get(i, 0))
    lat.run(0.5, controller=answer_each(0.3))
    assert lat.core.missed_periods == 5 + 2 + 40
    ref_enc = dict(ref.decoded(MsgType.ENCODER))
    got = lat.decoded(MsgType.ENCODER)
    assert len(got) == 500 - 47
    assert [t for t, _ in got][-1] == 499
    for t, fr in got:
        assert fr.position == pytest.approx(ref_enc[t].position, abs=1.5e-6), t
        assert fr.velocity == pytest.approx(ref_enc[t].velocity, abs=1.5e-4), t
    # the state moved a lot across the 40-period gap, so the comparison means something
    assert abs(ref_enc[341].position - ref_enc[300].position) > 1e-2
    assert lat.core.plant.t == 499 * cfg.period_s
    assert lat.core.timeouts == 0


def test_no_drift_of_the_plant_time_base_over_many_ticks():
    """10^6 ticks through the core (no bus): plant time == index * period exactly (re-anchored),
    the published Encoder frames stay one per tick."""
    cfg = make_cfg(debug_frames=False, status_rate_hz=1.0)
    core = EmulatorCore(cfg)
    p = core.period_ns
    for k in range(1_000_000):
        out = core.tick(p * (k + 1))
        assert len(out) == 1 or (k % 1000 == 0 and len(out) == 3)
    assert core.index == 999_999
    assert core.plant.t == 999_999 * cfg.period_s
    assert core.ticks == 1_000_000 and core.missed_periods == 0


# ---------------------------------------------------------------------------------------------
# Commands: ZOH, newest wins, validation, timeout
@pytest.mark.parametrize("integrator", ["zoh", "euler"])
def test_held_command_matches_the_model(bench_factory, integrator):
    """One command u, held (long timeout): x_k = x0 + a*(k dt)^2/2 exactly for ZOH, and the
    forward-Euler recursion x_k = x0 + a dt^2 k(k-1)/2 for Euler; v_k = a k dt for both."""
    u, dt = 0.4, 1e-3
    cfg = make_cfg(integrator=integrator, command_timeout_periods=10_000.0)
    b = bench_factory(cfg)

    def once(bench, tick, got):
        if tick.index == 0:
            bench.send_command(u)

    b.run(0.5, controller=once)
    a = u / M
    enc = b.decoded(MsgType.ENCODER)
    assert enc[0][1].position == pytest.approx(-1.0, abs=1e-6)
    for k, fr in enc:
        if integrator == "zoh":
            x = -1.0 + 0.5 * a * (k * dt) ** 2
        else:
            x = -1.0 + a * dt * dt * k * (k - 1) / 2
        assert fr.position == pytest.approx(x, abs=1e-6)  # codec resolution 1e-6
        assert fr.velocity == pytest.approx(a * k * dt, abs=1e-4)
    dbg = b.decoded(MsgType.EMULATOR_DEBUG)
    assert all(fr.applied_force == pytest.approx(u, abs=1e-3) for t, fr in dbg if t >= 1)
    assert b.core.commands_applied == 1
    assert not b.core.timed_out


def test_each_command_is_applied_for_exactly_the_next_period(bench_factory):
    """A controller answering every frame: the force applied over tick k is the command sent
    after tick k-1 (one period of ZOH, no extra delay), and the plant follows the model."""
    from plant_emulator.plant import Plant

    b = bench_factory(make_cfg(integrator="zoh"))
    law = lambda k: 0.9 * math.sin(0.05 * k)  # noqa: E731
    b.run(0.3, controller=answer_each(law))
    dbg = dict(b.decoded(MsgType.EMULATOR_DEBUG))
    enc = dict(b.decoded(MsgType.ENCODER))
    model = Plant(M, U, -1.0, 0.0, "zoh")
    for k in range(1, 300):
        assert dbg[k].applied_force == pytest.approx(law(k - 1), abs=1e-3)
        model.step(law(k - 1), 0.0, 1e-3)
        assert enc[k].position == pytest.approx(model.x, abs=1e-6)
    assert b.core.commands_applied == 299
    assert b.core.timeouts == 0
    assert b.core.validator.total_rejected == 0


def test_newest_valid_command_wins_and_bad_ones_are_never_applied(bench_factory):
    b = bench_factory(make_cfg(command_timeout_periods=1000.0))

    def ctl(bench, tick, got):
        if tick.index == 0:
            bench.send_command(0.1)
            bench.send_command(0.2)  # newer: this one is applied
        elif tick.index == 10:
            bench.send_command(0.9, corrupt=True)  # bad CRC: counted, never applied
        elif tick.index == 20:
            bench.send_command(0.7, counter=1)  # the counter of the 0.2 command: repeated

    b.run(0.05, controller=ctl)
    dbg = dict(b.decoded(MsgType.EMULATOR_DEBUG))
    assert all(dbg[k].applied_force == pytest.approx(0.2, abs=1e-3) for k in range(1, 50))
    assert b.core.commands_superseded == 1
    assert b.core.validator.counts[Reject.BAD_CRC] == 1
    assert b.core.validator.counts[Reject.REPEATED] == 1
    assert b.core.summary()["rejected_bad_crc"] == 1


def test_command_beyond_the_bound_is_clamped(bench_factory):
    b = bench_factory(make_cfg(command_timeout_periods=1000.0))
    b.run(0.01, controller=lambda bench, tick, got: tick.index == 0 and bench.send_command(5.0))
    dbg = dict(b.decoded(MsgType.EMULATOR_DEBUG))
    assert dbg[5].applied_force == pytest.approx(U, abs=1e-3)
    assert b.core.saturated_ticks == 9


@pytest.mark.parametrize("timeout_periods", [3.0, 5.0])
def test_command_timeout_applies_zero_and_flags_it(bench_factory, timeout_periods):
    n = int(timeout_periods)
    b = bench_factory(make_cfg(command_timeout_periods=timeout_periods))
    last = 99  # the controller answers ticks 0..99, then falls silent

    b.run(0.3, controller=answer_each(0.5, until=last))
    dbg = dict(b.decoded(MsgType.EMULATOR_DEBUG))
    enc = dict(b.decoded(MsgType.ENCODER))
    # tick 0: nothing received yet -> u = 0, flagged timeout (no command yet)
    assert enc[0].status & EmuFlag.COMMAND_TIMEOUT
    # the answer to tick 99 is applied at tick 100 and held for n periods in total
    for k in range(1, last + 1 + n):
        assert dbg[k].applied_force == pytest.approx(0.5, abs=1e-3), k
        assert not enc[k].status & EmuFlag.COMMAND_TIMEOUT
    for k in range(last + 1 + n, 300):
        assert dbg[k].applied_force == 0.0, k
        assert enc[k].status & EmuFlag.COMMAND_TIMEOUT
    # u = 0 and no perturbation: the axis coasts at constant velocity
    v_after = {enc[k].velocity for k in range(last + 1 + n, 300)}
    assert len(v_after) == 1 and v_after != {0.0}
    st = [fr for t, fr in b.decoded(MsgType.EMULATOR_STATUS) if t >= last + 1 + n]
    assert st and all(fr.state == EmuState.COMMAND_TIMEOUT and
                      fr.flags & EmuFlag.COMMAND_TIMEOUT for fr in st)
    assert b.core.timeouts == 1
    assert b.core.state == EmuState.COMMAND_TIMEOUT


def test_a_late_tick_times_out_in_the_right_sub_step():
    """Last command applied at tick 1, then a wake-up 4 periods late without a new command:
    of the 5 periods integrated, the command is held for 2 (periods 1 and 2 without a
    command) and u = 0 from the third, exactly as 5 on-time ticks would have done."""
    from plant_emulator.plant import Plant

    cfg = make_cfg(command_timeout_periods=3.0)
    core = EmulatorCore(cfg)
    p = core.period_ns
    core.tick(p)
    # 0.75 is exact in the frame's float32
    core.on_command_frames([codec.encode(codec.ForceCommand(0.75, 0, counter=0), NODE)])
    core.tick(2 * p)
    assert not core.timed_out
    core.tick(7 * p, missed=4)
    assert core.index == 6 and core.timed_out and core.timeouts == 1
    model = Plant(M, U, -1.0, 0.0, "zoh")
    for u in (0.75, 0.75, 0.75, 0.0, 0.0, 0.0):  # tick 1, then the 5 periods of the late tick
        model.step(u, 0.0, cfg.period_s)
    assert core.plant.x == model.x and core.plant.v == model.v
    assert core.u_applied == 0.0


def test_commands_resume_after_a_timeout_with_a_fresh_counter(bench_factory):
    """After a timeout a restarted controller (counter jumps) is accepted at once -- with the
    re-arming and the staleness check off (arm_commands 1, any age); the defaults are below."""
    b = bench_factory(make_cfg(arm_commands=1, stale_command_periods=16.0))

    def ctl(bench, tick, got):
        if tick.index < 50:
            answer_each(0.3)(bench, tick, got)
        elif tick.index == 100:
            bench.cmd_ctr = codec.AliveCounter(9)  # a new process: counter starts elsewhere
            bench.send_command(-0.4)
        elif tick.index > 100:
            answer_each(-0.4)(bench, tick, got)

    b.run(0.2, controller=ctl)
    dbg = dict(b.decoded(MsgType.EMULATOR_DEBUG))
    assert dbg[60].applied_force == 0.0
    assert dbg[101].applied_force == pytest.approx(-0.4, abs=1e-3)
    assert b.core.validator.total_rejected == 0
    assert b.core.timeouts == 1
    assert b.core.state == EmuState.RUNNING


def test_before_the_first_command_the_plant_holds_with_zero_force(bench_factory):
    b = bench_factory(make_cfg())
    b.run(0.1)
    enc = b.decoded(MsgType.ENCODER)
    assert all(fr.position == pytest.approx(-1.0, abs=1e-6) and fr.velocity == 0.0
               for _, fr in enc)
    assert all(fr.status & EmuFlag.COMMAND_TIMEOUT for _, fr in enc)
    assert b.core.never_commanded and b.core.timed_out
    assert b.core.timeouts == 0  # not an event: nothing was lost
    assert b.core.timeout_ticks == 100


# ---------------------------------------------------------------------------------------------
# Fault injection: what the listener sees is exactly what the emulator claims
def encoder_validator() -> RxValidator:
    return RxValidator(NODE, [MsgType.ENCODER], max_delta=15)


def test_drop_shows_as_missing_counters(bench_factory):
    b = bench_factory(make_cfg(faults=FaultConfig(drop_fraction=0.2)))
    b.run(2.0)
    dropped = b.core.injected[FaultKind.DROP]
    enc = b.decoded(MsgType.ENCODER)
    assert dropped > 0
    assert len(enc) + dropped == 2000
    gaps = [(fr.counter - prev.counter) % 16 - 1
            for (_, prev), (_, fr) in zip(enc, enc[1:], strict=False)]
    # a run of >= 16 drops would alias; with this seed it does not happen (checked, not hoped)
    ticks = [t for t, _ in enc]
    assert max(c - a for a, c in zip(ticks, ticks[1:], strict=False)) < 16
    assert sum(gaps) + ticks[0] == dropped
    v = encoder_validator()
    assert all(v.check(f.msg) is not None for f in b.of(MsgType.ENCODER))
    assert v.lost_frames + ticks[0] == dropped


def test_corrupt_crc_frames_fail_validation_as_injected(bench_factory):
    b = bench_factory(make_cfg(faults=FaultConfig(corrupt_crc_fraction=0.1)))
    b.run(2.0)
    v = encoder_validator()
    for f in b.of(MsgType.ENCODER):
        v.check(f.msg)
    injected = b.core.injected[FaultKind.CORRUPT_CRC]
    assert injected > 0
    assert v.counts[Reject.BAD_CRC] == injected
    assert v.total_rejected == injected
    assert v.accepted == 2000 - injected
    # every corrupted frame is also one lost frame when the next good one arrives
    trailing = 0
    for f in reversed(b.of(MsgType.ENCODER)):
        try:
            codec.decode(f.msg)
            break
        except codec.DecodeError:
            trailing += 1
    assert v.lost_frames == injected - trailing


def test_repeated_counters_are_detected_as_repeated(bench_factory):
    b = bench_factory(make_cfg(faults=FaultConfig(repeat_counter_fraction=0.1)))
    b.run(2.0)
    v = encoder_validator()
    for f in b.of(MsgType.ENCODER):
        v.check(f.msg)
    injected = b.core.injected[FaultKind.REPEAT_COUNTER]
    assert injected > 0
    assert v.counts[Reject.REPEATED] == injected == v.total_rejected
    assert v.lost_frames == 0  # a repeat does not consume a counter
    assert len(b.of(MsgType.ENCODER)) == 2000


def test_all_random_faults_together_are_each_detected(bench_factory):
    faults = FaultConfig(drop_fraction=0.05, corrupt_crc_fraction=0.05,
                         repeat_counter_fraction=0.05)
    b = bench_factory(make_cfg(faults=faults))
    b.run(3.0)
    v = encoder_validator()
    for f in b.of(MsgType.ENCODER):
        v.check(f.msg)
    inj = b.core.injected
    assert min(inj[FaultKind.DROP], inj[FaultKind.CORRUPT_CRC],
               inj[FaultKind.REPEAT_COUNTER]) > 0
    assert v.counts[Reject.BAD_CRC] == inj[FaultKind.CORRUPT_CRC]
    assert v.counts[Reject.REPEATED] == inj[FaultKind.REPEAT_COUNTER]
    assert len(b.of(MsgType.ENCODER)) == 3000 - inj[FaultKind.DROP]


@pytest.mark.parametrize("n", [1, 5])
def test_delay_sends_each_frame_n_periods_late(bench_factory, n):
    cfg = make_cfg(perturbations=(HarmonicConfig(amplitude=0.5, omega=20.0),))
    ref = bench_factory(cfg)
    ref.run(0.5)
    b = bench_factory(dataclasses.replace(cfg, faults=FaultConfig(delay_periods=n)))
    b.run(0.5)
    ref_enc = {f.tick: bytes(f.msg.data) for f in ref.of(MsgType.ENCODER)}
    got = {f.tick: bytes(f.msg.data) for f in b.of(MsgType.ENCODER)}
    assert sorted(got) == list(range(n, 500))
    assert all(got[k] == ref_enc[k - n] for k in got)
    assert b.core.injected[FaultKind.DELAY] == 500 - n
    # the other frames are not delayed
    assert len(b.of(MsgType.EMULATOR_DEBUG)) == 500


def test_silence_window_has_no_frames_at_all(bench_factory):
    cfg = make_cfg(faults=FaultConfig(silent_at_s=0.5, silent_for_s=0.2, flood_rate_hz=100.0))
    ref = bench_factory(make_cfg())
    ref.run(1.0, controller=answer_each(0.2))
    b = bench_factory(cfg)
    b.run(1.0, controller=answer_each(0.2))
    assert not [f for f in b.frames if 500 <= f.tick < 700]
    enc_ticks = [f.tick for f in b.of(MsgType.ENCODER)]
    assert enc_ticks == list(range(500)) + list(range(700, 1000))
    assert b.core.injected[FaultKind.SILENT] == 200
    assert len([f for f in b.frames if f.msg.arbitration_id == 0x7FF]) == 100 - 20
    # the plant kept running (and kept receiving nothing: the controller only answers frames)
    enc = dict(b.decoded(MsgType.ENCODER))
    assert enc[700].status & EmuFlag.COMMAND_TIMEOUT
    assert enc[700].position != enc[499].position
    # alive counter kept running through the silence (firmware does)
    assert (enc[700].counter - enc[499].counter) % 16 == 201 % 16


def test_silence_for_the_rest_of_the_run(bench_factory):
    b = bench_factory(make_cfg(faults=FaultConfig(silent_at_s=0.1, silent_for_s=0.0)))
    b.run(0.5)
    assert max(f.tick for f in b.frames) == 99
    assert b.core.state == EmuState.SILENT
    assert b.core.injected[FaultKind.SILENT] == 400


@pytest.mark.parametrize("rate", [250.0, 3000.0])
def test_flood_rate(bench_factory, rate):
    b = bench_factory(make_cfg(faults=FaultConfig(flood_rate_hz=rate, flood_id=0x7F0)))
    b.run(2.0)
    flood = [f for f in b.frames if f.msg.arbitration_id == 0x7F0]
    assert len(flood) == b.core.injected[FaultKind.FLOOD] == int(2 * rate)
    per_s = Counter(f.tick // 1000 for f in flood)
    assert per_s == {0: int(rate), 1: int(rate)}
    # a controller validating its inputs would reject them as unknown
    v = RxValidator(NODE, [MsgType.ENCODER])
    assert v.check(flood[0].msg) is None and v.last_reason == Reject.UNKNOWN_ID


def test_ignore_commands(bench_factory):
    b = bench_factory(make_cfg(faults=FaultConfig(ignore_commands=True)))
    b.run(0.5, controller=answer_each(0.8))
    dbg = b.decoded(MsgType.EMULATOR_DEBUG)
    assert all(fr.applied_force == 0.0 for _, fr in dbg)
    assert b.commands_sent == 500
    # the answer to the last tick is never drained
    assert b.core.injected[FaultKind.IGNORE_COMMANDS] == b.commands_sent - 1
    assert b.core.commands_applied == 0 and b.core.commands_received == 0
    st = b.decoded(MsgType.EMULATOR_STATUS)
    assert all(fr.flags & EmuFlag.IGNORING_COMMANDS and fr.state == EmuState.COMMAND_TIMEOUT
               for _, fr in st)


def test_injected_counts_are_published_in_emulator_faults_frames(bench_factory):
    faults = FaultConfig(drop_fraction=0.1, corrupt_crc_fraction=0.1, flood_rate_hz=50.0)
    b = bench_factory(make_cfg(faults=faults))
    b.run(1.0)
    # round robin over FaultKind at the status rate; counts only grow
    seen: dict[int, list[int]] = {}
    for _, fr in b.decoded(MsgType.EMULATOR_FAULTS):
        seen.setdefault(int(fr.kind), []).append(fr.count)
    assert set(seen) == {int(k) for k in FaultKind}
    assert all(c == sorted(c) for c in seen.values())
    # the frames sent at stop carry every final count
    final = {}
    for m in b.core.stop():
        fr = codec.decode(m)
        if isinstance(fr, codec.EmulatorFaults):
            final[fr.kind] = fr.count
        else:
            assert fr.state == EmuState.STOPPED
    assert final == {k: b.core.injected[k] for k in FaultKind}
    s = b.core.summary()
    assert s["injected_drop"] == b.core.injected[FaultKind.DROP] > 0
    assert s["injected_flood"] == 50
    line = format_stats(s)
    assert line.startswith("event=stats ticks=1000 missed_periods=0 ")
    assert f"injected_corrupt_crc={b.core.injected[FaultKind.CORRUPT_CRC]}" in line


# ---------------------------------------------------------------------------------------------
# Status frames, ranges, loop control
def test_status_frames_report_missed_periods_and_lateness(bench_factory):
    late = {120: 2_500_000}
    b = bench_factory(make_cfg(), lateness=lambda i: late.get(i, 0))
    b.run(0.5)
    st = b.decoded(MsgType.EMULATOR_STATUS)
    assert [t for t, _ in st] == [0, 50, 100, 150, 200, 250, 300, 350, 400, 450]
    worst = max(fr.lateness_max_us for _, fr in st)
    assert worst == 2500
    assert [fr.lateness_max_us for t, fr in st if t == 150] == [2500]  # window since last
    assert st[-1][1].missed_periods == 2


def test_out_of_range_measurement_is_clipped_and_flagged(bench_factory):
    b = bench_factory(make_cfg(initial_position=200.0, initial_velocity=-80.0))
    b.run(0.01)
    enc = b.decoded(MsgType.ENCODER)
    assert len(enc) == 10
    assert all(fr.status & ENCODER_CLIPPED for _, fr in enc)
    assert enc[0][1].position == pytest.approx(codec.POSITION_MAX, abs=1e-6)
    assert enc[0][1].velocity == pytest.approx(codec.VELOCITY_MIN, abs=1e-4)
    assert b.core.encoder_clipped == 10


def test_stop_event_ends_the_loop(bench_factory):
    import threading

    stop = threading.Event()
    b = bench_factory(make_cfg())
    n = b.run(None, controller=lambda bench, tick, got: tick.index == 41 and stop.set(),
              stop=stop)
    assert n == 42


class FlakyBus(can.BusABC):
    """Every third send fails like a full SocketCAN queue (ENOBUFS); every fifth receive fails
    like an interface that went down (ENETDOWN)."""

    def __init__(self) -> None:
        super().__init__(channel="flaky")
        self.sent = 0
        self.calls = 0
        self.recv_calls = 0
        self.recv_failures = 0

    def send(self, msg, timeout=None):
        self.calls += 1
        if self.calls % 3 == 0:
            raise can.CanOperationError("Transmit buffer full", error_code=105)
        self.sent += 1

    def _recv_internal(self, timeout):
        self.recv_calls += 1
        if self.recv_calls % 5 == 0:
            self.recv_failures += 1
            raise can.CanOperationError("Network is down", error_code=100)
        return None, False


def test_send_and_receive_failures_are_counted_not_fatal():
    core = EmulatorCore(make_cfg(status_rate_hz=1.0))
    bus = FlakyBus()
    sched = PeriodicScheduler(core.period_ns, FakeClock(), start_ns=core.period_ns)
    assert run(bus, core, sched, duration_s=0.3) == 300
    assert core.tx_errors == bus.calls - bus.sent > 0
    assert core.tx_frames == bus.calls
    assert core.rx_errors == bus.recv_failures == 60
    bus.shutdown()


# ---------------------------------------------------------------------------------------------
# Closed loop with the real controller core: the bus loop is the reference discretisation
def test_closed_loop_with_the_controller_reproduces_the_offline_simulation(bench_factory):
    """Emulator + ControllerCore over the virtual bus, scenario "harmonic" (Euler, 1 kHz).
    The controller answers Encoder frame k before tick k+1, so the loop is the discrete
    recursion of the reference example with no extra sample of delay: during the reaching
    phase the positions equal otsm-sim's to the codec's resolution (one sample of delay would
    put them ~1e-3 apart), and the run settles like the simulation."""
    from otsm_rt.config import load_scenario
    from otsm_rt.controller import ControllerCore
    from otsm_tools.sim.engine import settling_time, simulate

    sc = load_scenario("harmonic")
    sim = simulate(sc, duration_s=1.5)
    cfg = dataclasses.replace(sc.plant, node_id=NODE)
    ctl_cfg = dataclasses.replace(sc.controller, node_id=NODE)
    b = bench_factory(cfg)
    ctl = ControllerCore(ctl_cfg, auto_enable=True, now=0.0)
    forces: list[float] = []

    def controller(bench, tick, got):
        now = tick.deadline_ns / 1e9
        for f in got:
            for out in ctl.on_message(f.msg, now):
                fr = codec.decode(out)
                if isinstance(fr, codec.ForceCommand):
                    forces.append(fr.force)
                bench.send(out)

    b.run(1.5, controller=controller)
    enc = dict(b.decoded(MsgType.ENCODER))
    assert len(enc) == 1500 and b.core.commands_applied == 1499
    assert all(abs(u) <= U for u in forces)
    first_switch = next(k for k in range(1, 1500) if sim.u[k] != sim.u[k - 1])
    assert first_switch > 100
    for k in range(first_switch):
        assert enc[k].position == pytest.approx(sim.x[k], abs=1e-6), k
    xs = [enc[k].position for k in range(1500)]
    t = [k * 1e-3 for k in range(1500)]
    import numpy as np

    ts_emu = settling_time(np.asarray(t), np.asarray(xs), 1e-2)
    ts_sim = settling_time(sim.t, sim.x1, 1e-2)
    assert ts_emu is not None and ts_sim is not None
    assert ts_emu == pytest.approx(ts_sim, abs=5e-3)
    assert abs(xs[-1]) < 1e-2
    assert b.core.timeouts == 0 and b.core.validator.total_rejected == 0


# ---------------------------------------------------------------------------------------------
# The drive disarms itself: re-arming after a timeout, stale answers refused
class CoreRig:
    """An EmulatorCore driven tick by tick without a bus; commands answer its Encoder frames."""

    def __init__(self, **kw) -> None:
        self.core = EmulatorCore(make_cfg(**kw))
        self.ctr = codec.AliveCounter()
        self.encoders: list = []  # (grid index, decoded Encoder)

    def tick(self) -> list:
        out = [codec.decode(m) for m in self.core.tick()]
        enc = [f for f in out if isinstance(f, codec.Encoder)]
        self.encoders += [(self.core.index, f) for f in enc]
        return out

    def answer(self, force: float, back: int = 0, counter: int | None = None) -> None:
        """Answer the Encoder frame sent *back* ticks ago."""
        _, enc = self.encoders[-1 - back]
        c = self.ctr.next() if counter is None else counter
        self.core.on_command_frames([codec.encode(codec.ForceCommand(force, enc.counter,
                                                                     counter=c), NODE)])


def test_after_a_timeout_the_drive_waits_for_n_fresh_in_sequence_commands():
    rig = CoreRig()  # arm_commands 3, command_timeout 3, stale_command_periods 3
    rig.tick()
    for _ in range(5):  # armed at start: the first command acts at once
        rig.answer(0.5)
        rig.tick()
        assert rig.core.u_applied == 0.5
    for _ in range(4):  # no command: timed out, disarmed
        rig.tick()
    assert rig.core.timed_out and rig.core.timeouts == 1 and rig.core.u_applied == 0.0
    rig.answer(0.5)
    rig.tick()
    rig.answer(0.5)
    rig.tick()
    assert rig.core.u_applied == 0.0 and rig.core.arming_refused == 2  # two of three
    jump = (rig.ctr.peek + 5) % 16
    rig.answer(0.5, counter=jump)  # a counter jump (a restarted controller): rejected, re-sync
    rig.ctr = codec.AliveCounter((jump + 1) % 16)
    rig.tick()
    assert rig.core.validator.counts[Reject.WRONG_SEQUENCE] == 1
    for _ in range(2):  # the run starts over: two more refused ...
        rig.answer(0.5)
        rig.tick()
    assert rig.core.u_applied == 0.0 and rig.core.rearms == 0 and rig.core.arming_refused == 4
    rig.answer(0.5)  # ... the third in sequence: armed, applied
    rig.tick()
    assert rig.core.u_applied == 0.5 and rig.core.rearms == 1
    enc = rig.encoders[-1][1]
    assert not enc.status & codec.DriveStatus.COMMAND_TIMEOUT


def test_a_command_answering_a_stale_sample_is_refused_counted_and_flagged():
    rig = CoreRig()
    rig.tick()
    for _ in range(6):
        rig.answer(0.5)
        rig.tick()
    rig.answer(-0.5, back=2)  # acts 3 ticks after its sample: fresh enough
    rig.tick()
    assert rig.core.u_applied == -0.5 and rig.core.stale_commands == 0
    rig.answer(0.25, back=3)  # 4 ticks: refused, the held command stays
    rig.tick()
    assert rig.core.u_applied == -0.5 and rig.core.stale_commands == 1
    assert rig.encoders[-1][1].status & codec.DriveStatus.STALE_COMMANDS
    assert rig.core.summary()["stale_commands"] == 1
    rig.answer(0.25)
    rig.tick()
    assert not rig.encoders[-1][1].status & codec.DriveStatus.STALE_COMMANDS


def test_a_burst_of_stale_commands_after_a_controller_stall_never_reaches_the_plant():
    """The old FIFO controller after a 12-period stall: 12 answers at once, oldest first.
    (Shorter than 16 periods: a 4-bit Answers counter cannot tell an answer 16 older.)"""
    rig = CoreRig()
    rig.tick()
    for _ in range(5):
        rig.answer(0.5)
        rig.tick()
    for _ in range(12):  # the controller is stalled: the drive times out
        rig.tick()
    assert rig.core.timed_out
    ctr = rig.ctr
    burst = [codec.encode(codec.ForceCommand(-1.0, enc.counter, counter=ctr.next()), NODE)
             for _, enc in rig.encoders[-12:]]
    rig.core.on_command_frames(burst)
    rig.tick()
    # only the fresh tail of the burst (answers to the last 3 frames) counts: two arm the
    # drive, the third -- the answer to the newest sample -- is the first applied
    assert rig.core.stale_commands == 9 and rig.core.arming_refused == 2
    assert rig.core.rearms == 1 and rig.core.commands_applied == 6
    assert rig.core.u_applied == -1.0
    assert rig.core.last_answers == rig.encoders[-2][1].counter  # newest before this tick

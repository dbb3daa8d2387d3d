"""Time-aware safety of the controller core, with scripted kernel timestamps (issue 12).

Frames carry ``msg.timestamp`` on the test's clock (``clock_offset`` 0): the arrival the
freshness and drain logic judge. No real time anywhere; every figure is counted.
"""

from __future__ import annotations

import errno
import random

import can
import pytest

from otsm_rt import codec
from otsm_rt import supervision as sv
from otsm_rt.bus import error_reasons
from otsm_rt.codec import ControlCmd, DriveStatus, Fault, LinkState, MsgType, State
from otsm_rt.config import ControllerConfig, WatchdogConfig
from otsm_rt.controller import REOPEN_BACKOFF_S, ControllerCore, run

M, U, DT = 0.1, 1.0, 1e-3


def core_of(**wd) -> ControllerCore:
    cfg = ControllerConfig(mass=M, force_bound=U, period_s=DT, watchdog=WatchdogConfig(**wd))
    return ControllerCore(cfg, auto_enable=True, now=0.0)


class Feed:
    """Encoder frames stamped at their arrival, delivered in batches as one wake-up drains."""

    def __init__(self, core: ControllerCore) -> None:
        self.core = core
        self.ctr = codec.AliveCounter()

    def enc(self, t: float, x: float = -0.5, v: float = 0.0, status: int = 0,
            counter: int | None = None) -> can.Message:
        c = self.ctr.next() if counter is None else counter
        m = codec.encode(codec.Encoder(x, v, status, c), 0)
        m.timestamp = t
        return m

    def batch(self, msgs: list[can.Message], now: float) -> list:
        out = self.core.on_frames([(self.core.arrival(m, now), m) for m in msgs], now)
        return [codec.decode(m) for m in out]


def cmds(frames: list) -> list:
    return [f for f in frames if isinstance(f, codec.ForceCommand)]


def test_a_queued_burst_is_answered_once_with_the_newest_frame():
    core = core_of()
    f = Feed(core)
    assert cmds(f.batch([f.enc(0.0)], 0.0))[0].answers == 0
    # the loop was away 200 ms: 200 frames queued, the newest arrived 0.3 ms ago
    burst = [f.enc(0.001 * k) for k in range(1, 201)]
    out = cmds(f.batch(burst, 0.2003))
    assert len(out) == 1
    assert out[0].answers == codec.decode(burst[-1]).counter and not out[0].safe
    assert core.superseded == 199 and core.cycles == 2 and core.stale == 0
    assert core.validator.lost_frames == 0  # every queued frame was validated, in order
    assert core.overruns == 1  # the oldest frame waited 199 ms > the 10 ms feedback timeout
    assert core.state == State.ACTIVE


def test_frames_older_than_the_max_age_never_produce_an_active_command():
    core = core_of()  # max_feedback_age_periods 2, stale_max 3
    f = Feed(core)
    f.batch([f.enc(0.0)], 0.0)
    rng = random.Random(12)
    active_ages = []
    t = 0.0
    for _ in range(500):
        t += DT
        age = rng.choice((0.0, 0.5e-3, 1.9e-3, 2.1e-3, 5e-3))
        out = cmds(f.batch([f.enc(t - age)], t))
        for c in out:
            if not c.safe:
                active_ages.append(age)
        if core.state != State.ACTIVE:
            break
    assert active_ages and max(active_ages) <= core.max_age
    assert core.stale > 0


def test_a_run_of_stale_frames_is_feedback_stale_with_the_safe_command_at_once():
    core = core_of()
    f = Feed(core)
    f.batch([f.enc(0.0)], 0.0)
    assert not cmds(f.batch([f.enc(0.001)], 0.005))  # 4 ms old: counted, not answered
    assert not cmds(f.batch([f.enc(0.002)], 0.006))
    assert core.stale == 2 and core.state == State.ACTIVE
    out = cmds(f.batch([f.enc(0.003)], 0.007))
    assert core.faults == Fault.FEEDBACK_STALE and core.state == State.FAULT
    assert len(out) == 1 and out[0].safe and out[0].force == 0.0 and out[0].fault
    # fresh again: answered (safe, latched), and CLEAR_FAULT brings it back
    assert cmds(f.batch([f.enc(0.008)], 0.008))[0].safe
    ctl = codec.encode(codec.Control(ControlCmd.CLEAR_FAULT), 0)
    f.batch([ctl], 0.008)
    assert core.state == State.ACTIVE and core.faults == 0


def test_the_watchdog_runs_on_the_arrival_of_the_newest_frame():
    core = core_of()
    f = Feed(core)
    f.batch([f.enc(0.0)], 0.0)
    core.on_timer(0.0)  # the first status frames
    # the loop takes a frame out 0.9 ms after it arrived: the deadline is arrival + timeout,
    # not "taken out" + timeout
    f.batch([f.enc(0.002)], 0.002 + 0.0009)
    core.on_timer(0.002 + core.timeout - 1e-6)
    assert core.faults == 0
    core.on_timer(0.002 + core.timeout)
    assert core.faults == Fault.FEEDBACK_TIMEOUT


def test_a_loop_late_on_its_own_timer_counts_an_overrun():
    core = core_of()
    core.on_loop_gap(0.005, 0.0)
    assert core.overruns == 0
    core.on_loop_gap(0.2, 0.0)
    assert core.overruns == 1 and core.overrun_max_ms == pytest.approx(200.0)
    st = core.stats()
    assert st["overruns"] == 1
    health = [codec.decode(m) for m in core.on_timer(1.0)
              if m.arbitration_id == codec.frame_id(0, MsgType.CONTROLLER_HEALTH)]
    assert health[0].overruns == 1


# ------------------------------------------------------------------ E2E link supervision
def test_link_supervisor_states_and_recovery_with_hysteresis():
    link = sv.LinkSupervisor(window=10, max_error=4, max_nodata=5)
    assert link.state is LinkState.INIT
    assert link.push(sv.OK) is LinkState.VALID
    for _ in range(3):
        assert link.push(sv.ERROR) is LinkState.VALID
    assert link.push(sv.ERROR) is LinkState.INVALID  # 4 of the last 10
    for _ in range(4):
        link.push(sv.OK)
    assert link.state is LinkState.INVALID  # window: 4 errors still (hysteresis: <= 2 needed)
    for _ in range(3):
        link.push(sv.OK)
    assert link.errors == 3 and link.state is LinkState.INVALID
    link.push(sv.OK)
    assert link.errors == 2 and link.state is LinkState.VALID
    assert link.push(sv.NODATA, 5) is LinkState.NODATA  # missing data, told apart
    assert link.errors <= 2
    link.push(sv.OK, 10)
    assert link.state is LinkState.VALID and link.nodata == 0
    off = sv.LinkSupervisor(window=10, max_error=4, max_nodata=0)
    assert off.push(sv.NODATA, 10) is LinkState.INIT  # NODATA not judged: no OK yet
    with pytest.raises(ValueError):
        sv.LinkSupervisor(window=10, max_error=11)


def _lossy_run(core: ControllerCore, frames: int, crc: float, drop: float, seed: int) -> None:
    f = Feed(core)
    rng = random.Random(seed)
    t = 0.0
    for _ in range(frames):
        t += DT
        m = f.enc(t)  # the counter is consumed whatever happens (as drive firmware does)
        r = rng.random()
        if r < drop:
            core.on_timer(t) if t >= core.next_deadline() else None
            continue
        if r < drop + crc:
            m.data[0] ^= 0x5A
        f.batch([m], t)
        if t >= core.next_deadline():
            core.on_timer(t)


def test_five_percent_crc_errors_and_ten_percent_drops_ride_through():
    core = core_of()
    _lossy_run(core, 20000, crc=0.05, drop=0.10, seed=7)
    assert core.state == State.ACTIVE and core.faults == 0
    v = core.validator
    assert v.counts[codec.Reject.BAD_CRC] > 500 and v.lost_frames > 1500
    assert core.feedback_link.state is LinkState.VALID


def test_the_old_thresholds_latched_on_the_same_link():
    """The same link against the old defaults (3 periods, 10 of 100): it trips."""
    core = core_of(feedback_timeout_periods=3.0, reject_max=10)
    _lossy_run(core, 20000, crc=0.05, drop=0.10, seed=7)
    assert core.state == State.FAULT


def test_a_babbling_node_and_a_dead_link_still_take_the_axis_safe():
    core = core_of()
    f = Feed(core)
    for k in range(50):
        f.batch([f.enc(k * DT)], k * DT)
    t = 0.05
    n = 0
    while core.state == State.ACTIVE:  # garbage on our Encoder id, 10 kHz
        t += 1e-4
        m = f.enc(t, counter=n % 16)
        m.data[0] ^= 0xFF
        f.batch([m], t)
        n += 1
    assert n == core.cfg.watchdog.reject_max and core.faults == Fault.REJECT_RATE
    assert core.feedback_link.state is LinkState.INVALID
    ctl = codec.encode(codec.Control(ControlCmd.CLEAR_FAULT), 0)
    f.batch([ctl], t)
    assert core.state == State.FAULT  # refused: the link is still INVALID
    # dead link on a second axis core: FEEDBACK_TIMEOUT after exactly the timeout
    dead = core_of()
    g = Feed(dead)
    g.batch([g.enc(0.0)], 0.0)
    dead.on_timer(0.0)
    assert dead.next_deadline() == pytest.approx(dead.timeout)
    out = [codec.decode(m) for m in dead.on_timer(dead.timeout)]
    assert dead.faults == Fault.FEEDBACK_TIMEOUT and cmds(out)[0].safe


def test_a_link_losing_half_its_frames_is_nodata():
    core = core_of()
    f = Feed(core)
    t = 0.0
    for k in range(200):
        t += DT
        m = f.enc(t)
        if k % 2:
            f.batch([m], t)
        if core.state == State.FAULT:
            break
    assert core.faults == Fault.FEEDBACK_TIMEOUT
    assert core.feedback_link.state is LinkState.NODATA


# ------------------------------------------------------------------ drive, bus, safe state
def test_the_drive_refusing_stale_commands_is_feedback_stale():
    core = core_of()
    f = Feed(core)
    t = 0.0
    for k in range(10):
        t = k * DT
        f.batch([f.enc(t, status=DriveStatus.STALE_COMMANDS if k >= 5 else 0)], t)
    assert core.faults == Fault.FEEDBACK_STALE and core.stale_by_drive == 3


def test_error_warning_and_protocol_errors_are_counted_not_faulted():
    core = core_of()
    f = Feed(core)
    f.batch([f.enc(0.0)], 0.0)
    warn = can.Message(is_error_frame=True, arbitration_id=0x004, data=bytes([0, 0x08] + [0] * 6))
    stuff = can.Message(is_error_frame=True, arbitration_id=0x088, data=bytes([0, 0, 0x04] + [0] * 5))
    assert error_reasons(warn) == ["error_warning"]
    assert error_reasons(stuff) == ["protocol", "bus_error"]
    f.batch([warn, stuff, stuff], 0.0005)
    assert core.state == State.ACTIVE and core.faults == 0
    assert core.stats()["bus_errors"] == {"error_warning": 1, "protocol": 2, "bus_error": 2}
    passive = can.Message(is_error_frame=True, arbitration_id=0x004,
                          data=bytes([0, 0x10] + [0] * 6))
    out = f.batch([passive], 0.0006)
    assert core.faults == Fault.BUS_ERROR and cmds(out)[0].safe


def test_brake_decelerates_with_the_bound_to_standstill_then_zero():
    core = core_of(safe_state="brake")
    f = Feed(core)
    f.batch([f.enc(0.0, v=0.5)], 0.0)
    disable = codec.encode(codec.Control(ControlCmd.DISABLE), 0)
    assert not cmds(f.batch([disable], 0.0005))  # no zero blip: braking goes on at the next frame
    v, t, forces = 0.5, 0.0, []
    while v > -1.0 and len(forces) < 100:
        t += DT
        [c] = cmds(f.batch([f.enc(t, v=v)], t))
        assert c.safe and core.state == State.READY
        forces.append(c.force)
        v += c.force / M * DT
        if c.force == 0.0:
            break
    assert set(forces[:-1]) == {-U} and forces[-1] == 0.0 and abs(v) <= U / M * DT
    [c] = cmds(f.batch([f.enc(t + DT, v=0.2)], t + DT))  # braked: it stays zero now
    assert c.force == 0.0


def test_brake_never_acts_on_lost_feedback():
    core = core_of(safe_state="brake")
    f = Feed(core)
    f.batch([f.enc(0.0, v=0.5)], 0.0)
    for k in range(1, 4):  # stale feedback: FEEDBACK_STALE is always zero force
        f.batch([f.enc(k * DT, v=0.5)], k * DT + 0.005)
    assert core.faults == Fault.FEEDBACK_STALE
    assert cmds(f.batch([f.enc(0.01, v=0.5)], 0.01))[0].force == 0.0


class DownBus:
    """A bus whose link is down: bind works, every receive fails (ENETDOWN)."""

    channel_info = "down"

    def recv(self, timeout=None):
        raise OSError(errno.ENETDOWN, "Network is down")

    def send(self, msg, timeout=None):
        raise OSError(errno.ENETDOWN, "Network is down")

    def shutdown(self) -> None:
        pass


def test_reopen_backoff_grows_while_the_link_stays_down():
    """Every reopen 'succeeds' (as on a down vcan0), no frame ever comes: the backoff must not
    start over after each reopen."""
    core = core_of()
    t = [0.0]
    reopened: list[float] = []

    def clock() -> float:
        return t[0]

    def sleep(dt: float) -> None:
        t[0] += dt

    def reopen():
        reopened.append(t[0])
        return DownBus()

    run(DownBus(), core, duration=8.0, reopen=reopen, clock=clock, wall=clock, sleep=sleep)
    gaps = [round(b - a, 6) for a, b in zip([0.0, *reopened], reopened, strict=False)]
    want = [*REOPEN_BACKOFF_S, REOPEN_BACKOFF_S[-1], REOPEN_BACKOFF_S[-1]]
    assert gaps[:len(want)] == want
    assert core.reopens == len(reopened) and core.faults & Fault.BUS_OFF


def test_error_reasons_name_every_class_once_in_order():
    from otsm_rt import bus

    assert tuple(name for *_, name in bus._ERROR_TABLE) == bus.ERROR_REASONS
    every = can.Message(is_error_frame=True, arbitration_id=0x1FF, data=bytes([0, 0x7F] + [0] * 6))
    assert error_reasons(every) == list(bus.ERROR_REASONS)

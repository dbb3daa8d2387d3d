"""ControllerCore (the I/O-free state machine) driven frame by frame with an injected clock.

Everything here is deterministic: time is a float the test advances, frames are built with the
codec, and every command is decoded again and checked against the contract (answers the encoder
counter, |u| <= U, u = -U sign(s) on the shifted state, u = 0 + safe outside ACTIVE).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt import codec
from otsm_rt.codec import ControlCmd, Fault, MsgType, Reject, State, Target
from otsm_rt.config import ControllerConfig, LimitsConfig, WatchdogConfig
from otsm_rt.controller import ControllerCore, LoopHooks, fault_names, run
from otsm_rt.regime import Regime

try:  # the emulator's plant model, when it exists; else a local double integrator
    from plant_emulator.plant import Plant
except ImportError:  # pragma: no cover - depends on what the tree has
    Plant = None

M, U, ALPHA, DT = 0.1, 1.0, 0.6, 1e-3


def make_cfg(**kw) -> ControllerConfig:
    return ControllerConfig(mass=M, force_bound=U, period_s=DT, **kw)


class LocalPlant:
    """m x'' = u + xi, exact zero-order hold (only used when plant_emulator is absent)."""

    def __init__(self, mass: float, bound: float, x0: float, v0: float) -> None:
        self.m, self.U, self.x, self.v = mass, bound, x0, v0

    def step(self, u: float, xi: float, dt: float) -> float:
        u = max(-self.U, min(self.U, u))
        a = (u + xi) / self.m
        self.x += (self.v + 0.5 * a * dt) * dt
        self.v += a * dt
        return u


def new_plant(x0: float, v0: float = 0.0):
    if Plant is not None:
        return Plant(M, U, x0, v0, "zoh")
    return LocalPlant(M, U, x0, v0)


class Rig:
    """A core plus the sending side of the axis (encoder/setpoint/control counters)."""

    def __init__(self, cfg: ControllerConfig | None = None, *, auto_enable: bool = False) -> None:
        self.cfg = cfg or make_cfg()
        self.node = self.cfg.node_id
        self.t = 0.0
        self.core = ControllerCore(self.cfg, auto_enable=auto_enable, now=self.t)
        self.enc_ctr = codec.AliveCounter()
        self.sp_ctr = codec.AliveCounter()
        self.ctl_ctr = codec.AliveCounter()
        self.sent: list[can.Message] = []
        self.timeline: list[tuple[float, object]] = []

    # frames ---------------------------------------------------------------------------
    def encoder_msg(self, x: float, v: float, counter: int | None = None) -> can.Message:
        c = self.enc_ctr.next() if counter is None else counter
        msg = codec.encode(codec.Encoder(position=x, velocity=v, counter=c), self.node)
        msg.timestamp = self.t
        return msg

    def bad_crc_msg(self, x: float, v: float) -> can.Message:
        """An encoder frame with a corrupted CRC; the alive counter is not consumed."""
        return _corrupt_crc(self.encoder_msg(x, v, counter=self.enc_ctr.peek))

    def setpoint_msg(self, p: float, v: float = 0.0) -> can.Message:
        return codec.encode(codec.Setpoint(position=p, velocity=v, counter=self.sp_ctr.next()),
                            self.node)

    def control_msg(self, cmd: ControlCmd, target: Target = Target.ALL) -> can.Message:
        return codec.encode(codec.Control(command=cmd, target=target,
                                          counter=self.ctl_ctr.next()), self.node)

    # driving --------------------------------------------------------------------------
    def deliver(self, msg: can.Message) -> list:
        """Feed one frame, then the timer if due; return the decoded frames sent."""
        out = list(self.core.on_message(msg, self.t))
        if self.t >= self.core.next_deadline():
            out += self.core.on_timer(self.t)
        self.sent += out
        return [codec.decode(m) for m in out]

    def encoder(self, x: float, v: float, counter: int | None = None) -> list:
        return self.deliver(self.encoder_msg(x, v, counter))

    def control(self, cmd: ControlCmd, target: Target = Target.ALL) -> list:
        return self.deliver(self.control_msg(cmd, target))

    def setpoint(self, p: float, v: float = 0.0) -> list:
        return self.deliver(self.setpoint_msg(p, v))

    def advance(self, dt: float) -> list:
        """Let time pass without feedback, running the timer at every deadline."""
        end = self.t + dt
        out = []
        while True:
            d = self.core.next_deadline()
            if d > end:
                break
            self.t = max(self.t, d)
            msgs = self.core.on_timer(self.t)
            self.sent += msgs
            decoded = [codec.decode(m) for m in msgs]
            self.timeline += [(self.t, f) for f in decoded]
            out += decoded
        self.t = end
        return out

    def tick(self) -> None:
        self.t += DT


def commands(frames: list) -> list:
    return [f for f in frames if isinstance(f, codec.ForceCommand)]


def one_command(frames: list):
    cmds = commands(frames)
    assert len(cmds) == 1, frames
    return cmds[0]


def active_rig(**kw) -> Rig:
    rig = Rig(**kw)
    rig.encoder(-1.0, 0.0)
    rig.tick()
    rig.control(ControlCmd.ENABLE)
    assert rig.core.state == State.ACTIVE
    return rig


def s_of(x1: float, x2: float) -> float:
    return x1 + ALPHA * M / U * x2 * abs(x2)


# ------------------------------------------------------------------------------ lifecycle
def test_init_sends_only_status_until_feedback():
    rig = Rig()
    frames = rig.advance(0.2)
    assert not commands(frames)
    status = [f for f in frames if isinstance(f, codec.ControllerStatus)]
    assert status and all(f.state == State.INIT for f in status)
    assert all(f.safe for f in status)
    assert rig.core.faults == 0  # no feedback timeout before the first frame


def test_first_feedback_goes_ready_with_zero_safe_output():
    rig = Rig()
    cmd = one_command(rig.encoder(-1.0, 0.0, counter=7))
    assert rig.core.state == State.READY
    assert cmd.force == 0.0 and cmd.safe and not cmd.fault
    assert cmd.answers == 7


def test_enable_disable_and_auto_enable():
    rig = active_rig()
    rig.tick()
    cmd = one_command(rig.encoder(-1.0, 0.0))
    assert cmd.force == U and not cmd.safe  # s < 0 -> u = +U
    frames = rig.control(ControlCmd.DISABLE)
    assert rig.core.state == State.READY
    assert one_command(frames).safe and one_command(frames).force == 0.0
    rig.tick()
    assert one_command(rig.encoder(-1.0, 0.0)).force == 0.0

    auto = Rig(auto_enable=True)
    cmd = one_command(auto.encoder(-1.0, 0.0))
    assert auto.core.state == State.ACTIVE and cmd.force == U


def test_enable_refused_without_feedback_and_in_fault():
    rig = Rig()
    rig.control(ControlCmd.ENABLE)
    assert rig.core.state == State.INIT
    rig = active_rig()
    rig.deliver(_error_frame(*ERROR_PASSIVE))
    assert rig.core.state == State.FAULT
    rig.control(ControlCmd.ENABLE)
    assert rig.core.state == State.FAULT


def test_control_for_emulator_only_is_ignored():
    rig = Rig()
    rig.encoder(-1.0, 0.0)
    rig.control(ControlCmd.ENABLE, target=Target.EMULATOR)
    assert rig.core.state == State.READY
    rig.control(ControlCmd.ENABLE, target=Target.CONTROLLER)
    assert rig.core.state == State.ACTIVE


# ------------------------------------------------------------------------------ the law
@settings(max_examples=300, deadline=None)
@given(x=st.floats(-100, 100, allow_nan=False), v=st.floats(-50, 50, allow_nan=False),
       sp=st.floats(-10, 10, allow_nan=False))
def test_commands_answer_counter_bounded_and_follow_sign_of_s(x, v, sp):
    rig = active_rig()
    sp_msg = rig.setpoint_msg(sp)
    sp = codec.decode(sp_msg).position  # the set point as the wire carries it
    rig.deliver(sp_msg)
    rig.tick()
    msg = rig.encoder_msg(x, v)
    sent = codec.decode(msg)  # the frame as the wire carries it (float32 rounding)
    cmd = one_command(rig.deliver(msg))
    assert cmd.answers == sent.counter
    assert -U <= cmd.force <= U and not math.isnan(cmd.force)
    s = s_of(sent.position - sp, sent.velocity)
    expected = -U if s > 0 else (U if s < 0 else 0.0)
    assert cmd.force == pytest.approx(expected)
    assert not cmd.safe


def test_answers_every_counter_through_wraparound():
    rig = active_rig()
    seen = []
    for _ in range(40):
        rig.tick()
        msg = rig.encoder_msg(-0.5, 0.1)
        seen.append((codec.decode(msg).counter, one_command(rig.deliver(msg)).answers))
    assert all(a == b for a, b in seen)
    assert {a for a, _ in seen} == set(range(16))


def test_command_sign_switches_with_s():
    rig = active_rig()
    forces = []
    for x in (-0.2, -0.1, 0.1, 0.2, -0.3):
        rig.tick()
        forces.append(one_command(rig.encoder(x, 0.0)).force)
    assert forces == [U, U, -U, -U, U]


@pytest.mark.parametrize("xi_kind", ["none", "harmonic"])
def test_closed_loop_through_the_core_converges(xi_kind):
    """The core in the loop of a plant from (-1, 0): reaches the origin near the optimal time."""
    rig = Rig(auto_enable=True)
    plant = new_plant(-1.0, 0.0)
    t_opt = 2.0 * math.sqrt(M * 1.0 / U)
    u = 0.0
    settled_at = None
    status_regimes = []
    for k in range(int(3 * t_opt / DT)):
        frames = rig.encoder(plant.x, plant.v)
        cmd = one_command(frames)
        status_regimes += [f.regime for f in frames if isinstance(f, codec.ControllerStatus)]
        u = cmd.force
        assert -U <= u <= U
        xi = 0.5 * math.sin(20.0 * k * DT) if xi_kind == "harmonic" else 0.0
        plant.step(u, xi, DT)
        rig.tick()
        if settled_at is None and abs(plant.x) < 1e-2 and abs(plant.v) < 0.1:
            settled_at = k * DT
    assert settled_at is not None
    # OTSM with alpha = 0.6 is near time-optimal: well inside twice the optimal settling time.
    assert settled_at < 2.0 * t_opt
    assert abs(plant.x) < 1e-2
    assert rig.core.state == State.ACTIVE and rig.core.faults == 0
    assert abs(rig.core.last_s) < 1e-2  # on the sliding surface
    assert status_regimes[-1] == Regime.SLIDING


# ------------------------------------------------------------------------------ feedback loss
def test_feedback_loss_faults_within_timeout_and_keeps_sending_safe():
    rig = active_rig()
    for _ in range(5):
        rig.tick()
        rig.encoder(-0.5, 0.0)
    t_last = rig.t
    last_counter = rig.core.last_answered
    rig.timeline.clear()
    rig.advance(rig.cfg.feedback_timeout_s + 10.5 * DT)
    assert rig.core.state == State.FAULT
    assert rig.core.faults == Fault.FEEDBACK_TIMEOUT
    cmds = [(t, f) for t, f in rig.timeline if isinstance(f, codec.ForceCommand)]
    assert all(c.safe and c.force == 0.0 and c.fault for _, c in cmds)
    assert all(c.answers == last_counter for _, c in cmds)
    # the first safe command comes at the timeout, not later ...
    assert cmds[0][0] == pytest.approx(t_last + rig.cfg.feedback_timeout_s)
    # ... then one per nominal period: 1 at the timeout + 10 in the next 10.5 periods
    assert len(cmds) == 11
    gaps = [b[0] - a[0] for a, b in zip(cmds, cmds[1:], strict=False)]
    assert all(g == pytest.approx(DT) for g in gaps)


def test_feedback_timeout_fires_exactly_at_deadline():
    rig = active_rig()
    rig.tick()
    rig.encoder(-0.5, 0.0)
    t0 = rig.t
    assert rig.core.next_deadline() <= t0 + rig.cfg.feedback_timeout_s
    rig.t = t0 + rig.cfg.feedback_timeout_s - 1e-6
    assert not commands([codec.decode(m) for m in rig.core.on_timer(rig.t)])
    assert rig.core.state == State.ACTIVE
    rig.t = t0 + rig.cfg.feedback_timeout_s
    cmds = commands([codec.decode(m) for m in rig.core.on_timer(rig.t)])
    assert len(cmds) == 1 and cmds[0].safe
    assert rig.core.state == State.FAULT


def test_fault_is_latched_until_clear_and_auto_enable_reenables():
    rig = Rig(auto_enable=True)
    rig.encoder(-0.5, 0.0)
    rig.advance(0.05)
    assert rig.core.state == State.FAULT
    # feedback resumes with a jump in the counter (accepted as fresh after the timeout):
    # still latched, still safe
    rig.enc_ctr = codec.AliveCounter((rig.enc_ctr.peek + 9) % 16)
    for _ in range(5):
        rig.tick()
        cmd = one_command(rig.encoder(-0.5, 0.0))
        assert cmd.safe and cmd.force == 0.0 and cmd.fault
    assert rig.core.state == State.FAULT
    assert rig.core.validator.total_rejected == 0
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.faults == 0 and rig.core.state == State.ACTIVE
    rig.tick()
    assert one_command(rig.encoder(-0.5, 0.0)).force == U


def test_clear_while_feedback_lost_waits_in_init():
    rig = active_rig()
    rig.advance(0.05)
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.INIT and rig.core.faults == 0
    assert not commands(rig.advance(0.05))  # INIT is quiet: no timed safe commands
    rig.encoder(-0.5, 0.0)
    assert rig.core.state == State.READY


# ------------------------------------------------------------------------------ bad frames
def _corrupt_crc(msg: can.Message) -> can.Message:
    data = bytearray(msg.data)
    data[0] ^= 0x5A
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                       is_extended_id=False, timestamp=msg.timestamp)


def _wrong_dlc(msg: can.Message) -> can.Message:
    return can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data[:7]),
                       is_extended_id=False, timestamp=msg.timestamp)


def test_bad_frames_are_counted_and_never_change_the_output():
    """Same good frames with and without bad ones in between -> identical commands."""
    cfg = make_cfg(watchdog=WatchdogConfig(reject_window=100, reject_max=100))
    clean, dirty = active_rig(cfg=cfg), active_rig(cfg=cfg)
    states = [(-1.0 + 0.01 * k, 0.3 * math.sin(k)) for k in range(30)]
    out_clean, out_dirty = [], []
    for k, (x, v) in enumerate(states):
        clean.tick()
        dirty.tick()
        out_clean += commands(clean.encoder(x, v))
        good = dirty.encoder_msg(x, v)
        out_dirty += commands(dirty.deliver(good))
        if k % 3 == 0:
            # a bad CRC, a stale (repeated) counter and a short frame, each flipping the sign
            assert not commands(dirty.deliver(_corrupt_crc(dirty.encoder_msg(-x, -v))))
            assert not commands(dirty.deliver(dirty.encoder_msg(-x, -v, counter=codec.decode(
                good).counter)))
            assert not commands(dirty.deliver(_wrong_dlc(dirty.encoder_msg(-x, -v))))
            dirty.enc_ctr = codec.AliveCounter((codec.decode(good).counter + 1) % 16)
    assert [(c.force, c.answers) for c in out_clean] == [(c.force, c.answers) for c in out_dirty]
    v = dirty.core.validator
    assert v.counts[Reject.BAD_CRC] == 10
    assert v.counts[Reject.REPEATED] == 10
    assert v.counts[Reject.WRONG_DLC] == 10
    assert v.total_rejected == 30 and clean.core.validator.total_rejected == 0
    assert dirty.core.state == State.ACTIVE  # reject_max = window: no reject-rate fault here


def test_reject_rate_fault_at_reject_max_within_window():
    cfg = make_cfg(watchdog=WatchdogConfig(reject_window=20, reject_max=5))
    rig = active_rig(cfg=cfg)
    for _ in range(4):  # 4 rejects within 20 frames: below the limit
        rig.tick()
        rig.encoder(-0.5, 0.0)
        rig.deliver(rig.bad_crc_msg(-0.5, 0.0))
    assert rig.core.state == State.ACTIVE
    for _ in range(20):  # window slides past them
        rig.tick()
        rig.encoder(-0.5, 0.0)
    for _ in range(4):
        rig.deliver(rig.bad_crc_msg(-0.5, 0.0))
    assert rig.core.state == State.ACTIVE  # old rejects fell out of the window
    frames = rig.deliver(rig.bad_crc_msg(-0.5, 0.0))
    assert rig.core.state == State.FAULT and rig.core.faults & Fault.REJECT_RATE
    assert one_command(frames).safe  # safe command at once
    rig.tick()
    assert one_command(rig.encoder(-0.5, 0.0)).force == 0.0


def test_foreign_ids_are_ignored_not_rejected():
    rig = active_rig()
    other = codec.encode(codec.Encoder(position=1.0, velocity=0.0), 5)  # another axis
    emu = codec.encode(codec.EmulatorStatus(state=1, flags=0, missed_periods=0,
                                            lateness_max_us=0), rig.node)
    for msg in (other, emu, can.Message(arbitration_id=0x7FF, data=bytes(8))):
        assert not commands(rig.deliver(msg))
    assert rig.core.validator.total_rejected == 0
    assert rig.core.foreign_frames >= 3


# ------------------------------------------------------------------------------ set points
def test_setpoint_frames_shift_the_state():
    rig = active_rig()
    rig.setpoint(0.5)
    assert rig.core.reference.position == pytest.approx(0.5)
    rig.tick()
    assert one_command(rig.encoder(0.4, 0.0)).force == U
    rig.tick()
    assert one_command(rig.encoder(0.6, 0.0)).force == -U
    rig.tick()
    assert one_command(rig.encoder(0.5, 0.0)).force == 0.0  # sign(0) = 0 on the surface


def test_velocity_setpoint_is_a_ramp():
    """v_ref != 0 means x_ref(t) = p + v_ref*(t - t_set) (as in otsm-sim): an axis moving with
    the reference but behind it is pushed forward, one ahead of it is pulled back -- a
    constant x_ref = p would get both of these wrong."""
    rig = active_rig()
    t_set = rig.t
    rig.setpoint(0.0, 1.0)
    for _ in range(100):  # keep feedback flowing (no feedback timeout)
        rig.tick()
        rig.encoder(rig.t - t_set, 1.0)
    rig.tick()
    ramp = rig.t - t_set  # where the reference is now
    # x2 = v - v_ref = 0; x1 = x - x_ref < 0 although x > p: push forward.
    assert one_command(rig.encoder(ramp - 0.05, 1.0)).force == U
    rig.tick()
    assert one_command(rig.encoder(rig.t - t_set + 0.05, 1.0)).force == -U
    assert rig.core.state == State.ACTIVE


def test_velocity_ramp_halts_while_not_active_and_resumes_where_it_was():
    """DISABLE halts the ramp at its current reference; after ENABLE it continues from there,
    not from p + v*(time away) -- no jump of the target on re-enable."""
    rig = active_rig()
    t_set = rig.t
    rig.setpoint(0.0, 1.0)
    for _ in range(100):
        rig.tick()
        rig.encoder(rig.t - t_set, 1.0)
    halted_at = rig.t - t_set  # the reference at the last active cycle
    rig.control(ControlCmd.DISABLE)
    assert rig.core.state == State.READY
    for _ in range(500):  # 0.5 s away; feedback keeps flowing, axis at rest
        rig.tick()
        rig.encoder(halted_at, 0.0)
    assert rig.core.reference.origin == pytest.approx(halted_at)
    rig.control(ControlCmd.ENABLE)
    assert rig.core.state == State.ACTIVE
    rig.tick()
    # 0.1 ahead of the resumed ramp, moving with it: pulled back. Had the target jumped by
    # v * 0.5 s it would be 0.4 behind that target and pushed forward instead.
    frames = rig.encoder(halted_at + 0.1, 1.0)
    assert one_command(frames).force == -U
    assert rig.core.reference.origin == pytest.approx(halted_at)


def test_velocity_setpoint_received_in_ready_starts_its_ramp_at_enable():
    """A set point that arrives while READY holds p until ACTIVE: the time spent in READY does
    not count (today's bug was t0 at arrival, a jump of v * time-in-READY at ENABLE)."""
    rig = Rig()
    rig.encoder(-1.0, 0.0)
    assert rig.core.state == State.READY
    rig.setpoint(0.0, 1.0)
    for _ in range(500):  # 0.5 s in READY, feedback flowing, axis at rest
        rig.tick()
        rig.encoder(0.0, 0.0)
    assert rig.core.reference.at(rig.t) == 0.0
    rig.control(ControlCmd.ENABLE)
    rig.tick()
    # 0.05 ahead of p, moving with v_ref: ahead of the fresh ramp (at p), pulled back. From a
    # reference 0.5 further on, it would be 0.45 behind and pushed forward instead.
    assert one_command(rig.encoder(0.05, 1.0)).force == -U
    rig.tick()
    assert rig.core.reference.at(rig.t) == pytest.approx(DT * 1.0)


def test_velocity_setpoint_commands_follow_the_ramp_through_disable_and_enable():
    """Closed loop on the core, set point (0, 0.1) by frame: every command is the law on the
    error from the ramp, computed here independently -- running from the first ACTIVE frame,
    halted over the DISABLE (READY) stretch, resumed from where it stopped -- and the axis ends
    on the moving reference, not at p."""
    v_ref = 0.1
    rig = Rig()
    plant = new_plant(-1.0)
    rig.encoder(plant.x, plant.v)
    rig.setpoint(0.0, v_ref)
    rig.control(ControlCmd.ENABLE)
    origin, t_run, t_used, active = 0.0, None, None, True
    for k in range(2500):
        if k == 1500:
            rig.control(ControlCmd.DISABLE)
            origin, t_run, active = origin + v_ref * (t_used - t_run), None, False
        if k == 1800:
            rig.control(ControlCmd.ENABLE)
            active = True
        rig.tick()
        msg = rig.encoder_msg(plant.x, plant.v)
        seen = codec.decode(msg)  # what the controller sees (the wire's resolution)
        cmd = one_command(rig.deliver(msg))
        if not active:
            assert cmd.safe and cmd.force == 0.0
            expected_ref = origin
        else:
            if t_run is None:
                t_run = rig.t
            t_used = rig.t
            expected_ref = origin + v_ref * (rig.t - t_run)
            s = s_of(seen.position - expected_ref, seen.velocity - v_ref)
            assert not cmd.safe
            assert cmd.force == (-U if s > 0 else (U if s < 0 else 0.0)), k
        assert rig.core.reference.at(rig.t) == pytest.approx(expected_ref, abs=1e-12)
        plant.step(cmd.force, 0.0, DT)
    assert expected_ref == pytest.approx(v_ref * (1.499 + 0.699), abs=1e-9)  # two runs
    assert abs(plant.x - expected_ref) < 1e-2
    assert abs(plant.v - v_ref) < 0.05


def test_setpoint_outside_limits_is_refused():
    cfg = make_cfg(limits=LimitsConfig(position_min=-2.0, position_max=2.0, velocity_max=5.0))
    rig = active_rig(cfg=cfg)
    rig.setpoint(3.0)
    assert rig.core.reference.position == 0.0 and rig.core.setpoint_rejected == 1
    rig.setpoint(1.0, 6.0)
    assert rig.core.reference.position == 0.0 and rig.core.setpoint_rejected == 2
    rig.setpoint(1.5)
    assert rig.core.reference.position == pytest.approx(1.5)
    assert rig.core.state == State.ACTIVE


# ------------------------------------------------------------------------------ limits
def test_limit_violation_faults_and_clear_needs_the_axis_back_inside():
    cfg = make_cfg(limits=LimitsConfig(position_min=-2.0, position_max=2.0, velocity_max=5.0))
    rig = active_rig(cfg=cfg)
    rig.tick()
    cmd = one_command(rig.encoder(2.5, 0.0))
    assert cmd.safe and cmd.force == 0.0
    assert rig.core.state == State.FAULT and rig.core.faults == Fault.LIMIT
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.FAULT  # refused: still outside
    rig.tick()
    rig.encoder(1.0, 0.0)
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.READY and rig.core.faults == 0
    rig.control(ControlCmd.ENABLE)
    rig.tick()
    assert one_command(rig.encoder(1.0, -6.0)).safe  # velocity limit
    assert rig.core.faults == Fault.LIMIT


# ------------------------------------------------------------------------------ bus errors
def _error_frame(cls: int, data: bytes = bytes(8)) -> can.Message:
    return can.Message(is_error_frame=True, arbitration_id=cls, data=data, is_extended_id=False)


#: CAN_ERR_CRTL with data[1] = TX error-passive: the CAN controller's error counter passed 127.
ERROR_PASSIVE = (0x004, bytes([0, 0x20, 0, 0, 0, 0, 0, 0]))


def test_error_frame_faults_bus_error_and_sends_safe_at_once():
    rig = active_rig()
    frames = rig.deliver(_error_frame(*ERROR_PASSIVE))
    assert one_command(frames).safe
    assert rig.core.state == State.FAULT and rig.core.faults == Fault.BUS_ERROR
    assert rig.core.error_frames == 1
    rig.deliver(_error_frame(0x040))  # bus-off
    assert rig.core.faults == Fault.BUS_ERROR | Fault.BUS_OFF
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.FAULT  # refused: still bus-off
    rig.deliver(_error_frame(0x100))  # restarted: a recovery notice, not a new fault
    assert rig.core.faults == Fault.BUS_ERROR | Fault.BUS_OFF
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.READY and rig.core.faults == 0


def test_bus_error_fault_can_be_disabled_but_bus_off_cannot():
    rig = active_rig(cfg=make_cfg(watchdog=WatchdogConfig(bus_error_fault=False)))
    rig.deliver(_error_frame(*ERROR_PASSIVE))
    assert rig.core.state == State.ACTIVE and rig.core.error_frames == 1
    rig.deliver(_error_frame(0x040))
    assert rig.core.state == State.FAULT and rig.core.faults == Fault.BUS_OFF


def test_send_failure_is_bus_off_and_clear_is_refused_until_a_send_succeeds():
    rig = active_rig()
    rig.tick()
    [msg] = rig.core.on_message(rig.encoder_msg(-0.5, 0.0), rig.t)
    rig.core.on_send_error(msg, can.CanOperationError("Transmit buffer full"), rig.t)
    assert rig.core.state == State.FAULT and rig.core.faults == Fault.BUS_OFF
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.FAULT
    rig.tick()
    [msg] = rig.core.on_message(rig.encoder_msg(-0.5, 0.0), rig.t)
    assert codec.decode(msg).safe
    rig.core.on_sent(msg, rig.t)
    assert not rig.core.bus_failing
    rig.control(ControlCmd.CLEAR_FAULT)
    assert rig.core.state == State.READY


def test_internal_error_is_a_fault_and_unhealthy():
    rig = active_rig()
    out = rig.core.on_internal_error(RuntimeError("boom"), rig.t)
    assert codec.decode(out[0]).safe
    assert rig.core.faults & Fault.INTERNAL and not rig.core.healthy


# ------------------------------------------------------------------------------ status, stats
def test_status_frames_at_rate_and_rejects_round_robin():
    rig = active_rig()
    frames = []
    for _ in range(1000):  # 1 s
        rig.tick()
        frames += rig.encoder(-0.5, 0.0)
    status = [f for f in frames if isinstance(f, codec.ControllerStatus)]
    rejects = [f for f in frames if isinstance(f, codec.ControllerRejects)]
    rate = rig.cfg.watchdog.status_rate_hz
    assert abs(len(status) - rate) <= 1
    assert len(rejects) == len(status)
    assert {r.reason for r in rejects} == {int(r) for r in Reject}
    assert status[-1].state == State.ACTIVE and not status[-1].safe
    assert status[-1].faults == 0


def test_status_reports_faults_and_rejected_total():
    rig = active_rig()
    rig.deliver(rig.bad_crc_msg(-0.5, 0.0))
    rig.deliver(_error_frame(*ERROR_PASSIVE))
    rig.advance(0.2)
    status = [codec.decode(m) for m in rig.sent
              if m.arbitration_id == codec.frame_id(0, MsgType.CONTROLLER_STATUS)]
    last = status[-1]
    assert last.state == State.FAULT and last.safe
    assert last.faults == int(Fault.BUS_ERROR | Fault.FEEDBACK_TIMEOUT)
    assert last.rejected_total == 1
    assert "BUS_ERROR" in rig.core.status_line() and "FEEDBACK_TIMEOUT" in fault_names(last.faults)


def test_latency_is_measured_from_the_receive_timestamp():
    rig = active_rig()
    for k in range(10):
        rig.tick()
        msg = rig.encoder_msg(-0.5, 0.0)
        msg.timestamp = 1000.0 + k
        [cmd] = rig.core.on_message(msg, rig.t)
        rig.core.on_sent(cmd, 1000.0 + k + 25e-6 * (k + 1))
    summary = rig.core.stats()["latency_us"]
    assert summary["count"] == 10
    assert summary["max"] == pytest.approx(250.0)
    assert summary["p50"] == pytest.approx(137.5)
    assert rig.core.last_latency_us == pytest.approx(250.0)
    # a frame without a usable timestamp is not a sample
    rig.tick()
    msg = rig.encoder_msg(-0.5, 0.0)
    msg.timestamp = 0.0
    [cmd] = rig.core.on_message(msg, rig.t)
    rig.core.on_sent(cmd, 2000.0)
    assert rig.core.stats()["latency_us"]["count"] == 10
    assert rig.core.latency_discarded == 1
    assert rig.core.late_answers == 0  # every answer above left within max_feedback_age


def test_an_answer_sent_after_its_frame_grew_too_old_is_counted_and_logged(caplog):
    """A stall between the freshness check and the send (measured in the UML guest: a whole-
    guest stall of 50 ms there) lets one answer leave late: the send's clock read says so."""
    rig = active_rig()
    rig.tick()
    msg = rig.encoder_msg(-0.5, 0.0)
    msg.timestamp = 1000.0
    [cmd] = rig.core.on_message(msg, rig.t)
    with caplog.at_level("WARNING"):
        rig.core.on_sent(cmd, 1000.0 + 0.050)
    assert rig.core.late_answers == 1 and rig.core.stats()["late_answers"] == 1
    assert any("event=late_answer" in r.getMessage() and "latency_ms=50.0" in r.getMessage()
               for r in caplog.records)


def test_stop_command_and_shutdown_end_with_the_safe_command():
    rig = active_rig()
    rig.tick()
    last = rig.encoder_msg(-0.5, 0.0)
    rig.deliver(last)
    rig.control(ControlCmd.STOP)
    assert rig.core.stop_requested
    final = [codec.decode(m) for m in rig.core.shutdown()]
    assert isinstance(final[-1], codec.ForceCommand)
    assert final[-1].safe and final[-1].force == 0.0
    assert final[-1].answers == codec.decode(last).counter
    assert isinstance(final[0], codec.ControllerStatus) and final[0].state == State.STOPPED
    assert final[0].faults & Fault.STOP


def test_config_replace_keeps_core_consistent():
    cfg = dataclasses.replace(make_cfg(), period_s=2e-3)
    rig = Rig(cfg)
    assert rig.core.timeout == pytest.approx(cfg.feedback_timeout_s)


def test_drive_status_changes_are_logged_not_faulted(caplog):
    """Drive-status changes are logged (at most one line per second, with the number of
    changes not logged), never faulted, and never change the command."""
    rig = active_rig()
    caplog.set_level("INFO", logger="otsm.controller")

    def frame(status: int) -> list:
        rig.tick()
        msg = codec.encode(codec.Encoder(position=-0.5, velocity=0.0, status=status,
                                         counter=rig.enc_ctr.next()), rig.node)
        return rig.deliver(msg)

    for status in (0, 3, 3, 0, 3, 0):  # a flapping bit within a few ms
        assert one_command(frame(status)).force == U
    rig.t += 1.0
    assert one_command(frame(3)).force == U
    lines = [r.getMessage() for r in caplog.records if "event=drive_status" in r.getMessage()]
    assert lines == ["event=drive_status old=0 new=3 changes_not_logged=0",
                     "event=drive_status old=0 new=3 changes_not_logged=3"]
    assert rig.core.state == State.ACTIVE


# ------------------------------------------------------------------------------ review fixes
def test_a_nan_surface_is_an_internal_fault_not_a_silent_zero():
    """A law that yields s = NaN (a bug) returns u = 0 by sign(NaN) := 0; sent as an ACTIVE,
    non-safe command that would leave the axis uncontrolled with no fault. It must be
    FAULT(INTERNAL) with the safe command instead."""
    rig = active_rig()
    rig.tick()
    assert not one_command(rig.encoder(-0.5, 0.0)).safe
    rig.core._control = lambda x1, x2: (0.0, math.nan)
    rig.tick()
    cmd = one_command(rig.encoder(-0.5, 0.0))
    assert cmd.safe and cmd.fault and cmd.force == 0.0
    assert rig.core.state == State.FAULT and rig.core.faults & Fault.INTERNAL
    assert not rig.core.healthy
    # latched: the next (fine) frame is still answered safe
    rig.core._control = rig.core._law.control
    rig.tick()
    assert one_command(rig.encoder(-0.5, 0.0)).safe


class ScriptedBus:
    """A bus for :func:`run`: ``recv`` plays a script (frame, exception or None), then idles;
    ``send`` records decoded frames. ``events`` is the order in which the loop did things."""

    channel_info = "scripted"

    def __init__(self, script) -> None:
        self.script = list(script)
        self.events: list[tuple[str, object]] = []
        self.closed = False

    def recv(self, timeout=None):
        if self.script:
            item = self.script.pop(0)
        else:
            item = None
            time.sleep(min(timeout or 0.0, 1e-3))
        if isinstance(item, BaseException):
            self.events.append(("recv_error", item))
            raise item
        self.events.append(("recv", item))
        return item

    def send(self, msg, timeout=None) -> None:
        self.events.append(("send", codec.decode(msg)))

    def shutdown(self) -> None:
        self.closed = True

    def force_commands(self) -> list:
        return [f for k, f in self.events if k == "send" and isinstance(f, codec.ForceCommand)]


def test_receive_failure_sends_the_safe_command_before_the_reopen_backoff():
    """recv() failing while ACTIVE: the drive still holds the last (active) command. The safe
    command must be tried at once, not only after the reopen backoff and a feedback timeout."""
    rig = Rig(auto_enable=True)
    bus = ScriptedBus([rig.encoder_msg(-0.5, 0.0), can.CanOperationError("recv: ENETDOWN")])
    stop = threading.Event()

    def on_iteration() -> None:
        if any(k == "recv_error" for k, _ in bus.events) and len(bus.force_commands()) >= 3:
            stop.set()

    assert run(bus, rig.core, stop=stop, hooks=LoopHooks(on_iteration=on_iteration)) == 0
    assert not bus.force_commands()[0].safe  # the active answer to the encoder frame
    i = next(j for j, (k, _) in enumerate(bus.events) if k == "recv_error")
    # the loop drains: the failure comes while it takes what is queued behind the frame, so the
    # answer to that (fresh) frame goes out first -- and the safe command right after it, in
    # the same wake-up, before any other receive or the reopen backoff
    kind, answer = bus.events[i + 1]
    assert kind == "send" and answer == bus.force_commands()[0], bus.events[i:i + 3]
    kind, frame = bus.events[i + 2]
    assert kind == "send" and isinstance(frame, codec.ForceCommand), bus.events[i:i + 3]
    assert frame.safe and frame.fault and frame.force == 0.0
    assert rig.core.faults & Fault.BUS_OFF


def test_an_exception_in_the_loop_itself_still_ends_with_the_safe_command():
    """Outside the handlers' try (notifier, recovery, hooks...) a bug must not skip the
    shutdown: final status + safe command, bus shut down, and the error still propagates."""
    rig = Rig(auto_enable=True)
    bus = ScriptedBus([rig.encoder_msg(-0.5, 0.0)])

    def on_iteration() -> None:
        if bus.force_commands():
            raise RuntimeError("bug in the loop")

    with pytest.raises(RuntimeError, match="bug in the loop"):
        run(bus, rig.core, hooks=LoopHooks(on_iteration=on_iteration))
    cmds = bus.force_commands()
    assert not cmds[0].safe
    kind, last = bus.events[-1]
    assert kind == "send" and isinstance(last, codec.ForceCommand)
    assert last.safe and last.force == 0.0
    assert rig.core.state == State.STOPPED and bus.closed

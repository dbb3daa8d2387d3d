"""The I/O-free half of ``otsm-ctl``: the host's frames out, the axes' frames into a view.

As in moteus' python library, building commands and decoding state know nothing of a bus:

* :class:`Commander` builds an axis' ``Control`` and ``Setpoint`` frames with
  :func:`otsm_rt.codec.encode` (the only definition of the wire format: CRC, data id and alive
  counter come from there) and keeps one alive counter per message id;
* :class:`BusView` / :class:`AxisView` take every received frame and keep what an operator asks
  about an axis: state, faults, regime, position, set point, force, latency, rejects, emulator;
* :func:`command_done` and :func:`refusal` say whether a lifecycle command took effect, judged
  on ``ControllerStatus`` (what :meth:`otsm_rt.controller.ControllerCore._on_control` does).

Why every command goes out as a pair. A one-shot tool starts with no idea of the alive counter
the controller last accepted from this id (its previous run sent it), and the controller's
receive gate (:class:`otsm_rt.validate.RxValidator`) drops a repeated counter and re-synchronises
on a jump. The first frame of a pair is harmless whatever happens to it (``NOP`` for Control, the
same set point for Setpoint); it is accepted or becomes the reference, so the second one, one
counter further, is always accepted. With the counter the tool remembers from its last run
(:class:`otsm_tools.ctl.link.CounterStore`) the first frame is accepted too and nothing is
counted as rejected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import can

from otsm_rt import codec
from otsm_rt.codec import (
    Control,
    ControlCmd,
    ControllerRejects,
    ControllerStatus,
    DecodeError,
    EmuFlag,
    EmulatorDebug,
    EmulatorFaults,
    EmulatorStatus,
    EmuState,
    Encoder,
    Fault,
    FaultKind,
    ForceCommand,
    MsgType,
    Reject,
    Setpoint,
    State,
    Target,
)
from otsm_rt.regime import Regime
from otsm_rt.stats import Ring
from otsm_tools.trace.reference import ReferenceFollower

__all__ = [
    "AxisView",
    "BusView",
    "Commander",
    "LATENCY_SAMPLES",
    "PositionHold",
    "command_done",
    "fault_list",
    "flag_list",
    "refusal",
    "regime_name",
]

#: ControllerStatus.latency_us samples kept per axis for the p99 (about 50 s at 20 Hz).
LATENCY_SAMPLES = 1000


# ------------------------------------------------------------------------------- commands out
class Commander:
    """The host side of one axis: Control and Setpoint frames, each id with its alive counter."""

    def __init__(self, node: int, control: int = 0, setpoint: int = 0) -> None:
        """*control*, *setpoint*: the alive counters of the next frames (:attr:`counters`)."""
        codec.frame_id(node, MsgType.CONTROL)  # ValueError for a bad node id, before any frame
        self.node = node
        self._ctl = codec.AliveCounter(control)
        self._sp = codec.AliveCounter(setpoint)

    @property
    def counters(self) -> dict[str, int]:
        """The counters the next frames will carry (what the next run should start from)."""
        return {"control": self._ctl.peek, "setpoint": self._sp.peek}

    def control(self, command: ControlCmd, target: Target = Target.ALL) -> list[can.Message]:
        """``[NOP, command]``: the NOP re-synchronises the controller's counter (module doc)."""
        return [codec.encode(Control(ControlCmd.NOP, target, self._ctl.next()), self.node),
                codec.encode(Control(command, target, self._ctl.next()), self.node)]

    def setpoint(self, position: float, velocity: float = 0.0) -> list[can.Message]:
        """The set point twice, counters n and n+1 (module doc). EncodeError when out of range."""
        return [codec.encode(Setpoint(position, velocity, self._sp.next()), self.node)
                for _ in range(2)]


# ------------------------------------------------------------------------------- names
def fault_list(faults: int) -> list[str]:
    """Fault bits by name, in bit order (``[]`` for none)."""
    return [f.name for f in Fault if f & faults and f.name]


def flag_list(flags: int) -> list[str]:
    """EmulatorStatus.flags bits by name."""
    return [f.name for f in EmuFlag if f & flags and f.name]


def regime_name(value: int) -> str:
    try:
        return Regime(value).name
    except ValueError:
        return str(value)


def _name(enum: Any, value: int) -> str:
    try:
        return enum(value).name
    except ValueError:
        return str(value)


# ------------------------------------------------------------------------------- state in
@dataclass
class AxisView:
    """What the bus says about one axis; ``t`` values are the frames' receive timestamps."""

    node: int
    status: ControllerStatus | None = None
    status_t: float = math.nan
    status_frames: int = 0
    status_interval: float = math.nan  # between the last two ControllerStatus frames
    latency_us: Ring = field(default_factory=lambda: Ring(LATENCY_SAMPLES))
    rejects: dict[Reject, int] = field(default_factory=dict)
    encoder: Encoder | None = None
    encoder_t: float = math.nan
    force: ForceCommand | None = None
    setpoint: Setpoint | None = None
    control: Control | None = None
    emulator: EmulatorStatus | None = None
    debug: EmulatorDebug | None = None
    injected: dict[FaultKind, int] = field(default_factory=dict)
    frames: int = 0
    last_t: float = math.nan
    #: The set-point ramp rebuilt from the frames seen (otsm_tools.trace.reference, the same
    #: model the recorder and the plots use); None until a Setpoint frame was seen here.
    follower: ReferenceFollower | None = field(default=None, repr=False)

    def feed(self, frame: Any, t: float) -> None:
        """One decoded frame of this axis, received at *t*."""
        self.frames += 1
        self.last_t = t
        if self.follower is not None or isinstance(frame, Setpoint):
            self._follow(frame, round(t * 1e9))
        if isinstance(frame, ControllerStatus):
            if self.status is not None:
                self.status_interval = t - self.status_t
            self.status, self.status_t = frame, t
            self.status_frames += 1
            self.latency_us.push(float(frame.latency_us))
        elif isinstance(frame, Encoder):
            self.encoder, self.encoder_t = frame, t
        elif isinstance(frame, ForceCommand):
            self.force = frame
        elif isinstance(frame, ControllerRejects):
            self.rejects[Reject(frame.reason)] = frame.count
        elif isinstance(frame, Setpoint):
            self.setpoint = frame
        elif isinstance(frame, Control):
            self.control = frame
        elif isinstance(frame, EmulatorStatus):
            self.emulator = frame
        elif isinstance(frame, EmulatorDebug):
            self.debug = frame
        elif isinstance(frame, EmulatorFaults):
            self.injected[FaultKind(frame.kind)] = frame.count

    def _follow(self, frame: Any, t_ns: int) -> None:
        if isinstance(frame, Setpoint):
            if self.follower is None:
                self.follower = ReferenceFollower()
            self.follower.setpoint(frame.position, frame.velocity, t_ns)
        elif self.follower is not None:
            if isinstance(frame, Encoder):
                self.follower.encoder(frame.counter, t_ns)
            elif isinstance(frame, ForceCommand):
                self.follower.command(frame.answers, frame.safe, t_ns)

    @property
    def state(self) -> State | None:
        return State(self.status.state) if self.status is not None else None

    @property
    def x1(self) -> float | None:
        """``x - x_ref(t)`` of the last Encoder frame, when a Setpoint was seen: the reference
        is the controller's ramp (``x_ref`` moves at the set point's velocity while ACTIVE),
        rebuilt from the Setpoint, Encoder and ForceCommand frames seen here. The controller's
        start set point is not on the bus, nor a ramp that started before this tool did."""
        if self.encoder is None or self.follower is None:
            return None
        return self.follower.error(self.encoder.position, self.encoder.velocity,
                                   round(self.encoder_t * 1e9))[0]

    def latency_p99(self) -> float | None:
        if not len(self.latency_us):
            return None
        return self.latency_us.percentiles([99.0])[0]

    def describe_state(self) -> str:
        """``FAULT (FEEDBACK_TIMEOUT)``, ``READY``, ``no ControllerStatus``."""
        st = self.status
        if st is None:
            return "no ControllerStatus"
        faults = fault_list(st.faults)
        return State(st.state).name + (f" ({'|'.join(faults)})" if faults else "")

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (names for enums and bits, None for what was not seen)."""
        st, enc, emu = self.status, self.encoder, self.emulator
        lat = self.latency_us
        return {
            "node": self.node,
            "state": State(st.state).name if st else None,
            "faults": fault_list(st.faults) if st else [],
            "regime": regime_name(st.regime) if st else None,
            "safe": st.safe if st else None,
            "position": enc.position if enc else None,
            "velocity": enc.velocity if enc else None,
            "encoder_status": enc.status if enc else None,
            "setpoint": ({"position": self.setpoint.position,
                          "velocity": self.setpoint.velocity} if self.setpoint else None),
            "x1": self.x1,
            "force": self.force.force if self.force else None,
            "latency_us": {"last": st.latency_us if st else None, "p99": self.latency_p99(),
                           "max": lat.max if len(lat) else None, "samples": len(lat)},
            "rejected_total": st.rejected_total if st else None,
            "rejects": {r.name: n for r, n in sorted(self.rejects.items())},
            "reject_reasons_seen": len(self.rejects),
            "emulator": None if emu is None else {
                "state": _name(EmuState, emu.state), "flags": flag_list(emu.flags),
                "missed_periods": emu.missed_periods, "lateness_max_us": emu.lateness_max_us,
                "injected": {k.name: n for k, n in sorted(self.injected.items())},
                "xi": self.debug.xi if self.debug else None,
                "applied_force": self.debug.applied_force if self.debug else None},
            "status_frames": self.status_frames,
            "frames": self.frames,
        }


class BusView:
    """Every axis seen on the bus, built from raw frames (``feed``); undecodable ones counted."""

    def __init__(self) -> None:
        self.axes: dict[int, AxisView] = {}
        self.bad_frames: dict[str, int] = {}
        self.error_frames = 0

    def axis(self, node: int) -> AxisView:
        ax = self.axes.get(node)
        if ax is None:
            ax = self.axes[node] = AxisView(node)
        return ax

    def feed(self, msg: can.Message, t: float | None = None) -> tuple[AxisView, Any] | None:
        """Decode *msg*; the axis it belongs to and the frame, or None (not an axis frame)."""
        if msg.is_error_frame:
            self.error_frames += 1
            return None
        if msg.is_extended_id:
            return None
        node = msg.arbitration_id >> 5
        try:
            frame = codec.decode(msg)
        except DecodeError as exc:
            if exc.reason != Reject.UNKNOWN_ID:
                self.bad_frames[exc.reason.name] = self.bad_frames.get(exc.reason.name, 0) + 1
            return None
        ax = self.axis(node)
        ax.feed(frame, msg.timestamp if t is None else t)
        return ax, frame


# ------------------------------------------------------------------------------- outcomes
def command_done(cmd: ControlCmd, st: ControllerStatus) -> bool:
    """Does *st* show that *cmd* took effect? (STOP also ends when the status frames end.)

    ENABLE -> ACTIVE; DISABLE -> not ACTIVE (READY; a FAULT or INIT axis is already safe);
    CLEAR_FAULT -> no faults and INIT (feedback still missing), READY or ACTIVE (auto-enable);
    STOP -> STOPPED.
    """
    state = st.state
    if cmd == ControlCmd.ENABLE:
        return state == State.ACTIVE
    if cmd == ControlCmd.DISABLE:
        return state != State.ACTIVE
    if cmd == ControlCmd.CLEAR_FAULT:
        return st.faults == 0 and state in (State.INIT, State.READY, State.ACTIVE)
    if cmd == ControlCmd.STOP:
        return state == State.STOPPED
    return True


_HINTS: dict[tuple[ControlCmd, State], str] = {
    (ControlCmd.ENABLE, State.INIT): "no valid Encoder feedback yet: is the drive sending?",
    (ControlCmd.ENABLE, State.FAULT): "clear the fault first: otsm-ctl clear",
    (ControlCmd.ENABLE, State.STOPPED): "the controller is stopping",
    (ControlCmd.CLEAR_FAULT, State.FAULT):
        "the cause persists (position/velocity outside the limits, or the bus still failing): "
        "see the controller's log",
}


def refusal(cmd: ControlCmd, st: ControllerStatus, rejected_since: int = 0) -> str:
    """Why *cmd* did not take effect: ``CLEAR_FAULT refused: still FAULT (LIMIT); <hint>``."""
    faults = fault_list(st.faults)
    text = f"{cmd.name} refused: still {State(st.state).name}"
    if faults:
        text += f" ({'|'.join(faults)})"
    hint = _HINTS.get((cmd, State(st.state)))
    if hint:
        text += f"; {hint}"
    if rejected_since:
        text += (f"; the controller rejected {rejected_since} frame(s) meanwhile "
                 "(ControllerRejects says why)")
    return text


class PositionHold:
    """Has the position stayed within tolerance of a target for *hold_s* (``move --wait``)?

    Fed with (receive time, position) of successive Encoder frames; one sample outside the
    tolerance restarts the run. ``reached`` is the time of the first sample of the run that
    lasted *hold_s*: when the axis got there.
    """

    def __init__(self, target: float, tolerance: float, hold_s: float) -> None:
        self.target, self.tolerance, self.hold_s = target, tolerance, hold_s
        self.since: float | None = None
        self.reached: float | None = None

    def sample(self, t: float, position: float) -> None:
        if self.reached is not None:
            return
        if abs(position - self.target) < self.tolerance:
            if self.since is None:
                self.since = t
            elif t - self.since >= self.hold_s:
                self.reached = self.since
        else:
            self.since = None

"""THE otsm-rt wire format: one dataclass per frame, ``encode``/``decode`` <-> ``can.Message``.

``config/otsm.dbc`` describes the same layouts for cantools, SavvyCAN and CANdb++; the tests
check that cantools decodes every frame this module encodes to the same values and encodes the
same values to the same bytes. This module does not use cantools at run time: every layout is a
64-bit little-endian word taken apart with shifts (plus ``struct`` for float32), which is what
keeps decode at a few microseconds.

Ids and framing
    11-bit ids ``node_id << 5 | MsgType`` (node 0..63). Classic CAN, DLC 8, standard id, data
    frames only. Byte 0 = CRC-8 (E2E profile 2 style, see :mod:`otsm_rt.e2e`), byte 1 bits 0-3 =
    alive counter. All multi-bit fields are little endian (DBC ``@1``); bit n = bit n%8 of byte
    n//8. Reserved bits are sent as 0 and a frame with a reserved bit set is rejected
    (OUT_OF_RANGE): it comes from a sender that speaks another version of this format.

Layouts (bit ranges, after CRC 0-7 and counter 8-11)
    Control           12-15 reserved | 16-23 command (ControlCmd) | 24-31 target (Target 1..3)
                      | 32-63 reserved
    Encoder           12-15 status (DriveStatus) | 16-43 position int28 x 1e-6 | 44-63 velocity int20 x 1e-4
    ForceCommand      12-15 answers (the Encoder counter answered) | 16-47 force float32
                      | 48 safe | 49 fault | 50-63 reserved
    Setpoint          12-15 reserved | 16-43 position int28 x 1e-6 | 44-63 velocity int20 x 1e-4
    ControllerStatus  12-15 state (State) | 16-23 faults (Fault bits)
                      | 24-30 regime (0..127) | 31 safe | 32-47 rejected_total uint16 (saturating)
                      | 48-63 latency_us uint16 (saturating)
    ControllerRejects 12-15 reserved | 16-23 reason (Reject) | 24-31 reserved
                      | 32-63 count uint32 (saturating)
    EmulatorStatus    12-15 state (EmuState) | 16-23 flags (EmuFlag, bits 4-7 reserved)
                      | 24-47 missed_periods uint24 (sat.) | 48-63 lateness_max_us uint16 (sat.)
    EmulatorDebug     12-31 applied_force int20 x 1e-3 | 32-63 xi float32
    EmulatorFaults    12-15 reserved | 16-23 kind (FaultKind) | 24-31 reserved
                      | 32-63 count uint32 (saturating)
    ControllerHealth  12-13 feedback link (LinkState) | 14-15 host link (LinkState)
                      | 16-31 overruns uint16 | 32-47 stale uint16 | 48-63 superseded uint16
                      (all three saturating)

Resolution (units: SI for a linear axis, m, m/s, N; a rotary axis reads rad, rad/s, N m)
    position 1e-6 over +-134.2: 10x finer than the smallest |x1| of the reference examples
    (1e-5) and far beyond the travel of a bench axis. velocity 1e-4 over +-52.4: 10x finer than
    what a 1e-6 encoder differenced at 1 kHz can resolve (1e-3) and 8x the range of an int16 x
    2e-4 layout (+-6.55 clips a 1 kg / 100 N axis after 21 cm at full force). Together they
    take the 48 bits left next to CRC, counter and the status nibble; int32 position + int16
    velocity would buy position range no bench axis needs (+-2147) with velocity range it does.
    force and xi are float32: the codec does not know U, and float32 is scale free (relative
    step 6e-8) and exact for the bang-bang values +-U, 0 whenever U is (1.0 is). A decoded force
    can exceed a non-float32 U by 6e-8 relative: receivers clamp to U. |force|, |xi| <= 1e6 is a
    sanity bound (OUT_OF_RANGE). The applied force in EmulatorDebug has 20 bits only (the float
    xi takes 32): 1e-3 N over +-524.3 N is plenty for a debug trace.

Encoding rounds exactly like cantools (``round(value / scale)``), so both produce the same bytes
for any value. Decoding divides by the exact reciprocal of the scale (``raw / 1e6``): correctly
rounded, a raw 100000 reads 0.1 (cantools' ``raw * 1e-6`` may be one ulp off). Out-of-range or
non-finite values raise :class:`EncodeError` (a bug on the sending side must not put a wrong
number on the bus); the fields documented as saturating are clamped instead (counters and
durations, where "at least this much" is the truth).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from pathlib import Path
from typing import Any, ClassVar

import can

from . import e2e
from .e2e import AliveCounter

__all__ = [
    "AliveCounter",
    "Control",
    "ControlCmd",
    "ControllerHealth",
    "ControllerRejects",
    "ControllerStatus",
    "DecodeError",
    "DriveStatus",
    "EmuFlag",
    "EmuState",
    "EmulatorDebug",
    "EmulatorFaults",
    "EmulatorStatus",
    "EncodeError",
    "Encoder",
    "Fault",
    "FaultKind",
    "ForceCommand",
    "LinkState",
    "Frame",
    "FRAME_TYPES",
    "MESSAGE_NAMES",
    "MsgType",
    "Reject",
    "SIGNAL_NAMES",
    "Setpoint",
    "State",
    "Target",
    "can_filters",
    "cantools_database",
    "decode",
    "encode",
    "encoder_fields",
    "force_word",
    "frame_id",
    "message",
    "seal",
    "word_of",
    "split_id",
    "to_signals",
]

NODE_MAX = 63
DLC = 8
ID_MASK = 0x7FF


class MsgType(IntEnum):
    CONTROL = 0x01
    ENCODER = 0x02
    FORCE_COMMAND = 0x03
    SETPOINT = 0x04
    CONTROLLER_STATUS = 0x08
    CONTROLLER_REJECTS = 0x09
    EMULATOR_STATUS = 0x0A
    EMULATOR_DEBUG = 0x0B
    EMULATOR_FAULTS = 0x0C
    CONTROLLER_HEALTH = 0x0D


class State(IntEnum):
    """Controller lifecycle."""

    INIT = 0
    READY = 1
    ACTIVE = 2
    FAULT = 3
    STOPPED = 4


class Fault(IntFlag):
    FEEDBACK_TIMEOUT = 1
    REJECT_RATE = 2
    BUS_ERROR = 4
    BUS_OFF = 8
    LIMIT = 16
    INTERNAL = 32
    STOP = 64
    FEEDBACK_STALE = 128


class EmuState(IntEnum):
    INIT = 0
    RUNNING = 1
    COMMAND_TIMEOUT = 2
    SILENT = 3
    STOPPED = 4


class EmuFlag(IntFlag):
    """EmulatorStatus.flags bits."""

    COMMAND_TIMEOUT = 1
    IGNORING_COMMANDS = 2
    SILENT = 4
    STALE_COMMANDS = 8


class DriveStatus(IntFlag):
    """Encoder.status, the drive's 4-bit status nibble (0 = OK).

    Bits 0-1 are the EmuFlag bits of the same name. Bit 2: a command received since the last
    frame was refused because it answered an Encoder frame more than the drive's bound old (the
    loop's round trip is too slow: only the drive can see that, it knows when the answered
    sample was taken). Bit 3: the measurement was clipped to the frame's range. (EmuFlag.SILENT
    has no bit here: a silent drive sends no Encoder frame to carry it.)
    """

    COMMAND_TIMEOUT = 1
    IGNORING_COMMANDS = 2
    STALE_COMMANDS = 4
    CLIPPED = 8


class LinkState(IntEnum):
    """E2E supervision state of one received stream (ControllerHealth; otsm_rt.supervision)."""

    INIT = 0
    VALID = 1
    NODATA = 2
    INVALID = 3


class ControlCmd(IntEnum):
    NOP = 0
    CLEAR_FAULT = 1
    ENABLE = 2
    DISABLE = 3
    STOP = 4


class Target(IntFlag):
    CONTROLLER = 1
    EMULATOR = 2
    ALL = 3


class Reject(IntEnum):
    UNKNOWN_ID = 1
    WRONG_NODE = 2
    EXTENDED_ID = 3
    REMOTE_FRAME = 4
    ERROR_FRAME = 5
    WRONG_DLC = 6
    BAD_CRC = 7
    REPEATED = 8
    WRONG_SEQUENCE = 9
    NOT_FINITE = 10
    OUT_OF_RANGE = 11


class FaultKind(IntEnum):
    """Faults the plant emulator injects (counted in EmulatorFaults)."""

    DROP = 1
    DELAY = 2
    CORRUPT_CRC = 3
    REPEAT_COUNTER = 4
    SILENT = 5
    FLOOD = 6
    IGNORE_COMMANDS = 7


# ---------------------------------------------------------------------------------------------
# Scaling. Public so that tools and tests use the same numbers as the DBC.
POSITION_SCALE = 1e-6
POSITION_BITS = 28
VELOCITY_SCALE = 1e-4
VELOCITY_BITS = 20
APPLIED_FORCE_SCALE = 1e-3
APPLIED_FORCE_BITS = 20
FLOAT_LIMIT = 1e6  # |force|, |xi| sanity bound, N

_P_MIN, _P_MAX = -(1 << (POSITION_BITS - 1)), (1 << (POSITION_BITS - 1)) - 1
_V_MIN, _V_MAX = -(1 << (VELOCITY_BITS - 1)), (1 << (VELOCITY_BITS - 1)) - 1
_A_MIN, _A_MAX = -(1 << (APPLIED_FORCE_BITS - 1)), (1 << (APPLIED_FORCE_BITS - 1)) - 1
# Decoding divides by the exact reciprocal: correctly rounded, so a raw 100000 reads 0.1.
_P_DIV, _V_DIV, _A_DIV = 1e6, 1e4, 1e3
POSITION_MIN, POSITION_MAX = _P_MIN / _P_DIV, _P_MAX / _P_DIV
VELOCITY_MIN, VELOCITY_MAX = _V_MIN / _V_DIV, _V_MAX / _V_DIV
APPLIED_FORCE_MIN, APPLIED_FORCE_MAX = _A_MIN / _A_DIV, _A_MAX / _A_DIV
U16_MAX = 0xFFFF
U24_MAX = 0xFFFFFF
U32_MAX = 0xFFFFFFFF
REGIME_MAX = 0x7F

_M28 = (1 << 28) - 1
_M20 = (1 << 20) - 1
_S28 = 1 << 27
_S20 = 1 << 19


# ---------------------------------------------------------------------------------------------
# Frames. Every one has ``counter`` as last field; ``msg_type`` is a class constant.
@dataclass(slots=True)
class Encoder:
    """Drive -> controller, every period: measured position and velocity."""

    msg_type: ClassVar[MsgType] = MsgType.ENCODER
    position: float
    velocity: float
    status: int = 0  # 4-bit drive status, 0 = OK (emulator: bits 0-2 EmuFlag, bit 3 clipped)
    counter: int = 0


@dataclass(slots=True)
class ForceCommand:
    """Controller -> drive, answering one Encoder frame (``answers`` = its counter)."""

    msg_type: ClassVar[MsgType] = MsgType.FORCE_COMMAND
    force: float
    answers: int
    safe: bool = False
    fault: bool = False
    counter: int = 0


@dataclass(slots=True)
class Setpoint:
    """Host -> controller: target position (and velocity) of the axis."""

    msg_type: ClassVar[MsgType] = MsgType.SETPOINT
    position: float
    velocity: float = 0.0
    counter: int = 0


@dataclass(slots=True)
class Control:
    """Host -> controller and/or emulator: lifecycle command."""

    msg_type: ClassVar[MsgType] = MsgType.CONTROL
    command: ControlCmd
    target: Target = Target.ALL
    counter: int = 0


@dataclass(slots=True)
class ControllerStatus:
    """Controller -> host, at the status rate."""

    msg_type: ClassVar[MsgType] = MsgType.CONTROLLER_STATUS
    state: int
    faults: int
    regime: int
    safe: bool
    rejected_total: int  # saturates at 65535
    latency_us: int  # saturates at 65535
    counter: int = 0


@dataclass(slots=True)
class ControllerRejects:
    """Controller -> host: one reject reason and its count, round robin over the reasons."""

    msg_type: ClassVar[MsgType] = MsgType.CONTROLLER_REJECTS
    reason: int
    count: int  # saturates at 2**32 - 1
    counter: int = 0


@dataclass(slots=True)
class ControllerHealth:
    """Controller -> host, at the status rate: link supervision and self-monitoring counters."""

    msg_type: ClassVar[MsgType] = MsgType.CONTROLLER_HEALTH
    feedback_link: int  # LinkState of the Encoder stream
    host_link: int  # LinkState of the Setpoint/Control stream
    overruns: int  # loop stalls longer than the feedback timeout; saturates at 65535
    stale: int  # newest Encoder frames too old to act on; saturates at 65535
    superseded: int  # Encoder frames not answered because a newer one was queued; saturates
    counter: int = 0


@dataclass(slots=True)
class EmulatorStatus:
    """Emulator -> host, at the status rate."""

    msg_type: ClassVar[MsgType] = MsgType.EMULATOR_STATUS
    state: int
    flags: int  # EmuFlag bits
    missed_periods: int  # saturates at 2**24 - 1
    lateness_max_us: int  # saturates at 65535
    counter: int = 0


@dataclass(slots=True)
class EmulatorDebug:
    """Emulator -> host, per tick: perturbation xi and the force actually applied."""

    msg_type: ClassVar[MsgType] = MsgType.EMULATOR_DEBUG
    xi: float
    applied_force: float
    counter: int = 0


@dataclass(slots=True)
class EmulatorFaults:
    """Emulator -> host: one injected fault kind and its count, round robin over the kinds."""

    msg_type: ClassVar[MsgType] = MsgType.EMULATOR_FAULTS
    kind: int
    count: int  # saturates at 2**32 - 1
    counter: int = 0


Frame = (
    Encoder
    | ForceCommand
    | Setpoint
    | Control
    | ControllerStatus
    | ControllerRejects
    | EmulatorStatus
    | EmulatorDebug
    | EmulatorFaults
    | ControllerHealth
)

FRAME_TYPES: dict[MsgType, type] = {
    MsgType.CONTROL: Control,
    MsgType.ENCODER: Encoder,
    MsgType.FORCE_COMMAND: ForceCommand,
    MsgType.SETPOINT: Setpoint,
    MsgType.CONTROLLER_STATUS: ControllerStatus,
    MsgType.CONTROLLER_REJECTS: ControllerRejects,
    MsgType.EMULATOR_STATUS: EmulatorStatus,
    MsgType.EMULATOR_DEBUG: EmulatorDebug,
    MsgType.EMULATOR_FAULTS: EmulatorFaults,
    MsgType.CONTROLLER_HEALTH: ControllerHealth,
}

# DBC message names (config/otsm.dbc), also used in error messages.
MESSAGE_NAMES: dict[MsgType, str] = {t: cls.__name__ for t, cls in FRAME_TYPES.items()}

# Frame field -> DBC signal name (byte 0 is the signal "CRC", which no frame field carries).
SIGNAL_NAMES: dict[type, dict[str, str]] = {
    Control: {"command": "Command", "target": "Target", "counter": "AliveCounter"},
    Encoder: {
        "position": "Position",
        "velocity": "Velocity",
        "status": "Status",
        "counter": "AliveCounter",
    },
    ForceCommand: {
        "force": "Force",
        "answers": "Answers",
        "safe": "Safe",
        "fault": "Fault",
        "counter": "AliveCounter",
    },
    Setpoint: {"position": "Position", "velocity": "Velocity", "counter": "AliveCounter"},
    ControllerStatus: {
        "state": "State",
        "faults": "Faults",
        "regime": "Regime",
        "safe": "Safe",
        "rejected_total": "RejectedTotal",
        "latency_us": "LatencyUs",
        "counter": "AliveCounter",
    },
    ControllerRejects: {"reason": "Reason", "count": "Count", "counter": "AliveCounter"},
    EmulatorStatus: {
        "state": "State",
        "flags": "Flags",
        "missed_periods": "MissedPeriods",
        "lateness_max_us": "LatenessMaxUs",
        "counter": "AliveCounter",
    },
    EmulatorDebug: {"xi": "Xi", "applied_force": "AppliedForce", "counter": "AliveCounter"},
    EmulatorFaults: {"kind": "Kind", "count": "Count", "counter": "AliveCounter"},
    ControllerHealth: {
        "feedback_link": "FeedbackLink",
        "host_link": "HostLink",
        "overruns": "Overruns",
        "stale": "Stale",
        "superseded": "Superseded",
        "counter": "AliveCounter",
    },
}


def to_signals(frame: Frame) -> dict[str, float | int]:
    """The frame as a DBC signal dict (plain numbers, bools as 0/1; no CRC): tools and exports."""
    out: dict[str, float | int] = {}
    for field, sig in SIGNAL_NAMES[type(frame)].items():
        v = getattr(frame, field)
        out[sig] = int(v) if isinstance(v, int) else v
    return out


# ---------------------------------------------------------------------------------------------
# Errors
class DecodeError(Exception):
    """A received frame that must be dropped; ``reason`` says why, ``detail`` names the frame."""

    def __init__(self, reason: Reject, detail: str) -> None:
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason.name}: {self.detail}"


class EncodeError(ValueError):
    """A frame that cannot be put on the wire as given (value out of range, not finite...)."""


# ---------------------------------------------------------------------------------------------
# Ids
_MSGTYPE_BY_VALUE: dict[int, MsgType] = {int(t): t for t in MsgType}


def _check_node(node_id: int) -> None:
    if not (isinstance(node_id, int) and 0 <= node_id <= NODE_MAX):
        raise ValueError(f"node id {node_id!r} is not in 0..{NODE_MAX}")


def frame_id(node_id: int, msg_type: MsgType | int) -> int:
    """The 11-bit arbitration id ``node_id << 5 | msg_type``."""
    _check_node(node_id)
    t = _MSGTYPE_BY_VALUE.get(msg_type)  # type: ignore[call-overload]
    if t is None:
        raise ValueError(f"message type {msg_type!r} is not a MsgType")
    return (node_id << 5) | t


def split_id(arbitration_id: int) -> tuple[int, MsgType | None]:
    """``(node_id, MsgType)`` of an 11-bit id; the type is None for an undefined type."""
    if not (isinstance(arbitration_id, int) and 0 <= arbitration_id <= ID_MASK):
        raise ValueError(f"arbitration id {arbitration_id!r} is not an 11-bit id")
    return arbitration_id >> 5, _MSGTYPE_BY_VALUE.get(arbitration_id & 0x1F)


def can_filters(node_id: int, types: Iterable[MsgType | int]) -> list[dict[str, Any]]:
    """python-can ``can_filters`` that pass exactly these standard ids (kernel-side on SocketCAN)."""
    out: list[dict[str, Any]] = []
    seen: set[int] = set()
    for t in types:
        fid = frame_id(node_id, t)
        if fid not in seen:
            seen.add(fid)
            out.append({"can_id": fid, "can_mask": ID_MASK, "extended": False})
    return out


def _describe(aid: int) -> str:
    node, t = aid >> 5, _MSGTYPE_BY_VALUE.get(aid & 0x1F)
    name = MESSAGE_NAMES[t] if t is not None else f"type 0x{aid & 0x1F:02X}"
    return f"id 0x{aid:03X} ({name}, node {node})"


# ---------------------------------------------------------------------------------------------
# Encoding helpers (raise EncodeError naming frame, field, value and the allowed range)
_F32 = struct.Struct("<f")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_f32_pack = _F32.pack
_u32_unpack = _U32.unpack
_u64_unpack = _U64.unpack
_f32_unpack_from = _F32.unpack_from


def _bad(frame: object, field: str, value: object, why: str) -> EncodeError:
    return EncodeError(f"{type(frame).__name__}.{field}={value!r}: {why}")


def _fixed(frame: object, field: str, x: float, scale: float, rmin: int, rmax: int) -> int:
    try:
        r = round(x / scale)
    except (ValueError, OverflowError):
        raise _bad(frame, field, x, "not finite") from None
    if r < rmin or r > rmax:
        raise _bad(frame, field, x, f"out of range [{rmin * scale:.10g}, {rmax * scale:.10g}]")
    return r


def _f32_bits(frame: object, field: str, x: float) -> int:
    if not -FLOAT_LIMIT <= x <= FLOAT_LIMIT:
        why = (
            "not finite"
            if x != x or x in (float("inf"), float("-inf"))
            else (f"out of range [-{FLOAT_LIMIT:g}, {FLOAT_LIMIT:g}]")
        )
        raise _bad(frame, field, x, why)
    return _u32_unpack(_f32_pack(x))[0]


def _nibble(frame: object, field: str, v: int) -> int:
    if not 0 <= v <= 15:
        raise _bad(frame, field, v, "not in 0..15")
    return v


def _member(frame: object, field: str, v: int, allowed: frozenset[int], enum: type) -> int:
    if v not in allowed:
        raise _bad(frame, field, v, f"not a {enum.__name__} ({sorted(allowed)})")
    return int(v)


def _saturate(frame: object, field: str, v: int, vmax: int) -> int:
    v = int(v)
    if v < 0:
        raise _bad(frame, field, v, "negative")
    return v if v < vmax else vmax


def _bits(frame: object, field: str, v: int, mask: int) -> int:
    if v < 0 or v & ~mask:
        raise _bad(frame, field, v, f"has bits outside 0x{mask:X}")
    return int(v)


_STATE_VALUES = frozenset(int(v) for v in State)
_EMUSTATE_VALUES = frozenset(int(v) for v in EmuState)
_CMD_VALUES = frozenset(int(v) for v in ControlCmd)
_TARGET_VALUES = frozenset((1, 2, 3))
_REJECT_VALUES = frozenset(int(v) for v in Reject)
_FAULTKIND_VALUES = frozenset(int(v) for v in FaultKind)
_LINK_VALUES = frozenset(int(v) for v in LinkState)
_FAULT_MASK = 0xFF
_EMUFLAG_MASK = 0x0F


# Each _enc_* returns the 64-bit word with byte 0 (CRC) still 0.
def _enc_encoder(f: Encoder) -> int:
    c = f.counter
    if not 0 <= c <= 15:
        raise _bad(f, "counter", c, "not in 0..15")
    st = f.status
    if not 0 <= st <= 15:
        raise _bad(f, "status", st, "not in 0..15")
    try:  # fast path; on any problem, _fixed() names the field
        p = round(f.position / POSITION_SCALE)
        v = round(f.velocity / VELOCITY_SCALE)
        ok = _P_MIN <= p <= _P_MAX and _V_MIN <= v <= _V_MAX
    except (ValueError, OverflowError):
        ok = False
    if not ok:
        p = _fixed(f, "position", f.position, POSITION_SCALE, _P_MIN, _P_MAX)
        v = _fixed(f, "velocity", f.velocity, VELOCITY_SCALE, _V_MIN, _V_MAX)
    return (c << 8) | (st << 12) | ((p & _M28) << 16) | ((v & _M20) << 44)


def _enc_force(f: ForceCommand) -> int:
    c = f.counter
    if not 0 <= c <= 15:
        raise _bad(f, "counter", c, "not in 0..15")
    a = f.answers
    if not 0 <= a <= 15:
        raise _bad(f, "answers", a, "not in 0..15")
    x = f.force
    if not -FLOAT_LIMIT <= x <= FLOAT_LIMIT:
        _f32_bits(f, "force", x)
    return force_word(x, a, f.safe, f.fault, c)


def force_word(force: float, answers: int, safe: bool, fault: bool, counter: int) -> int:
    """The unsealed 64-bit ForceCommand word (CRC byte 0) from plain, already checked values:
    the one layout :func:`encode` and the controller's lean SocketCAN path both use."""
    return ((counter << 8) | (answers << 12) | (_u32_unpack(_f32_pack(force))[0] << 16)
            | ((1 if safe else 0) | (2 if fault else 0)) << 48)


def _enc_setpoint(f: Setpoint) -> int:
    c = _nibble(f, "counter", f.counter)
    p = _fixed(f, "position", f.position, POSITION_SCALE, _P_MIN, _P_MAX)
    v = _fixed(f, "velocity", f.velocity, VELOCITY_SCALE, _V_MIN, _V_MAX)
    return (c << 8) | ((p & _M28) << 16) | ((v & _M20) << 44)


def _enc_control(f: Control) -> int:
    c = _nibble(f, "counter", f.counter)
    cmd = _member(f, "command", f.command, _CMD_VALUES, ControlCmd)
    tgt = _member(f, "target", f.target, _TARGET_VALUES, Target)
    return (c << 8) | (cmd << 16) | (tgt << 24)


def _enc_cstatus(f: ControllerStatus) -> int:
    c = _nibble(f, "counter", f.counter)
    st = _member(f, "state", f.state, _STATE_VALUES, State)
    faults = _bits(f, "faults", f.faults, _FAULT_MASK)
    regime = f.regime
    if not 0 <= regime <= REGIME_MAX:
        raise _bad(f, "regime", regime, f"not in 0..{REGIME_MAX}")
    safe = 1 if f.safe else 0
    rej = _saturate(f, "rejected_total", f.rejected_total, U16_MAX)
    lat = _saturate(f, "latency_us", f.latency_us, U16_MAX)
    return (
        (c << 8)
        | (st << 12)
        | (faults << 16)
        | (int(regime) << 24)
        | (safe << 31)
        | (rej << 32)
        | (lat << 48)
    )


def _enc_rejects(f: ControllerRejects) -> int:
    c = _nibble(f, "counter", f.counter)
    reason = _member(f, "reason", f.reason, _REJECT_VALUES, Reject)
    n = _saturate(f, "count", f.count, U32_MAX)
    return (c << 8) | (reason << 16) | (n << 32)


def _enc_estatus(f: EmulatorStatus) -> int:
    c = _nibble(f, "counter", f.counter)
    st = _member(f, "state", f.state, _EMUSTATE_VALUES, EmuState)
    flags = _bits(f, "flags", f.flags, _EMUFLAG_MASK)
    missed = _saturate(f, "missed_periods", f.missed_periods, U24_MAX)
    lat = _saturate(f, "lateness_max_us", f.lateness_max_us, U16_MAX)
    return (c << 8) | (st << 12) | (flags << 16) | (missed << 24) | (lat << 48)


def _enc_debug(f: EmulatorDebug) -> int:
    c = _nibble(f, "counter", f.counter)
    a = _fixed(f, "applied_force", f.applied_force, APPLIED_FORCE_SCALE, _A_MIN, _A_MAX)
    xi = _f32_bits(f, "xi", f.xi)
    return (c << 8) | ((a & _M20) << 12) | (xi << 32)


def _enc_efaults(f: EmulatorFaults) -> int:
    c = _nibble(f, "counter", f.counter)
    kind = _member(f, "kind", f.kind, _FAULTKIND_VALUES, FaultKind)
    n = _saturate(f, "count", f.count, U32_MAX)
    return (c << 8) | (kind << 16) | (n << 32)


def _enc_health(f: ControllerHealth) -> int:
    c = _nibble(f, "counter", f.counter)
    fb = _member(f, "feedback_link", f.feedback_link, _LINK_VALUES, LinkState)
    host = _member(f, "host_link", f.host_link, _LINK_VALUES, LinkState)
    ov = _saturate(f, "overruns", f.overruns, U16_MAX)
    st = _saturate(f, "stale", f.stale, U16_MAX)
    sup = _saturate(f, "superseded", f.superseded, U16_MAX)
    return (c << 8) | (fb << 12) | (host << 14) | (ov << 16) | (st << 32) | (sup << 48)


_ENCODERS: dict[type, tuple[int, Callable[[Any], int]]] = {
    Control: (MsgType.CONTROL, _enc_control),
    Encoder: (MsgType.ENCODER, _enc_encoder),
    ForceCommand: (MsgType.FORCE_COMMAND, _enc_force),
    Setpoint: (MsgType.SETPOINT, _enc_setpoint),
    ControllerStatus: (MsgType.CONTROLLER_STATUS, _enc_cstatus),
    ControllerRejects: (MsgType.CONTROLLER_REJECTS, _enc_rejects),
    EmulatorStatus: (MsgType.EMULATOR_STATUS, _enc_estatus),
    EmulatorDebug: (MsgType.EMULATOR_DEBUG, _enc_debug),
    EmulatorFaults: (MsgType.EMULATOR_FAULTS, _enc_efaults),
    ControllerHealth: (MsgType.CONTROLLER_HEALTH, _enc_health),
}

# Data ids per (arbitration id, counter), flat: _DIDS[aid << 4 | counter]; only defined types.
_DIDS: list[int] = [0] * ((ID_MASK + 1) << 4)
for _node in range(NODE_MAX + 1):
    for _t in MsgType:
        _aid = (_node << 5) | _t
        for _c in range(16):
            _DIDS[(_aid << 4) | _c] = e2e.data_id(_aid, _c)

_T16 = e2e._T16
_Message = can.Message


def encode(frame: Frame, node_id: int) -> can.Message:
    """Encode *frame* for axis *node_id*: CRC computed here, counter taken from ``frame.counter``.

    Raises EncodeError (a ValueError) for a value that cannot be sent, ValueError for a bad node
    id, TypeError for an object that is not a frame.
    """
    try:
        t, enc = _ENCODERS[type(frame)]
    except KeyError:
        raise TypeError(f"not an otsm-rt frame: {type(frame).__name__}") from None
    if not 0 <= node_id <= NODE_MAX:
        _check_node(node_id)
    aid = (node_id << 5) | t
    return message(aid, seal(enc(frame), aid))


def message(aid: int, w: int) -> can.Message:
    """The python-can message carrying the sealed word *w* under the standard id *aid*."""
    return _Message(
        arbitration_id=aid,
        is_extended_id=False,
        dlc=DLC,
        data=bytearray(w.to_bytes(8, "little")),
        is_rx=False,
    )


def seal(w: int, aid: int) -> int:
    """*w* (byte 0 zero) with its E2E CRC for *aid* in byte 0: the sending half of the wire
    format, shared by :func:`encode` and the lean path (e2e.crc_word inlined; tests check both
    agree)."""
    t16 = _T16
    s = t16[((w >> 8) & 0xFFFF) ^ 0xFF]
    s = t16[((w >> 24) & 0xFFFF) ^ s]
    s = t16[((w >> 40) & 0xFFFF) ^ s]
    return w | t16[((w >> 56) ^ s) | (_DIDS[(aid << 4) | ((w >> 8) & 0x0F)] << 8)] ^ 0xFF


# ---------------------------------------------------------------------------------------------
# Decoding. Each _dec_* gets the 64-bit word (CRC already checked), the raw data and the id.
def _reject(reason: Reject, aid: int, what: str) -> DecodeError:
    return DecodeError(reason, f"{_describe(aid)}: {what}")


_STATE_BY_VALUE: dict[int, State] = {int(v): v for v in State}
_EMUSTATE_BY_VALUE: dict[int, EmuState] = {int(v): v for v in EmuState}
_CMD_BY_VALUE: dict[int, ControlCmd] = {int(v): v for v in ControlCmd}
_TARGET_BY_VALUE: dict[int, Target] = {1: Target.CONTROLLER, 2: Target.EMULATOR, 3: Target.ALL}
_REJECT_BY_VALUE: dict[int, Reject] = {int(v): v for v in Reject}
_FAULTKIND_BY_VALUE: dict[int, FaultKind] = {int(v): v for v in FaultKind}
_LINK_BY_VALUE: tuple[LinkState, ...] = tuple(LinkState(v) for v in range(4))
_FAULTS: tuple[Fault, ...] = tuple(Fault(v) for v in range(_FAULT_MASK + 1))
_EMUFLAGS: tuple[EmuFlag, ...] = tuple(EmuFlag(v) for v in range(_EMUFLAG_MASK + 1))


def encoder_fields(w: int) -> tuple[float, float, int, int]:
    """``(position, velocity, status, counter)`` of a checked Encoder word (no field can be
    out of range): what :func:`decode` puts in an :class:`Encoder`, for the lean path too."""
    return (
        ((((w >> 16) & _M28) ^ _S28) - _S28) / _P_DIV,
        (((w >> 44) ^ _S20) - _S20) / _V_DIV,
        (w >> 12) & 0x0F,
        (w >> 8) & 0x0F,
    )


def _dec_encoder(w: int, data: Any, aid: int) -> Encoder:
    return Encoder(*encoder_fields(w))


def _float32(w: int, shift: int, data: Any, offset: int, aid: int, field: str) -> float:
    if (w >> shift) & 0x7F800000 == 0x7F800000:
        raise _reject(Reject.NOT_FINITE, aid, f"{field} is {_f32_unpack_from(data, offset)[0]}")
    x = _f32_unpack_from(data, offset)[0]
    if not -FLOAT_LIMIT <= x <= FLOAT_LIMIT:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"|{field}| = {abs(x):g} > {FLOAT_LIMIT:g}")
    return x


def _dec_force(w: int, data: Any, aid: int) -> ForceCommand:
    if w >> 50:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"reserved bits set (0x{w >> 50:X} << 50)")
    return ForceCommand(
        _float32(w, 16, data, 2, aid, "force"),
        (w >> 12) & 0x0F,
        bool((w >> 48) & 1),
        bool((w >> 49) & 1),
        (w >> 8) & 0x0F,
    )


def _dec_setpoint(w: int, data: Any, aid: int) -> Setpoint:
    if w & 0xF000:
        raise _reject(Reject.OUT_OF_RANGE, aid, "reserved bits 12-15 set")
    return Setpoint(
        ((((w >> 16) & _M28) ^ _S28) - _S28) / _P_DIV,
        (((w >> 44) ^ _S20) - _S20) / _V_DIV,
        (w >> 8) & 0x0F,
    )


def _dec_control(w: int, data: Any, aid: int) -> Control:
    if w & 0xFFFFFFFF0000F000:
        raise _reject(Reject.OUT_OF_RANGE, aid, "reserved bits set")
    cmd = _CMD_BY_VALUE.get((w >> 16) & 0xFF)
    if cmd is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"command {(w >> 16) & 0xFF} is not a ControlCmd")
    tgt = _TARGET_BY_VALUE.get((w >> 24) & 0xFF)
    if tgt is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"target {(w >> 24) & 0xFF} is not 1..3")
    return Control(cmd, tgt, (w >> 8) & 0x0F)


def _dec_cstatus(w: int, data: Any, aid: int) -> ControllerStatus:
    st = _STATE_BY_VALUE.get((w >> 12) & 0x0F)
    if st is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"state {(w >> 12) & 0x0F} is not a State")
    faults = (w >> 16) & _FAULT_MASK  # every bit of the byte is a Fault
    return ControllerStatus(
        st,
        _FAULTS[faults],
        (w >> 24) & REGIME_MAX,
        bool((w >> 31) & 1),
        (w >> 32) & 0xFFFF,
        w >> 48,
        (w >> 8) & 0x0F,
    )


def _dec_rejects(w: int, data: Any, aid: int) -> ControllerRejects:
    if w & 0xFF00F000:
        raise _reject(Reject.OUT_OF_RANGE, aid, "reserved bits set")
    reason = _REJECT_BY_VALUE.get((w >> 16) & 0xFF)
    if reason is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"reason {(w >> 16) & 0xFF} is not a Reject")
    return ControllerRejects(reason, w >> 32, (w >> 8) & 0x0F)


def _dec_estatus(w: int, data: Any, aid: int) -> EmulatorStatus:
    st = _EMUSTATE_BY_VALUE.get((w >> 12) & 0x0F)
    if st is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"state {(w >> 12) & 0x0F} is not an EmuState")
    flags = (w >> 16) & 0xFF
    if flags & ~_EMUFLAG_MASK:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"flags 0x{flags:02X} has undefined bits")
    return EmulatorStatus(st, _EMUFLAGS[flags], (w >> 24) & 0xFFFFFF, w >> 48, (w >> 8) & 0x0F)


def _dec_debug(w: int, data: Any, aid: int) -> EmulatorDebug:
    return EmulatorDebug(
        _float32(w, 32, data, 4, aid, "xi"),
        ((((w >> 12) & _M20) ^ _S20) - _S20) / _A_DIV,
        (w >> 8) & 0x0F,
    )


def _dec_efaults(w: int, data: Any, aid: int) -> EmulatorFaults:
    if w & 0xFF00F000:
        raise _reject(Reject.OUT_OF_RANGE, aid, "reserved bits set")
    kind = _FAULTKIND_BY_VALUE.get((w >> 16) & 0xFF)
    if kind is None:
        raise _reject(Reject.OUT_OF_RANGE, aid, f"kind {(w >> 16) & 0xFF} is not a FaultKind")
    return EmulatorFaults(kind, w >> 32, (w >> 8) & 0x0F)


def _dec_health(w: int, data: Any, aid: int) -> ControllerHealth:
    return ControllerHealth(
        _LINK_BY_VALUE[(w >> 12) & 3],
        _LINK_BY_VALUE[(w >> 14) & 3],
        (w >> 16) & 0xFFFF,
        (w >> 32) & 0xFFFF,
        w >> 48,
        (w >> 8) & 0x0F,
    )


_DECODERS_BY_TYPE: dict[MsgType, Callable[[int, Any, int], Any]] = {
    MsgType.CONTROL: _dec_control,
    MsgType.ENCODER: _dec_encoder,
    MsgType.FORCE_COMMAND: _dec_force,
    MsgType.SETPOINT: _dec_setpoint,
    MsgType.CONTROLLER_STATUS: _dec_cstatus,
    MsgType.CONTROLLER_REJECTS: _dec_rejects,
    MsgType.EMULATOR_STATUS: _dec_estatus,
    MsgType.EMULATOR_DEBUG: _dec_debug,
    MsgType.EMULATOR_FAULTS: _dec_efaults,
    MsgType.CONTROLLER_HEALTH: _dec_health,
}
# Indexed by the 5-bit type field; None = undefined type.
_DECODERS: tuple[Callable[[int, Any, int], Any] | None, ...] = tuple(
    _DECODERS_BY_TYPE.get(_MSGTYPE_BY_VALUE.get(i))
    for i in range(32)  # type: ignore[arg-type]
)


def _decode(msg: can.Message) -> Frame:
    if msg.is_error_frame:
        raise DecodeError(Reject.ERROR_FRAME, f"error frame (id 0x{msg.arbitration_id:X})")
    aid = msg.arbitration_id
    if msg.is_extended_id:
        raise DecodeError(Reject.EXTENDED_ID, f"extended id 0x{aid:08X}")
    if msg.is_remote_frame:
        raise _reject(Reject.REMOTE_FRAME, aid, "remote frame")
    if not 0 <= aid <= ID_MASK:
        raise DecodeError(Reject.UNKNOWN_ID, f"id 0x{aid:X} is not an 11-bit id")
    dec = _DECODERS[aid & 0x1F]
    if dec is None:
        raise DecodeError(
            Reject.UNKNOWN_ID, f"id 0x{aid:03X}: message type 0x{aid & 0x1F:02X} is not defined"
        )
    data = msg.data
    if msg.dlc != DLC or len(data) != DLC or msg.is_fd:
        what = "CAN FD frame" if msg.is_fd else f"dlc {msg.dlc}, {len(data)} data bytes"
        raise _reject(Reject.WRONG_DLC, aid, f"{what}, expected classic CAN with 8 bytes")
    return dec(word_of(data, aid), data, aid)


def word_of(data: Any, aid: int) -> int:
    """The 64-bit word of 8 data bytes received under the defined 11-bit *aid*, CRC checked
    (raises DecodeError BAD_CRC): the receiving half of the wire format, shared by
    :func:`decode` and the lean path. Field checks follow in the type's decoder."""
    w = _u64_unpack(data)[0]
    c = (w >> 8) & 0x0F
    t16 = _T16  # e2e.crc_word inlined
    s = t16[((w >> 8) & 0xFFFF) ^ 0xFF]
    s = t16[((w >> 24) & 0xFFFF) ^ s]
    s = t16[((w >> 40) & 0xFFFF) ^ s]
    crc = t16[((w >> 56) ^ s) | (_DIDS[(aid << 4) | c] << 8)] ^ 0xFF
    if crc != w & 0xFF:
        raise _reject(
            Reject.BAD_CRC, aid, f"CRC 0x{w & 0xFF:02X}, expected 0x{crc:02X} (counter {c})"
        )
    return w


def decode(msg: can.Message) -> Frame:
    """Decode one received frame. Stateless; raises DecodeError(reason, detail) and nothing else.

    Checks, in order: error frame, extended id, remote frame, 11-bit id of a defined type,
    classic CAN with DLC 8, CRC (with the data id of this id and counter), then the fields
    (non-finite floats, values out of range, reserved bits). Node and sequence are the
    receiver's business (:class:`otsm_rt.validate.RxValidator`).
    """
    try:
        return _decode(msg)
    except DecodeError:
        raise
    except Exception as exc:  # a malformed object (data not bytes, id not an int...)
        raise DecodeError(Reject.WRONG_DLC, f"malformed frame object: {exc!r}") from exc


# ---------------------------------------------------------------------------------------------
# cantools (tests and tools only; imported lazily so the daemon never loads it)
def cantools_database(node_id: int = 0, dbc: str | Path | None = None) -> Any:
    """The DBC as a cantools database for axis *node_id*: ids shifted by ``node_id << 5`` and each
    message carrying its AUTOSAR profile-2 properties (``autosar.e2e.data_ids``), so that
    ``cantools.autosar.check_profile2_crc(data, msg)`` works on our frames.
    """
    import cantools
    from cantools.database.can.formats.arxml.end_to_end_properties import (
        AutosarEnd2EndProperties,
    )
    from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics

    from .paths import dbc_path

    _check_node(node_id)
    db = cantools.database.load_file(str(dbc if dbc is not None else dbc_path()), strict=True)
    for m in db.messages:
        m.frame_id = (node_id << 5) | (m.frame_id & 0x1F)
        props = AutosarEnd2EndProperties()
        props.category = "Profile2"
        props.data_ids = e2e.data_ids(m.frame_id)
        props.payload_length = DLC
        spec = AutosarMessageSpecifics()
        spec.e2e = props
        m.autosar = spec
    db.refresh()
    return db

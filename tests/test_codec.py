"""Wire format (otsm_rt/codec.py) against the contract and against config/otsm.dbc via cantools."""

from __future__ import annotations

import dataclasses
import math
import random
import struct
import uuid

import can
import cantools
import pytest
from cantools.autosar import check_profile2_crc

from otsm_rt import codec, e2e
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
    EncodeError,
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
from otsm_rt.paths import dbc_path


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# ------------------------------------------------------------------------------------------------
# Contract constants


def test_enum_values_are_the_contract():
    assert {t.name: t.value for t in MsgType} == {
        "CONTROL": 1, "ENCODER": 2, "FORCE_COMMAND": 3, "SETPOINT": 4, "CONTROLLER_STATUS": 8,
        "CONTROLLER_REJECTS": 9, "EMULATOR_STATUS": 10, "EMULATOR_DEBUG": 11,
        "EMULATOR_FAULTS": 12, "CONTROLLER_HEALTH": 13,
    }  # fmt: skip
    assert [(s.name, s.value) for s in State] == [
        ("INIT", 0), ("READY", 1), ("ACTIVE", 2), ("FAULT", 3), ("STOPPED", 4)]  # fmt: skip
    assert {f.name: f.value for f in Fault} == {
        "FEEDBACK_TIMEOUT": 1, "REJECT_RATE": 2, "BUS_ERROR": 4, "BUS_OFF": 8, "LIMIT": 16,
        "INTERNAL": 32, "STOP": 64, "FEEDBACK_STALE": 128}  # fmt: skip
    assert [(s.name, s.value) for s in EmuState] == [
        ("INIT", 0), ("RUNNING", 1), ("COMMAND_TIMEOUT", 2), ("SILENT", 3), ("STOPPED", 4)]  # fmt: skip
    assert [(c.name, c.value) for c in ControlCmd] == [
        ("NOP", 0), ("CLEAR_FAULT", 1), ("ENABLE", 2), ("DISABLE", 3), ("STOP", 4)]  # fmt: skip
    assert (Target.CONTROLLER, Target.EMULATOR, Target.ALL) == (1, 2, 3)
    assert [(r.name, r.value) for r in Reject] == [
        ("UNKNOWN_ID", 1), ("WRONG_NODE", 2), ("EXTENDED_ID", 3), ("REMOTE_FRAME", 4),
        ("ERROR_FRAME", 5), ("WRONG_DLC", 6), ("BAD_CRC", 7), ("REPEATED", 8),
        ("WRONG_SEQUENCE", 9), ("NOT_FINITE", 10), ("OUT_OF_RANGE", 11)]  # fmt: skip
    assert [(k.name, k.value) for k in FaultKind] == [
        ("DROP", 1), ("DELAY", 2), ("CORRUPT_CRC", 3), ("REPEAT_COUNTER", 4), ("SILENT", 5),
        ("FLOOD", 6), ("IGNORE_COMMANDS", 7)]  # fmt: skip


def test_frames_are_slotted_dataclasses_with_counter_last():
    expected = {
        Encoder: ["position", "velocity", "status", "counter"],
        ForceCommand: ["force", "answers", "safe", "fault", "counter"],
        Setpoint: ["position", "velocity", "counter"],
        Control: ["command", "target", "counter"],
        ControllerStatus: ["state", "faults", "regime", "safe", "rejected_total", "latency_us",
                           "counter"],
        ControllerRejects: ["reason", "count", "counter"],
        EmulatorStatus: ["state", "flags", "missed_periods", "lateness_max_us", "counter"],
        EmulatorDebug: ["xi", "applied_force", "counter"],
        EmulatorFaults: ["kind", "count", "counter"],
        codec.ControllerHealth: ["feedback_link", "host_link", "overruns", "stale",
                                 "superseded", "counter"],
    }  # fmt: skip
    assert set(expected) == set(codec.FRAME_TYPES.values())
    for cls, fields in expected.items():
        assert [f.name for f in dataclasses.fields(cls)] == fields
        assert hasattr(cls, "__slots__")
        assert codec.FRAME_TYPES[cls.msg_type] is cls
    assert Encoder(1.0, 2.0).status == 0 and Encoder(1.0, 2.0).counter == 0
    assert ForceCommand(1.0, 3).safe is False and ForceCommand(1.0, 3).fault is False
    assert Setpoint(1.0).velocity == 0.0
    assert Control(ControlCmd.ENABLE).target == Target.ALL


# ------------------------------------------------------------------------------------------------
# Ids and filters


def test_frame_id_and_split_id():
    assert codec.frame_id(0, MsgType.ENCODER) == 0x002
    assert codec.frame_id(1, MsgType.ENCODER) == 0x022
    assert codec.frame_id(63, MsgType.EMULATOR_FAULTS) == 0x7EC
    assert codec.frame_id(5, 3) == (5 << 5) | 3
    for node in range(64):
        for t in MsgType:
            assert codec.split_id(codec.frame_id(node, t)) == (node, t)
    assert codec.split_id(0x7FF) == (63, None)
    assert codec.split_id(0x000) == (0, None)
    for bad_node in (-1, 64, 1.0):
        with pytest.raises(ValueError, match="node id"):
            codec.frame_id(bad_node, MsgType.ENCODER)
    with pytest.raises(ValueError, match="MsgType"):
        codec.frame_id(0, 5)
    for bad_id in (-1, 0x800, 0x1FFFFFFF):
        with pytest.raises(ValueError, match="11-bit"):
            codec.split_id(bad_id)


def test_can_filters_pass_exactly_the_requested_standard_ids():
    filters = codec.can_filters(2, [MsgType.ENCODER, MsgType.CONTROL, MsgType.ENCODER])
    assert filters == [
        {"can_id": 0x042, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x041, "can_mask": 0x7FF, "extended": False},
    ]
    channel = f"otsm-test-{uuid.uuid4().hex}"
    with (
        can.Bus(interface="virtual", channel=channel, can_filters=filters) as rx,
        can.Bus(interface="virtual", channel=channel) as tx,
    ):
        sent = []
        for node in (1, 2, 3):
            for t in MsgType:
                sent.append(codec.frame_id(node, t))
                tx.send(
                    can.Message(
                        arbitration_id=codec.frame_id(node, t), is_extended_id=False, data=bytes(8)
                    )
                )
        tx.send(can.Message(arbitration_id=0x042, is_extended_id=True, data=bytes(8)))
        got = []
        while (m := rx.recv(timeout=0.2)) is not None:
            got.append((m.arbitration_id, m.is_extended_id))
        assert sorted(got) == [(0x041, False), (0x042, False)]
        assert len(sent) == 3 * len(MsgType) == 30


# ------------------------------------------------------------------------------------------------
# Round trips


def roundtrip(frame, node=0):
    msg = codec.encode(frame, node)
    assert msg.arbitration_id == codec.frame_id(node, frame.msg_type)
    assert msg.is_extended_id is False and msg.is_remote_frame is False and msg.is_fd is False
    assert msg.dlc == 8 and len(msg.data) == 8
    assert e2e.check_crc(msg.data, msg.arbitration_id)
    assert msg.data[1] & 0x0F == frame.counter
    out = codec.decode(msg)
    assert type(out) is type(frame)
    # canonical: what we decode re-encodes to the very same bytes
    assert codec.encode(out, node).data == msg.data
    return out, msg


P_LSB, V_LSB, A_LSB = 1e-6, 1e-4, 1e-3
EDGE_POS = [0.0, -0.0, 1e-5, -1e-5, 1e-6, -1e-6, 5e-7 + 1e-12, 0.1, -1.0, 123.456789,
            codec.POSITION_MAX, codec.POSITION_MIN]  # fmt: skip
EDGE_VEL = [0.0, -0.0, 1e-4, -1e-4, 0.0129, 3.16, -5.0, codec.VELOCITY_MAX, codec.VELOCITY_MIN]


@pytest.mark.parametrize("cls", [Encoder, Setpoint])
def test_position_velocity_roundtrip_edges(cls):
    for i, (p, v) in enumerate((p, v) for p in EDGE_POS for v in EDGE_VEL):
        kw = {"status": i % 16} if cls is Encoder else {}
        out, _ = roundtrip(cls(p, v, counter=i % 16, **kw))
        assert abs(out.position - p) <= P_LSB / 2 + 1e-15
        assert abs(out.velocity - v) <= V_LSB / 2 + 1e-15
        assert out.counter == i % 16
        if cls is Encoder:
            assert out.status == i % 16
    # values on the grid come back exactly (decoding is correctly rounded)
    out, _ = roundtrip(cls(0.1, -0.5))
    assert (out.position, out.velocity) == (0.1, -0.5)
    out, _ = roundtrip(cls(-1e-5, 1e-4))
    assert (out.position, out.velocity) == (-1e-5, 1e-4)
    # 1e-5 positions keep 10 steps of resolution: 1.3e-5 and 1.4e-5 stay apart
    a, _ = roundtrip(cls(1.3e-5, 0.0))
    b, _ = roundtrip(cls(1.4e-5, 0.0))
    assert a.position == 1.3e-5 and b.position == 1.4e-5
    # negative zero goes out as raw 0 and reads +0.0 (sign(0) = 0 either way)
    out, msg = roundtrip(cls(-0.0, -0.0))
    assert out.position == 0.0 and out.velocity == 0.0
    assert msg.data[2:] == bytes(6)


def test_position_velocity_limits_are_the_raw_ranges():
    assert codec.POSITION_MAX == 134.217727
    assert codec.POSITION_MIN == -134.217728
    assert (codec.VELOCITY_MIN, codec.VELOCITY_MAX) == (-52.4288, 52.4287)
    assert (codec.APPLIED_FORCE_MIN, codec.APPLIED_FORCE_MAX) == (-524.288, 524.287)
    for cls in (Encoder, Setpoint):
        with pytest.raises(EncodeError, match=r"position=.*out of range"):
            codec.encode(cls(codec.POSITION_MAX + 1e-6, 0.0), 0)
        with pytest.raises(EncodeError, match=r"position=.*out of range"):
            codec.encode(cls(codec.POSITION_MIN - 1e-6, 0.0), 0)
        with pytest.raises(EncodeError, match=r"velocity=.*out of range"):
            codec.encode(cls(0.0, codec.VELOCITY_MAX + 1e-4), 0)
        with pytest.raises(EncodeError, match=r"velocity=.*out of range"):
            codec.encode(cls(0.0, -60.0), 0)
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(EncodeError, match=r"position=.*not finite"):
                codec.encode(cls(bad, 0.0), 0)
            with pytest.raises(EncodeError, match=r"velocity=.*not finite"):
                codec.encode(cls(0.0, bad), 0)
        with pytest.raises(EncodeError, match="counter"):
            codec.encode(cls(0.0, 0.0, counter=16), 0)
    with pytest.raises(EncodeError, match="status"):
        codec.encode(Encoder(0.0, 0.0, status=16), 0)


def test_force_command_roundtrip():
    for i, force in enumerate([0.0, -0.0, 1.0, -1.0, 0.3, -0.7, 1e-30, 123456.789, 1e6, -1e6]):
        for safe in (False, True):
            for fault in (False, True):
                out, msg = roundtrip(ForceCommand(force, (i * 3) % 16, safe, fault, i % 16))
                assert out.force == f32(force)
                assert math.copysign(1.0, out.force) == math.copysign(1.0, force)
                assert out.answers == (i * 3) % 16
                assert out.safe is safe and out.fault is fault
    # the bang-bang values are exact
    for u in (1.0, -1.0, 0.0, 2.5):
        assert codec.decode(codec.encode(ForceCommand(u, 0), 0)).force == u
    for bad, why in ((math.nan, "not finite"), (math.inf, "not finite"),
                     (-math.inf, "not finite"), (1e6 * (1 + 1e-9), "out of range"),
                     (3.5e38, "out of range"), (1e300, "out of range")):  # fmt: skip
        with pytest.raises(EncodeError, match=rf"ForceCommand\.force=.*{why}"):
            codec.encode(ForceCommand(bad, 0), 0)
    with pytest.raises(EncodeError, match="answers"):
        codec.encode(ForceCommand(0.0, 16), 0)
    with pytest.raises(EncodeError, match="answers"):
        codec.encode(ForceCommand(0.0, -1), 0)


def test_control_roundtrip_every_command_and_target():
    for cmd in ControlCmd:
        for target in (Target.CONTROLLER, Target.EMULATOR, Target.ALL):
            out, _ = roundtrip(Control(cmd, target, cmd + target))
            assert out.command is cmd and out.target is target
    out, _ = roundtrip(Control(2, 3))  # plain ints accepted, enums returned
    assert out.command is ControlCmd.ENABLE and out.target is Target.ALL
    with pytest.raises(EncodeError, match="command"):
        codec.encode(Control(5), 0)
    with pytest.raises(EncodeError, match="target"):
        codec.encode(Control(ControlCmd.STOP, 0), 0)
    with pytest.raises(EncodeError, match="target"):
        codec.encode(Control(ControlCmd.STOP, 4), 0)


def test_controller_status_roundtrip_and_saturation():
    for state in State:
        for faults in (0, 1, 0x55, 0x7F, 0xFF):
            out, _ = roundtrip(ControllerStatus(state, faults, faults % 128, bool(faults & 1),
                                                faults * 100, faults * 7, state))  # fmt: skip
            assert out.state is state and out.faults == faults
            assert isinstance(out.faults, Fault)
            assert out.regime == faults % 128 and out.safe is bool(faults & 1)
            assert (out.rejected_total, out.latency_us) == (faults * 100, faults * 7)
    out, _ = roundtrip(ControllerStatus(State.FAULT, Fault.STOP | Fault.LIMIT, 127, True,
                                        65535, 65535))  # fmt: skip
    assert (out.rejected_total, out.latency_us, out.regime) == (65535, 65535, 127)
    out, _ = roundtrip(ControllerStatus(State.FAULT, 0, 0, False, 10**9, 65536))
    assert (out.rejected_total, out.latency_us) == (65535, 65535)  # saturated, not wrapped
    out, _ = roundtrip(ControllerStatus(State.ACTIVE, 0, 0, False, 3, 123.7))
    assert out.latency_us == 123
    for kw, match in (({"state": 5}, "state"), ({"faults": 0x100}, "faults"),
                      ({"faults": -1}, "faults"), ({"regime": 128}, "regime"),
                      ({"rejected_total": -1}, "rejected_total"),
                      ({"latency_us": -5}, "latency_us")):  # fmt: skip
        base = {"state": 0, "faults": 0, "regime": 0, "safe": False, "rejected_total": 0,
                "latency_us": 0}  # fmt: skip
        base.update(kw)
        with pytest.raises(EncodeError, match=match):
            codec.encode(ControllerStatus(**base), 0)


@pytest.mark.parametrize("cls,field,enum", [(ControllerRejects, "reason", Reject),
                                            (EmulatorFaults, "kind", FaultKind)])  # fmt: skip
def test_round_robin_counts_roundtrip_and_saturation(cls, field, enum):
    for v in enum:
        for count in (0, 1, 2**32 - 1):
            out, _ = roundtrip(cls(v, count, v % 16))
            assert getattr(out, field) is v and out.count == count
    out, _ = roundtrip(cls(min(enum), 2**40))
    assert out.count == 2**32 - 1
    with pytest.raises(EncodeError, match=field):
        codec.encode(cls(0, 1), 0)
    with pytest.raises(EncodeError, match=field):
        codec.encode(cls(max(enum) + 1, 1), 0)
    with pytest.raises(EncodeError, match="count"):
        codec.encode(cls(min(enum), -1), 0)


def test_emulator_status_roundtrip_and_saturation():
    for state in EmuState:
        for flags in range(8):
            out, _ = roundtrip(EmulatorStatus(state, flags, flags * 1000, flags * 10, flags))
            assert out.state is state and out.flags == flags and isinstance(out.flags, EmuFlag)
            assert (out.missed_periods, out.lateness_max_us) == (flags * 1000, flags * 10)
    out, _ = roundtrip(EmulatorStatus(EmuState.RUNNING, EmuFlag.SILENT, 2**24 - 1, 65535))
    assert (out.missed_periods, out.lateness_max_us) == (2**24 - 1, 65535)
    out, _ = roundtrip(EmulatorStatus(EmuState.RUNNING, 0, 2**24, 10**6))
    assert (out.missed_periods, out.lateness_max_us) == (2**24 - 1, 65535)
    with pytest.raises(EncodeError, match="flags"):
        codec.encode(EmulatorStatus(EmuState.RUNNING, 16, 0, 0), 0)
    with pytest.raises(EncodeError, match="state"):
        codec.encode(EmulatorStatus(5, 0, 0, 0), 0)
    with pytest.raises(EncodeError, match="missed_periods"):
        codec.encode(EmulatorStatus(1, 0, -1, 0), 0)


def test_emulator_debug_roundtrip():
    for xi, u in [(0.0, 0.0), (-0.0, -0.0), (0.5, 1.0), (-0.4999, -1.0), (0.3, 0.123),
                  (1e6, codec.APPLIED_FORCE_MAX), (-1e6, codec.APPLIED_FORCE_MIN)]:  # fmt: skip
        out, _ = roundtrip(EmulatorDebug(xi, u, 7))
        assert out.xi == f32(xi) and math.copysign(1, out.xi) == math.copysign(1, xi)
        assert abs(out.applied_force - u) <= A_LSB / 2 + 1e-12
    out, _ = roundtrip(EmulatorDebug(0.25, -0.999))
    assert out.applied_force == -0.999
    with pytest.raises(EncodeError, match="applied_force"):
        codec.encode(EmulatorDebug(0.0, 525.0), 0)
    with pytest.raises(EncodeError, match="xi"):
        codec.encode(EmulatorDebug(math.nan, 0.0), 0)
    with pytest.raises(EncodeError, match="xi"):
        codec.encode(EmulatorDebug(2e6, 0.0), 0)


def test_encode_argument_errors():
    with pytest.raises(ValueError, match="node id"):
        codec.encode(Encoder(0.0, 0.0), 64)
    with pytest.raises(ValueError, match="node id"):
        codec.encode(Encoder(0.0, 0.0), -1)
    with pytest.raises(TypeError, match="not an otsm-rt frame"):
        codec.encode(object(), 0)  # type: ignore[arg-type]


def test_every_node_gets_its_own_id_and_crc():
    f = Encoder(0.5, -0.25, 0, 3)
    datas = set()
    for node in range(64):
        m = codec.encode(f, node)
        assert m.arbitration_id == (node << 5) | 2
        datas.add(bytes(m.data))
        # the frame under another node's id fails the CRC (the data id binds the id)
        other = can.Message(arbitration_id=((node ^ 1) << 5) | 2, is_extended_id=False,
                            data=m.data)  # fmt: skip
        with pytest.raises(DecodeError) as ei:
            codec.decode(other)
        assert ei.value.reason is Reject.BAD_CRC
    assert len(datas) > 1


# ------------------------------------------------------------------------------------------------
# Decode rejections


def valid_msg(frame=None, node=1) -> can.Message:
    return codec.encode(frame or Encoder(0.5, -0.25, 0, 3), node)


def sealed(aid: int, payload: bytes) -> can.Message:
    """A frame with arbitrary bytes 1..7 and a correct CRC (to reach the field checks)."""
    data = e2e.apply_crc(bytearray(b"\x00" + payload), aid)
    return can.Message(arbitration_id=aid, is_extended_id=False, data=data)


def rejected(msg) -> DecodeError:
    with pytest.raises(DecodeError) as ei:
        codec.decode(msg)
    assert isinstance(ei.value.detail, str) and ei.value.detail
    assert str(ei.value).startswith(ei.value.reason.name + ": ")
    return ei.value


def test_decode_rejects_frame_kinds():
    m = valid_msg()
    m.is_error_frame = True
    assert rejected(m).reason is Reject.ERROR_FRAME
    m = valid_msg()
    m.is_extended_id = True
    err = rejected(m)
    assert err.reason is Reject.EXTENDED_ID and "0x00000022" in err.detail
    m = can.Message(arbitration_id=0x22, is_extended_id=False, is_remote_frame=True, dlc=8)
    err = rejected(m)
    assert err.reason is Reject.REMOTE_FRAME and "0x022" in err.detail
    m = valid_msg()
    m.is_fd = True
    err = rejected(m)
    assert err.reason is Reject.WRONG_DLC and "FD" in err.detail


def test_decode_rejects_unknown_ids():
    for aid in (0x000, 0x005, 0x01F, 0x7FF, 0x3E7, 0x800, -1):
        m = can.Message(arbitration_id=aid, is_extended_id=False, data=bytes(8))
        err = rejected(m)
        assert err.reason is Reject.UNKNOWN_ID
        assert f"0x{aid:03X}" in err.detail or f"0x{aid:X}" in err.detail


def test_decode_rejects_wrong_dlc():
    good = valid_msg()
    for n in (0, 1, 7):
        m = can.Message(arbitration_id=good.arbitration_id, is_extended_id=False,
                        data=good.data[:n])  # fmt: skip
        err = rejected(m)
        assert err.reason is Reject.WRONG_DLC and "0x022" in err.detail
    # dlc and data length disagree (python-can allows it without check=True)
    m = can.Message(arbitration_id=0x22, is_extended_id=False, data=good.data, dlc=7)
    assert rejected(m).reason is Reject.WRONG_DLC
    m = can.Message(arbitration_id=0x22, is_extended_id=False, data=good.data + b"\x00", dlc=8)
    assert rejected(m).reason is Reject.WRONG_DLC


def test_decode_rejects_bad_crc_naming_the_frame():
    good = valid_msg()
    for i in range(8):
        for bit in range(8):
            data = bytearray(good.data)
            data[i] ^= 1 << bit
            err = rejected(can.Message(arbitration_id=0x22, is_extended_id=False, data=data))
            assert err.reason is Reject.BAD_CRC
            assert "0x022" in err.detail and "Encoder" in err.detail and "node 1" in err.detail


def test_decode_rejects_non_finite_and_out_of_range_floats():
    aid_f = codec.frame_id(1, MsgType.FORCE_COMMAND)
    aid_d = codec.frame_id(1, MsgType.EMULATOR_DEBUG)
    for bits, reason in ((0x7FC00000, Reject.NOT_FINITE), (0x7F800000, Reject.NOT_FINITE),
                         (0xFF800000, Reject.NOT_FINITE), (0x7F800001, Reject.NOT_FINITE),
                         (struct.unpack("<I", struct.pack("<f", 2e6))[0], Reject.OUT_OF_RANGE),
                         (struct.unpack("<I", struct.pack("<f", -3e38))[0], Reject.OUT_OF_RANGE),
                         ):  # fmt: skip
        err = rejected(sealed(aid_f, b"\x00" + struct.pack("<I", bits) + b"\x00\x00"))
        assert err.reason is reason and "0x023" in err.detail and "force" in err.detail
        err = rejected(sealed(aid_d, b"\x00\x00\x00" + struct.pack("<I", bits)))
        assert err.reason is reason and "0x02B" in err.detail and "xi" in err.detail


@pytest.mark.parametrize(
    "msg_type,payload,what",
    [
        (MsgType.FORCE_COMMAND, b"\x00" + bytes(4) + b"\x04\x00", "reserved"),
        (MsgType.FORCE_COMMAND, b"\x00" + bytes(4) + b"\x00\x80", "reserved"),
        (MsgType.SETPOINT, b"\x10" + bytes(6), "reserved"),
        (MsgType.CONTROL, b"\x00\x05\x01" + bytes(4), "command"),
        (MsgType.CONTROL, b"\x00\x01\x00" + bytes(4), "target"),
        (MsgType.CONTROL, b"\x00\x01\x04" + bytes(4), "target"),
        (MsgType.CONTROL, b"\x00\x01\x03\x00\x00\x00\x01", "reserved"),
        (MsgType.CONTROL, b"\x80\x01\x03" + bytes(4), "reserved"),
        (MsgType.CONTROLLER_STATUS, b"\x50" + bytes(6), "state"),
        (MsgType.CONTROLLER_STATUS, b"\x60" + bytes(6), "state"),  # faults: every bit defined
        (MsgType.CONTROLLER_REJECTS, b"\x00\x00" + bytes(5), "reason"),
        (MsgType.CONTROLLER_REJECTS, b"\x00\x0c" + bytes(5), "reason"),
        (MsgType.CONTROLLER_REJECTS, b"\x00\x01\x01" + bytes(4), "reserved"),
        (MsgType.CONTROLLER_REJECTS, b"\x20\x01" + bytes(5), "reserved"),
        (MsgType.EMULATOR_STATUS, b"\x50" + bytes(6), "state"),
        (MsgType.EMULATOR_STATUS, b"\x00\x10" + bytes(5), "flags"),
        (MsgType.EMULATOR_FAULTS, b"\x00\x08" + bytes(5), "kind"),
        (MsgType.EMULATOR_FAULTS, b"\x00\x00" + bytes(5), "kind"),
        (MsgType.EMULATOR_FAULTS, b"\x00\x01\x80" + bytes(4), "reserved"),
    ],
)
def test_decode_rejects_out_of_range_fields(msg_type, payload, what):
    aid = codec.frame_id(3, msg_type)
    err = rejected(sealed(aid, payload))
    assert err.reason is Reject.OUT_OF_RANGE
    assert f"0x{aid:03X}" in err.detail and what in err.detail


def test_decode_malformed_objects_raise_decode_error_only():
    class Junk:
        arbitration_id = 0x22
        is_error_frame = False
        is_extended_id = False
        is_remote_frame = False
        is_fd = False
        dlc = 8
        data = "not bytes"

    assert rejected(Junk()).reason is Reject.WRONG_DLC
    assert rejected(None).reason is Reject.WRONG_DLC
    m = can.Message(arbitration_id="0x22", is_extended_id=False, data=bytes(8))
    assert isinstance(rejected(m), DecodeError)


# ------------------------------------------------------------------------------------------------
# The DBC and cantools


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(dbc_path()), strict=True)


def test_dbc_loads_strict_and_describes_node_0(db):
    assert {m.frame_id: m.name for m in db.messages} == {
        int(t): codec.MESSAGE_NAMES[t] for t in MsgType
    }
    assert sorted(n.name for n in db.nodes) == ["Controller", "Drive", "Host"]
    senders = {m.name: m.senders for m in db.messages}
    assert senders["Encoder"] == ["Drive"] and senders["ForceCommand"] == ["Controller"]
    assert senders["Setpoint"] == ["Host"] and senders["Control"] == ["Host"]
    for m in db.messages:
        assert m.length == 8 and not m.is_extended_frame and m.comment
        crc, cnt = m.get_signal_by_name("CRC"), m.get_signal_by_name("AliveCounter")
        assert (crc.start, crc.length, crc.byte_order) == (0, 8, "little_endian")
        assert (cnt.start, cnt.length, cnt.byte_order) == (8, 4, "little_endian")
        names = {s.name for s in m.signals}
        assert names == {"CRC"} | set(codec.SIGNAL_NAMES[codec.FRAME_TYPES[m.frame_id]].values())
        for s in m.signals:
            assert s.byte_order == "little_endian"
            assert s.receivers, f"{m.name}.{s.name} has no receiver"
            if s.name not in ("CRC", "AliveCounter"):
                assert s.comment, f"{m.name}.{s.name} has no comment"
    assert db.dbc.attributes["BusType"].value == "CAN"
    assert db.get_message_by_name("Encoder").cycle_time == 1


def test_dbc_general_comment_documents_ids_crc_and_resolution():
    text = dbc_path().read_text()
    general = next(line for line in text.splitlines() if line.startswith('CM_ "'))
    for needle in ("node_id << 5", "N << 5", "CRC-8-H2F", "0x2F", "bytes 1..7",
                   "DataIDList", "1e-6", "1e-4", "float32", "Resolution"):  # fmt: skip
        assert needle in general, needle


def test_dbc_comment_carries_the_data_id_table():
    """The DBC alone is enough to recompute every CRC: it publishes the whole DID_BASIS."""
    general = next(line for line in dbc_path().read_text().splitlines() if line.startswith('CM_ "'))
    for h, row in enumerate(e2e.DID_BASIS):
        assert f"h={h}: " + " ".join(f"{x:02X}" for x in row) in general


def test_dbc_survives_a_cantools_write_and_reload(db):
    again = cantools.database.load_string(db.as_dbc_string(), database_format="dbc", strict=True)
    for m in db.messages:
        m2 = again.get_message_by_frame_id(m.frame_id)
        assert m2.name == m.name
        for s in m.signals:
            s2 = m2.get_signal_by_name(s.name)
            assert (s2.start, s2.length, s2.is_signed, s2.is_float, s2.scale, s2.offset) == (
                s.start, s.length, s.is_signed, s.is_float, s.scale, s.offset)  # fmt: skip


def test_dbc_value_tables_are_the_enums(db):
    def choices(msg, sig):
        return {int(k): str(v) for k, v in db.get_message_by_name(msg).get_signal_by_name(
            sig).choices.items()}  # fmt: skip

    assert choices("Control", "Command") == {c.value: c.name for c in ControlCmd}
    assert choices("Control", "Target") == {
        t.value: t.name for t in (Target.CONTROLLER, Target.EMULATOR, Target.ALL)
    }
    assert choices("ControllerStatus", "State") == {s.value: s.name for s in State}
    assert choices("ControllerRejects", "Reason") == {r.value: r.name for r in Reject}
    assert choices("EmulatorStatus", "State") == {s.value: s.name for s in EmuState}
    assert choices("EmulatorFaults", "Kind") == {k.value: k.name for k in FaultKind}
    assert choices("ControllerStatus", "Regime")  # documented, see test below


def test_dbc_regime_table_matches_the_regime_module_when_it_has_one(db):
    regimes = pytest.importorskip("otsm_rt.regime")
    regime = getattr(regimes, "Regime", None)
    if regime is None:
        pytest.skip("otsm_rt.regime has no Regime enum yet")
    sig = db.get_message_by_name("ControllerStatus").get_signal_by_name("Regime")
    assert {int(k): str(v) for k, v in sig.choices.items()} == {r.value: r.name for r in regime}
    assert max(r.value for r in regime) <= codec.REGIME_MAX


def test_dbc_ranges_are_the_codec_ranges(db):
    enc = db.get_message_by_name("Encoder")
    for m in (enc, db.get_message_by_name("Setpoint")):
        p, v = m.get_signal_by_name("Position"), m.get_signal_by_name("Velocity")
        assert (p.length, p.is_signed, p.scale) == (codec.POSITION_BITS, True, codec.POSITION_SCALE)
        assert (v.length, v.is_signed, v.scale) == (codec.VELOCITY_BITS, True, codec.VELOCITY_SCALE)
        assert math.isclose(p.minimum, codec.POSITION_MIN, abs_tol=1e-12)
        assert math.isclose(p.maximum, codec.POSITION_MAX, abs_tol=1e-12)
        assert math.isclose(v.minimum, codec.VELOCITY_MIN, abs_tol=1e-12)
        assert math.isclose(v.maximum, codec.VELOCITY_MAX, abs_tol=1e-12)
    force = db.get_message_by_name("ForceCommand").get_signal_by_name("Force")
    xi = db.get_message_by_name("EmulatorDebug").get_signal_by_name("Xi")
    for s in (force, xi):
        assert s.is_float and s.length == 32
        assert (s.minimum, s.maximum) == (-codec.FLOAT_LIMIT, codec.FLOAT_LIMIT)
    a = db.get_message_by_name("EmulatorDebug").get_signal_by_name("AppliedForce")
    assert (a.length, a.scale) == (codec.APPLIED_FORCE_BITS, codec.APPLIED_FORCE_SCALE)
    assert math.isclose(a.maximum, codec.APPLIED_FORCE_MAX, abs_tol=1e-12)
    assert enc.get_signal_by_name("Position").unit == "m"
    assert enc.get_signal_by_name("Velocity").unit == "m/s"
    assert force.unit == "N"


def sample_frames(rng: random.Random):
    """Edge values and random values for every frame type."""
    for i in range(60):
        c = i % 16
        yield Encoder(
            rng.choice(EDGE_POS + [rng.uniform(-134, 134)]),
            rng.choice(EDGE_VEL + [rng.uniform(-52, 52)]),
            rng.randrange(16),
            c,
        )
        yield ForceCommand(
            rng.choice([0.0, -0.0, 1.0, -1.0, 1e6, rng.uniform(-1e3, 1e3)]),
            rng.randrange(16),
            rng.random() < 0.5,
            rng.random() < 0.5,
            c,
        )
        yield Setpoint(rng.uniform(-134, 134), rng.uniform(-52, 52), c)
        yield Control(rng.choice(list(ControlCmd)), rng.choice([1, 2, 3]), c)
        yield ControllerStatus(
            rng.choice(list(State)),
            rng.randrange(128),
            rng.randrange(128),
            rng.random() < 0.5,
            rng.randrange(70000),
            rng.randrange(70000),
            c,
        )
        yield ControllerRejects(rng.choice(list(Reject)), rng.randrange(2**33), c)
        yield EmulatorStatus(
            rng.choice(list(EmuState)),
            rng.randrange(8),
            rng.randrange(2**25),
            rng.randrange(70000),
            c,
        )
        yield EmulatorDebug(
            rng.choice([0.0, -0.0, rng.uniform(-1e6, 1e6), rng.gauss(0, 0.3)]),
            rng.uniform(-524.2, 524.2),
            c,
        )
        yield EmulatorFaults(rng.choice(list(FaultKind)), rng.randrange(2**33), c)


@pytest.mark.parametrize("node", [0, 1, 9, 63])
def test_cantools_decodes_every_encoded_frame_like_the_codec(node):
    cdb = codec.cantools_database(node)
    rng = random.Random(node)
    n = 0
    for frame in sample_frames(rng):
        msg = codec.encode(frame, node)
        ours = codec.decode(msg)
        cm = cdb.get_message_by_frame_id(msg.arbitration_id)
        assert cm.name == codec.MESSAGE_NAMES[frame.msg_type]
        assert check_profile2_crc(bytes(msg.data), cm) is True
        theirs = cm.decode(bytes(msg.data), decode_choices=False)
        raw = cm.decode(bytes(msg.data), decode_choices=False, scaling=False)
        assert theirs["CRC"] == msg.data[0]
        expected = codec.to_signals(ours)
        assert set(theirs) == set(expected) | {"CRC"}
        for sig, value in expected.items():
            got = theirs[sig]
            s = cm.get_signal_by_name(sig)
            if isinstance(value, float) and not s.is_float:
                # same raw integer; cantools multiplies by the float scale (raw * 1e-6), we
                # divide by its exact reciprocal (raw / 1e6): at most one ulp apart
                assert raw[sig] == round(value / s.scale)
                assert abs(got - value) <= math.ulp(value), (sig, got, value)
            else:
                assert got == value, (frame, sig, got, value)
                if isinstance(value, float):
                    assert math.copysign(1, got) == math.copysign(1, value)
        # cantools encoding the same values (with our CRC and counter) gives identical bytes
        sigs = dict(expected)
        sigs["CRC"] = msg.data[0]
        assert cm.encode(sigs, strict=True) == bytes(msg.data)
        # ... also from its own decoded values
        assert cm.encode(theirs, strict=True) == bytes(msg.data)
        n += 1
    assert n == 60 * 9


def test_cantools_encoding_of_original_values_gives_codec_bytes():
    """cantools' rounding is round(value / scale): our encoder uses the same formula."""
    cdb = codec.cantools_database(0)
    rng = random.Random(77)
    for frame in sample_frames(rng):
        if isinstance(frame, ControllerStatus | ControllerRejects | EmulatorStatus |
                      EmulatorFaults):  # fmt: skip
            continue  # saturating fields: cantools (strict) refuses values above the range
        msg = codec.encode(frame, 0)
        cm = cdb.get_message_by_frame_id(msg.arbitration_id)
        sigs = codec.to_signals(frame)
        sigs["CRC"] = msg.data[0]
        assert cm.encode(sigs, strict=False) == bytes(msg.data), frame


def test_cantools_database_for_other_nodes():
    cdb = codec.cantools_database(5)
    assert sorted(m.frame_id for m in cdb.messages) == sorted((5 << 5) | t for t in MsgType)
    with pytest.raises(ValueError):
        codec.cantools_database(64)


def test_cantools_dump_cli_opens_the_dbc():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc_path())],
                         capture_output=True, text=True, check=True)  # fmt: skip
    for name in codec.MESSAGE_NAMES.values():
        assert f"Name:           {name}" in out.stdout


def test_every_dbc_value_table_is_a_codec_enum_or_bit_set(db):
    """Every VAL_ table, bit masks and booleans included, against the codec's definitions: a
    member renamed or added on either side fails here (names and values)."""
    from otsm_rt.codec import DriveStatus, LinkState
    from otsm_rt.regime import Regime
    from plant_emulator.emulator import ENCODER_CLIPPED

    def bits(flag, zero):
        return {0: zero} | {int(b): b.name for b in flag}

    safe = {0: "DRIVING", 1: "SAFE"}
    expected = {
        ("Control", "Command"): {int(c): c.name for c in ControlCmd},
        ("Control", "Target"): {int(t): t.name for t in (Target.CONTROLLER, Target.EMULATOR,
                                                         Target.ALL)},
        ("Encoder", "Status"): bits(DriveStatus, "OK"),
        ("ForceCommand", "Safe"): safe,
        ("ForceCommand", "Fault"): {0: "OK", 1: "FAULT"},
        ("ControllerStatus", "State"): {int(s): s.name for s in State},
        ("ControllerStatus", "Faults"): bits(Fault, "NONE"),
        ("ControllerStatus", "Regime"): {int(r): r.name for r in Regime},
        ("ControllerStatus", "Safe"): safe,
        ("ControllerRejects", "Reason"): {int(r): r.name for r in Reject},
        ("EmulatorStatus", "State"): {int(s): s.name for s in EmuState},
        ("EmulatorStatus", "Flags"): bits(EmuFlag, "NONE"),
        ("EmulatorFaults", "Kind"): {int(k): k.name for k in FaultKind},
        ("ControllerHealth", "FeedbackLink"): {int(s): s.name for s in LinkState},
        ("ControllerHealth", "HostLink"): {int(s): s.name for s in LinkState},
    }
    tables = {(m.name, s.name): {int(k): str(v) for k, v in s.choices.items()}
              for m in db.messages for s in m.signals if s.choices}
    assert tables == expected
    # the emulator's clipped bit and the two command bits it shares with EmuFlag are the
    # DriveStatus bits of the same names
    assert ENCODER_CLIPPED == DriveStatus.CLIPPED
    assert all(int(DriveStatus[f.name]) == int(f) for f in (EmuFlag.COMMAND_TIMEOUT,
                                                            EmuFlag.IGNORING_COMMANDS))
    # a bit-set table names single bits only, and every bit the codec accepts has a name
    assert sum(k for k in tables[("ControllerStatus", "Faults")]) == codec._FAULT_MASK
    assert sum(k for k in tables[("EmulatorStatus", "Flags")]) == codec._EMUFLAG_MASK
    # ... and each boolean is a 1-bit signal
    for msg, sig in (("ForceCommand", "Safe"), ("ForceCommand", "Fault"),
                     ("ControllerStatus", "Safe")):
        assert db.get_message_by_name(msg).get_signal_by_name(sig).length == 1


def test_dbc_crc_and_counter_comments_name_the_e2e_scheme_and_data_ids(db):
    for m in db.messages:
        crc = m.get_signal_by_name("CRC").comment
        cnt = m.get_signal_by_name("AliveCounter").comment
        ids = " ".join(f"{d:02X}" for d in e2e.data_ids(m.frame_id))
        assert f"data ids of id 0x{m.frame_id:03X} for counter 0..15: {ids}" in crc
        assert "CRC-8-H2F" in crc and "bytes 1..7" in crc and "DataIDList[AliveCounter]" in crc
        assert "wraps 15 -> 0" in cnt and "DataIDList[AliveCounter]" in cnt

"""Property tests (hypothesis) and a seeded 100k-frame fuzz run of decode and RxValidator."""

from __future__ import annotations

import importlib.util
import math
import struct
import sys
from pathlib import Path

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt import codec, e2e
from otsm_rt.codec import DecodeError, MsgType, Reject
from otsm_rt.validate import RxValidator

ROOT = Path(__file__).resolve().parent.parent


def _load_fuzzer():
    """benchmarks/fuzz_codec.py is the one fuzzer implementation; the test runs it with 100k frames."""
    name = "otsm_bench_fuzz_codec"
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / "fuzz_codec.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up here
    spec.loader.exec_module(mod)
    return mod


fuzz = _load_fuzzer()
crc_reference = fuzz.crc_reference

ids = st.one_of(
    st.integers(0, 0x7FF),
    st.builds(lambda n, t: (n << 5) | t, st.integers(0, 63), st.sampled_from(list(MsgType))),
    st.integers(0, 0x1FFFFFFF),
    st.integers(-(2**40), 2**40),
)
messages = st.builds(
    lambda aid, ext, remote, error, fd, data, dlc: can.Message(
        arbitration_id=aid, is_extended_id=ext, is_remote_frame=remote, is_error_frame=error,
        is_fd=fd, data=data, dlc=dlc if dlc is not None else len(data)),
    ids,
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.one_of(st.binary(min_size=8, max_size=8), st.binary(max_size=64)),
    st.one_of(st.none(), st.integers(-1, 70)),
)  # fmt: skip


def _accepted_frame_is_sound(msg: can.Message, frame) -> None:
    assert not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd)
    assert msg.dlc == 8 and len(msg.data) == 8
    node, t = codec.split_id(msg.arbitration_id)
    assert t is frame.msg_type
    assert msg.data[0] == crc_reference(msg.arbitration_id, bytes(msg.data))
    assert codec.encode(frame, node).data == msg.data


@settings(database=None, max_examples=1500, deadline=None)
@given(messages)
def test_decode_raises_only_decode_error(msg):
    try:
        frame = codec.decode(msg)
    except DecodeError as exc:
        assert isinstance(exc.reason, Reject)
        assert isinstance(exc.detail, str) and exc.detail
        return
    _accepted_frame_is_sound(msg, frame)


@settings(database=None, max_examples=1500, deadline=None)
@given(st.lists(messages, min_size=1, max_size=8), st.integers(0, 63))
def test_validator_never_raises_and_counts_everything(msgs, node):
    v = RxValidator(node, list(MsgType))
    for m in msgs:
        frame = v.check(m)
        if frame is not None:
            _accepted_frame_is_sound(m, frame)
            assert m.arbitration_id >> 5 == node
    assert v.accepted + v.total_rejected == len(msgs)
    assert sum(v.counts) == v.total_rejected


@st.composite
def sealed_payloads(draw):
    """Arbitrary bytes 1..7 under a defined id, with a correct CRC: reaches the field checks."""
    aid = draw(st.builds(lambda n, t: (n << 5) | t, st.integers(0, 63),
                         st.sampled_from(list(MsgType))))  # fmt: skip
    data = bytearray(b"\x00" + draw(st.binary(min_size=7, max_size=7)))
    e2e.apply_crc(data, aid)
    return can.Message(arbitration_id=aid, is_extended_id=False, data=data)


@settings(database=None, max_examples=3000, deadline=None)
@given(sealed_payloads())
def test_any_sealed_payload_decodes_canonically_or_is_out_of_range(msg):
    try:
        frame = codec.decode(msg)
    except DecodeError as exc:
        assert exc.reason in (Reject.OUT_OF_RANGE, Reject.NOT_FINITE)
        assert f"0x{msg.arbitration_id:03X}" in exc.detail
        return
    _accepted_frame_is_sound(msg, frame)
    for name in ("position", "velocity", "force", "xi", "applied_force"):
        if hasattr(frame, name):
            assert math.isfinite(getattr(frame, name))


finite = st.floats(allow_nan=False, allow_infinity=False)


@st.composite
def valid_frames(draw):
    c = draw(st.integers(0, 15))
    t = draw(st.sampled_from(list(MsgType)))
    pos = st.floats(codec.POSITION_MIN, codec.POSITION_MAX)
    vel = st.floats(codec.VELOCITY_MIN, codec.VELOCITY_MAX)
    flt = st.floats(-codec.FLOAT_LIMIT, codec.FLOAT_LIMIT)
    cnt = st.integers(0, 2**40)
    if t is MsgType.ENCODER:
        return codec.Encoder(draw(pos), draw(vel), draw(st.integers(0, 15)), c)
    if t is MsgType.FORCE_COMMAND:
        return codec.ForceCommand(draw(flt), draw(st.integers(0, 15)), draw(st.booleans()),
                                  draw(st.booleans()), c)  # fmt: skip
    if t is MsgType.SETPOINT:
        return codec.Setpoint(draw(pos), draw(vel), c)
    if t is MsgType.CONTROL:
        return codec.Control(draw(st.sampled_from(list(codec.ControlCmd))),
                             draw(st.sampled_from([1, 2, 3])), c)  # fmt: skip
    if t is MsgType.CONTROLLER_STATUS:
        return codec.ControllerStatus(draw(st.sampled_from(list(codec.State))),
                                      draw(st.integers(0, 127)), draw(st.integers(0, 127)),
                                      draw(st.booleans()), draw(cnt), draw(cnt), c)  # fmt: skip
    if t is MsgType.CONTROLLER_REJECTS:
        return codec.ControllerRejects(draw(st.sampled_from(list(Reject))), draw(cnt), c)
    if t is MsgType.EMULATOR_STATUS:
        return codec.EmulatorStatus(draw(st.sampled_from(list(codec.EmuState))),
                                    draw(st.integers(0, 7)), draw(cnt), draw(cnt), c)  # fmt: skip
    if t is MsgType.EMULATOR_DEBUG:
        return codec.EmulatorDebug(draw(flt), draw(st.floats(codec.APPLIED_FORCE_MIN,
                                                             codec.APPLIED_FORCE_MAX)), c)  # fmt: skip
    return codec.EmulatorFaults(draw(st.sampled_from(list(codec.FaultKind))), draw(cnt), c)


@settings(database=None, max_examples=2000, deadline=None)
@given(valid_frames(), st.integers(0, 63))
def test_valid_frames_roundtrip_within_one_half_lsb(frame, node):
    msg = codec.encode(frame, node)
    out = codec.decode(msg)
    assert codec.encode(out, node).data == msg.data
    assert out.counter == frame.counter
    half = {"position": 0.5e-6, "velocity": 0.5e-4, "applied_force": 0.5e-3}
    for name, value in codec.to_signals(frame).items():
        field = next(f for f, s in codec.SIGNAL_NAMES[type(frame)].items() if s == name)
        got = getattr(out, field)
        if field in half:
            assert abs(got - value) <= half[field] * (1 + 1e-9)
        elif field in ("force", "xi"):
            assert got == struct.unpack("<f", struct.pack("<f", value))[0]  # float32 rounding
            assert math.copysign(1.0, got) == math.copysign(1.0, value)
        elif field in ("rejected_total", "latency_us", "lateness_max_us"):
            assert got == min(value, 65535)
        elif field == "missed_periods":
            assert got == min(value, 2**24 - 1)
        elif field == "count":
            assert got == min(value, 2**32 - 1)
        else:
            assert got == value


@settings(database=None, max_examples=2000, deadline=None)
@given(valid_frames(), st.integers(0, 63), st.sets(st.integers(0, 63), min_size=1, max_size=3))
def test_one_to_three_bit_errors_are_never_accepted(frame, node, bits):
    msg = codec.encode(frame, node)
    for b in bits:
        msg.data[b >> 3] ^= 1 << (b & 7)
    try:
        codec.decode(msg)
    except DecodeError as exc:
        assert exc.reason is Reject.BAD_CRC
    else:
        raise AssertionError(f"{len(bits)}-bit error {sorted(bits)} accepted: {frame}")
    v = RxValidator(node, list(MsgType))
    assert v.check(msg) is None and v.last_reason is Reject.BAD_CRC


def test_seeded_fuzz_100k_frames_no_crash_no_bad_crc_acceptance():
    res = fuzz.run(100_000, seed=20240611)
    assert res.violations == []
    assert res.frames == 100_000
    # the mix really exercised every path
    assert set(res.by_category) == {"random", "random_bytes", "bitflip_1_3", "corrupt_heavy",
                                    "sealed_random", "bad_flag", "valid"}  # fmt: skip
    assert res.low_weight_corruptions > 15_000
    for reason in ("BAD_CRC", "UNKNOWN_ID", "WRONG_DLC", "EXTENDED_ID", "REMOTE_FRAME",
                   "ERROR_FRAME", "OUT_OF_RANGE"):  # fmt: skip
        assert res.by_reason[reason] > 0, reason
    assert res.decode_accepted > 10_000 and res.validator_accepted > 0

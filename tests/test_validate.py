"""RxValidator (otsm_rt/validate.py): reason-coded rejection and profile-2 counter tracking."""

from __future__ import annotations

import can
import pytest

from otsm_rt import codec, e2e
from otsm_rt.codec import Control, ControlCmd, Encoder, ForceCommand, MsgType, Reject, Setpoint
from otsm_rt.validate import RxValidator

NODE = 4


def enc(counter: int, node: int = NODE, position: float = 0.25) -> can.Message:
    return codec.encode(Encoder(position, -0.5, 0, counter), node)


def make(max_delta: int = 3, accept=(MsgType.ENCODER, MsgType.SETPOINT, MsgType.CONTROL)):
    return RxValidator(NODE, accept, max_delta=max_delta)


def accepted_counters(v: RxValidator, counters, **kw) -> list[int | None]:
    """Feed Encoder frames with these counters; the counter of each accepted frame, else None."""
    out = []
    for c in counters:
        f = v.check(enc(c, **kw))
        out.append(None if f is None else f.counter)
    return out


def assert_counts(v: RxValidator, **expected: int) -> None:
    want = [0] * len(v.counts)
    for name, n in expected.items():
        want[Reject[name]] = n
    assert v.counts == want
    assert v.total_rejected == sum(expected.values())


def test_in_sequence_frames_are_accepted_and_wrap_15_to_0():
    v = make()
    seq = [(5 + i) % 16 for i in range(40)]  # first frame at 5: anything is fresh
    assert accepted_counters(v, seq) == seq
    assert v.accepted == 40 and v.lost_frames == 0
    assert_counts(v)
    assert v.last_reason is None and v.last_detail == ""


def test_decoded_frame_is_returned():
    v = make()
    f = v.check(enc(0, position=-1e-5))
    assert isinstance(f, Encoder) and f.position == -1e-5 and f.velocity == -0.5


def test_single_lost_frame_is_accepted_and_counted():
    v = make()
    assert accepted_counters(v, [14, 15, 1, 2]) == [14, 15, 1, 2]  # 0 lost across the wrap
    assert v.lost_frames == 1
    assert_counts(v)


def test_multiple_lost_frames_up_to_max_delta():
    v = make(max_delta=3)
    assert accepted_counters(v, [0, 3, 4, 7]) == [0, 3, 4, 7]
    assert v.lost_frames == 4
    assert_counts(v)
    v = make(max_delta=15)
    assert accepted_counters(v, [0, 15, 13]) == [0, 15, 13]  # deltas 15 and 14
    assert v.lost_frames == 14 + 13


def test_repeated_frame_is_rejected_and_keeps_the_reference():
    v = make()
    assert accepted_counters(v, [7, 7, 7, 8]) == [7, None, None, 8]
    assert_counts(v, REPEATED=2)
    assert v.lost_frames == 0
    assert v.last_reason is Reject.REPEATED
    assert f"0x{codec.frame_id(NODE, MsgType.ENCODER):03X}" in v.last_detail
    assert "repeated" in v.last_detail


def test_wrong_sequence_is_rejected_then_resyncs_on_the_next_frame():
    v = make(max_delta=3)
    # 2 -> 7 is delta 5 > 3: rejected; 7 becomes the reference, 8 follows it
    assert accepted_counters(v, [1, 2, 7, 8, 9]) == [1, 2, None, 8, 9]
    assert_counts(v, WRONG_SEQUENCE=1)
    assert v.lost_frames == 0
    assert "delta 5 > 3" in v.last_detail and "0x082" in v.last_detail
    assert v.last_reason is Reject.WRONG_SEQUENCE


def test_burst_loss_costs_exactly_one_frame_not_forever():
    v = make(max_delta=3)
    accepted_counters(v, range(10))
    # a burst of 20 lost frames: the stream continues at 30 % 16 = 14
    after = [(30 + i) % 16 for i in range(20)]
    got = accepted_counters(v, after)
    assert got[0] is None and got[1:] == after[1:]
    assert_counts(v, WRONG_SEQUENCE=1)


def test_garbage_counters_keep_failing():
    v = make(max_delta=1)
    got = accepted_counters(v, [0, 8, 0, 8, 0, 8])
    assert got == [0, None, None, None, None, None]
    assert_counts(v, WRONG_SEQUENCE=5)


def test_max_delta_one_rejects_any_loss():
    v = make(max_delta=1)
    assert accepted_counters(v, [3, 4, 6, 7]) == [3, 4, None, 7]
    assert_counts(v, WRONG_SEQUENCE=1)
    assert v.lost_frames == 0


def test_reset_sequence_accepts_the_next_counter_as_fresh():
    v = make()
    accepted_counters(v, [0, 1, 2])
    v.reset_sequence()
    assert accepted_counters(v, [9, 10]) == [9, 10]  # delta 7 would be WRONG_SEQUENCE
    v.reset_sequence(MsgType.ENCODER)
    assert accepted_counters(v, [2]) == [2]
    v.reset_sequence(MsgType.SETPOINT)  # another type: Encoder's reference untouched
    assert accepted_counters(v, [2, 8]) == [None, None]
    assert_counts(v, REPEATED=1, WRONG_SEQUENCE=1)
    assert v.lost_frames == 0
    with pytest.raises(ValueError, match="FORCE_COMMAND"):
        v.reset_sequence(MsgType.FORCE_COMMAND)


def test_sequence_is_tracked_per_message_id():
    v = make()
    sp = [codec.encode(Setpoint(0.1 * i, 0.0, i), NODE) for i in range(3)]
    ctl = codec.encode(Control(ControlCmd.ENABLE, counter=9), NODE)
    assert v.check(enc(5)) is not None
    assert v.check(sp[0]) is not None  # own reference: fresh
    assert v.check(enc(6)) is not None
    assert v.check(ctl) is not None
    assert v.check(sp[1]) is not None and v.check(sp[2]) is not None
    assert v.check(enc(7)) is not None
    assert_counts(v)
    assert v.accepted == 7


def test_bad_crc_is_rejected_and_does_not_move_the_reference():
    v = make()
    assert v.check(enc(0)) is not None
    bad = enc(1)
    bad.data[3] ^= 0x10
    assert v.check(bad) is None
    assert v.last_reason is Reject.BAD_CRC and "0x082" in v.last_detail
    assert v.check(enc(2)) is not None  # judged against 0: one frame lost
    assert v.lost_frames == 1
    assert_counts(v, BAD_CRC=1)


def test_bad_crc_frame_is_never_accepted_even_when_in_sequence():
    v = make()
    for c in range(32):
        m = enc(c % 16)
        m.data[0] ^= 0xFF
        assert v.check(m) is None
    assert_counts(v, BAD_CRC=32)
    assert v.accepted == 0


def test_wrong_node_and_unaccepted_types():
    v = make()
    assert v.check(enc(0, node=NODE + 1)) is None
    assert v.last_reason is Reject.WRONG_NODE and "node 5" in v.last_detail
    # a type of this node that this validator does not accept
    assert v.check(codec.encode(ForceCommand(1.0, 0), NODE)) is None
    assert v.last_reason is Reject.UNKNOWN_ID and "FORCE_COMMAND" in v.last_detail
    # an undefined type
    assert v.check(can.Message(arbitration_id=(NODE << 5) | 0x1F, is_extended_id=False,
                               data=bytes(8))) is None  # fmt: skip
    assert v.last_reason is Reject.UNKNOWN_ID and "0x09F" in v.last_detail
    # a wrong-node frame with a bad CRC is about the node, not the CRC
    m = enc(0, node=7)
    m.data[0] ^= 1
    assert v.check(m) is None and v.last_reason is Reject.WRONG_NODE
    assert_counts(v, WRONG_NODE=2, UNKNOWN_ID=2)
    # none of that touched the sequence: a fresh frame is still fresh
    assert v.check(enc(11)) is not None


def test_frame_kind_rejections():
    v = make()
    m = enc(0)
    m.is_extended_id = True
    assert v.check(m) is None and v.last_reason is Reject.EXTENDED_ID
    m = can.Message(arbitration_id=0x082, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert v.check(m) is None and v.last_reason is Reject.REMOTE_FRAME
    m = can.Message(arbitration_id=0x20000004, is_error_frame=True)
    assert v.check(m) is None and v.last_reason is Reject.ERROR_FRAME
    m = can.Message(arbitration_id=0x082, is_extended_id=False, data=bytes(7))
    assert v.check(m) is None and v.last_reason is Reject.WRONG_DLC
    m = enc(0)
    m.is_fd = True
    assert v.check(m) is None and v.last_reason is Reject.WRONG_DLC
    assert_counts(v, EXTENDED_ID=1, REMOTE_FRAME=1, ERROR_FRAME=1, WRONG_DLC=2)
    assert v.check(enc(0)) is not None


def test_field_rejections_reach_the_counts():
    v = RxValidator(NODE, [MsgType.FORCE_COMMAND, MsgType.CONTROL])
    aid = codec.frame_id(NODE, MsgType.FORCE_COMMAND)
    nan = e2e.apply_crc(bytearray(b"\x00\x00\x00\x00\xc0\x7f\x00\x00"), aid)
    assert v.check(can.Message(arbitration_id=aid, is_extended_id=False, data=nan)) is None
    assert v.last_reason is Reject.NOT_FINITE
    aid = codec.frame_id(NODE, MsgType.CONTROL)
    bad = e2e.apply_crc(bytearray(b"\x00\x00\x09\x01\x00\x00\x00\x00"), aid)
    assert v.check(can.Message(arbitration_id=aid, is_extended_id=False, data=bad)) is None
    assert v.last_reason is Reject.OUT_OF_RANGE
    assert_counts(v, NOT_FINITE=1, OUT_OF_RANGE=1)
    assert v.counts_by_reason() == {"NOT_FINITE": 1, "OUT_OF_RANGE": 1}


def test_never_raises_on_junk_objects():
    v = make()
    for junk in (None, 42, "frame", object(), can.Message(arbitration_id=None),
                 can.Message(arbitration_id=0x082, is_extended_id=False, data=None, dlc=8)):  # fmt: skip
        assert v.check(junk) is None
    assert v.total_rejected == 6
    assert sum(v.counts) == 6
    assert v.check(enc(0)) is not None


def test_constructor_validation():
    with pytest.raises(ValueError, match="node id"):
        RxValidator(64, [MsgType.ENCODER])
    with pytest.raises(ValueError, match="max_delta"):
        RxValidator(0, [MsgType.ENCODER], max_delta=0)
    with pytest.raises(ValueError, match="max_delta"):
        RxValidator(0, [MsgType.ENCODER], max_delta=16)
    with pytest.raises(ValueError):
        RxValidator(0, [5])
    with pytest.raises(ValueError, match="no message types"):
        RxValidator(0, [])
    v = RxValidator(0, [2, MsgType.ENCODER, MsgType.CONTROL])
    assert v.accept == (MsgType.ENCODER, MsgType.CONTROL)
    assert len(v.counts) == max(Reject) + 1

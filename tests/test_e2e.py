"""E2E profile-2 CRC, data ids and alive counter (otsm_rt/e2e.py)."""

from __future__ import annotations

import itertools
import random

import crccheck
import pytest
from cantools.autosar import check_profile2_crc, compute_profile2_crc

from otsm_rt import codec, e2e

VALID_IDS = [(n << 5) | t for n in range(codec.NODE_MAX + 1) for t in codec.MsgType]


def crc8_bitwise(data: bytes) -> int:
    """Reference CRC-8-H2F, bit by bit (no table), independent of the module under test."""
    crc = 0xFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def random_payload(rng: random.Random) -> bytearray:
    return bytearray(rng.getrandbits(8) for _ in range(8))


def test_crc8_h2f_check_value_and_table():
    # The catalogue check value of CRC-8/AUTOSAR (CRC-8-H2F)
    assert e2e.crc8_h2f(b"123456789") == 0xDF
    assert crc8_bitwise(b"123456789") == 0xDF
    assert crccheck.crc.Crc8Autosar().calc(b"123456789") == 0xDF
    rng = random.Random(1)
    for n in range(0, 40):
        data = bytes(rng.getrandbits(8) for _ in range(n))
        assert e2e.crc8_h2f(data) == crc8_bitwise(data)


def test_crc_word_matches_plain_crc_over_bytes_1_to_7_plus_data_id():
    rng = random.Random(2)
    for _ in range(5000):
        p = random_payload(rng)
        did = rng.getrandbits(8)
        w = int.from_bytes(p[1:], "little")
        assert e2e.crc_word(w, did) == crc8_bitwise(bytes(p[1:]) + bytes([did]))


def test_crc_agrees_with_cantools_profile2_for_every_id_and_counter():
    rng = random.Random(3)
    for aid in VALID_IDS:
        for counter in range(16):
            p = random_payload(rng)
            p[1] = (p[1] & 0xF0) | counter
            did = e2e.data_id(aid, counter)
            ours = e2e.compute_crc(p, aid)
            assert ours == compute_profile2_crc(bytes(p), did)
            e2e.apply_crc(p, aid)
            assert p[0] == ours
            assert check_profile2_crc(bytes(p), did) is True
            assert e2e.check_crc(p, aid)


def test_crc_agrees_with_cantools_messages_built_from_the_dbc():
    """cantools' Message-based API reads data_ids[counter] itself: same CRC byte for byte."""
    rng = random.Random(4)
    for node in (0, 1, 7, 8, 42, 63):
        db = codec.cantools_database(node)
        for m in db.messages:
            assert m.autosar.e2e.data_ids == e2e.data_ids(m.frame_id)
            for _ in range(32):
                p = random_payload(rng)
                assert compute_profile2_crc(bytes(p), m) == e2e.compute_crc(p, m.frame_id)
                e2e.apply_crc(p, m.frame_id)
                assert check_profile2_crc(bytes(p), m) is True
                p[0] ^= 0x01
                assert check_profile2_crc(bytes(p), m) is False
                assert not e2e.check_crc(p, m.frame_id)


def test_data_ids_distinct_within_a_node_octet_for_every_counter():
    types = list(codec.MsgType)
    for octet in range(8):
        for counter in range(16):
            ids = [((octet * 8 + n) << 5) | t for n in range(8) for t in types]
            dids = [e2e.data_id(a, counter) for a in ids]
            assert len(set(dids)) == len(dids)


def test_data_id_list_changes_with_the_counter_and_collisions_are_not_permanent():
    lists = {aid: e2e.data_ids(aid) for aid in VALID_IDS}
    for dl in lists.values():
        assert len(dl) == 16
        assert len(set(dl)) == 16  # G[h] is injective: every counter has its own data id
    for a, b in itertools.combinations(VALID_IDS, 2):
        shared = sum(x == y for x, y in zip(lists[a], lists[b], strict=True))
        assert shared <= 1, (hex(a), hex(b), shared)


def _syndrome_free(aid: int, w: int) -> bool:
    """True if the 64-bit frame word w (byte 0 = CRC) passes the check."""
    return e2e.crc_word(w >> 8, e2e.data_id(aid, (w >> 8) & 0x0F)) == w & 0xFF


@pytest.mark.parametrize("top_bits", range(8))
def test_every_error_of_up_to_three_bits_is_detected(top_bits):
    """Hamming distance 4 including the counter nibble (which also changes the data id).

    CRC and data id are affine in the frame bits (the data id is linear in the counter bits), so
    whether an error pattern is detected does not depend on the payload, the low 8 id bits or
    the counter: one valid frame per value of the top 3 id bits covers every case. Checked
    exhaustively for all 1-, 2- and 3-bit patterns over the 64 bits; a few random frames on
    top to back that argument with data.
    """
    rng = random.Random(100 + top_bits)
    aid = (top_bits << 8) | 0x22
    masks1 = [1 << i for i in range(64)]
    for trial in range(3):
        p = random_payload(rng)
        e2e.apply_crc(p, aid)
        w = int.from_bytes(p, "little")
        assert _syndrome_free(aid, w)
        patterns = itertools.chain(
            masks1,
            (a | b for a, b in itertools.combinations(masks1, 2)),
            (a | b | c for a, b, c in itertools.combinations(masks1, 3)) if trial == 0 else (),
        )
        for m in patterns:
            assert not _syndrome_free(aid, w ^ m), f"id 0x{aid:03X}: error 0x{m:016X} undetected"


def test_data_id_and_payload_argument_errors():
    with pytest.raises(ValueError, match="11-bit"):
        e2e.data_id(0x800, 0)
    with pytest.raises(ValueError, match="0..15"):
        e2e.data_id(0x22, 16)
    with pytest.raises(ValueError, match="8 bytes"):
        e2e.compute_crc(b"\x00" * 7, 0x22)
    with pytest.raises(ValueError, match="8 bytes"):
        e2e.check_crc(b"\x00" * 9, 0x22)


def test_alive_counter_wraps_15_to_0():
    c = e2e.AliveCounter()
    seq = [c.next() for _ in range(40)]
    assert seq == [i % 16 for i in range(40)]
    c = e2e.AliveCounter(14)
    assert c.peek == 14
    assert [c.next(), c.next(), c.next()] == [14, 15, 0]
    c.reset(5)
    assert c.next() == 5
    assert codec.AliveCounter is e2e.AliveCounter
    for bad in (-1, 16):
        with pytest.raises(ValueError):
            e2e.AliveCounter(bad)
        with pytest.raises(ValueError):
            c.reset(bad)

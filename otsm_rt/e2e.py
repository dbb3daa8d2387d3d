"""AUTOSAR E2E profile 2 style protection: CRC-8-H2F + 4-bit alive counter + per-counter data id.

Every otsm-rt frame is 8 bytes: byte 0 the CRC, byte 1 bits 0-3 the alive counter. The CRC is
what AUTOSAR E2E profile 2 (and ``cantools.autosar.compute_profile2_crc``) computes:

    CRC-8-H2F (poly 0x2F, init 0xFF, xor-out 0xFF, not reflected; "CRC-8/AUTOSAR")
    over bytes 1..7 of the payload followed by one byte, the data id ``DataIDList[counter]``.

The data id is never sent; it ties a CRC to the arbitration id, so a frame that arrives under the
wrong id (misrouted, a software bug on the sender, a mixed-up node number) fails the CRC even if
its bytes are intact. Profile 2 configures a list of 16 data ids per message, indexed by the
counter; ours is derived from the 11-bit arbitration id so that every tool can recompute it:

    DataIDList[c] = (id & 0xFF) ^ G[id >> 8][c]
    G[h][c]       = XOR of DID_BASIS[h][j] over the bits j (0..3) set in c

``DID_BASIS`` is the published 8 x 4 byte table below. Why a table and why linear in c: the data
id of a frame changes with its counter, so a corrupted counter nibble also changes the data id;
with an arbitrary DataIDList some single-bit errors in the counter are then *undetected* (a
hashed list we tried let ~1e-4 of all single-bit flips through). ``G[h]`` is linear in the
counter bits and was chosen (exhaustive check, see tests/test_e2e.py) so that the code keeps the
Hamming distance 4 of CRC-8-H2F on this 64-bit frame: every error of 1, 2 or 3 bits anywhere in
the 8 bytes is detected, for every id and counter. In addition:

* for one counter value, ids that share their top 3 bits (nodes 8k..8k+7, so in particular all
  message types of one node) have distinct data ids;
* ``G[h] ^ G[h']`` is injective for h != h', so two ids from different node octets share a data
  id at *one* counter value out of 16 at most (a derivation without the counter, or XOR-ing a
  hash of it, would make such a collision permanent).

The hot path (:func:`crc_word`) is table-driven with a 64 Ki-entry two-byte table: four lookups
per frame, no per-byte Python loop.
"""

from __future__ import annotations

from typing import TypeAlias

Buffer: TypeAlias = bytes | bytearray | memoryview

__all__ = [
    "CRC8_H2F_INIT",
    "CRC8_H2F_POLY",
    "CRC8_H2F_XOROUT",
    "CRC8_TABLE",
    "DID_BASIS",
    "PAYLOAD_LENGTH",
    "AliveCounter",
    "apply_crc",
    "check_crc",
    "compute_crc",
    "crc8_h2f",
    "crc_word",
    "data_id",
    "data_ids",
]

CRC8_H2F_POLY = 0x2F
CRC8_H2F_INIT = 0xFF
CRC8_H2F_XOROUT = 0xFF
PAYLOAD_LENGTH = 8  # protected length (bytes 0..7, the CRC itself at byte 0)
COUNTER_MODULO = 16


def _byte_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = ((c << 1) ^ CRC8_H2F_POLY) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table.append(c)
    return tuple(table)


CRC8_TABLE: tuple[int, ...] = _byte_table()

# Two-byte step: state s, then bytes x, y  ->  _T16[((y << 8) | x) ^ s] == T[T[s ^ x] ^ y].
_T16: tuple[int, ...] = tuple(CRC8_TABLE[CRC8_TABLE[x] ^ y] for y in range(256) for x in range(256))


def crc8_h2f(data: Buffer, crc: int = CRC8_H2F_INIT) -> int:
    """Plain CRC-8-H2F (CRC-8/AUTOSAR) of *data*; ``crc8_h2f(b"123456789") == 0xDF``."""
    t = CRC8_TABLE
    for b in bytes(data):
        crc = t[crc ^ b]
    return crc ^ CRC8_H2F_XOROUT


# Rows: the top 3 bits of the 11-bit id (node // 8); columns: images of counter bits 0..3.
DID_BASIS: tuple[tuple[int, int, int, int], ...] = (
    (0xA9, 0xF3, 0xED, 0xBB),
    (0x4B, 0xC5, 0xAC, 0x77),
    (0x3F, 0x35, 0x77, 0x36),
    (0x9C, 0x8E, 0x05, 0xE2),
    (0xF9, 0xBB, 0x53, 0x5C),
    (0xEB, 0xEE, 0xB1, 0xD2),
    (0x5F, 0x74, 0xA3, 0x60),
    (0xE4, 0x95, 0xB2, 0x44),
)


def _counter_pattern(basis: tuple[int, ...]) -> tuple[int, ...]:
    out = []
    for c in range(COUNTER_MODULO):
        v = 0
        for j in range(4):
            if c >> j & 1:
                v ^= basis[j]
        out.append(v)
    return tuple(out)


_G: tuple[tuple[int, ...], ...] = tuple(_counter_pattern(b) for b in DID_BASIS)


def data_id(arbitration_id: int, counter: int) -> int:
    """Profile-2 data id of an 11-bit *arbitration_id* for alive *counter* (see module doc)."""
    if not 0 <= arbitration_id <= 0x7FF:
        raise ValueError(f"arbitration id 0x{arbitration_id:X} is not an 11-bit id")
    if not 0 <= counter < COUNTER_MODULO:
        raise ValueError(f"alive counter {counter} is not in 0..15")
    return (arbitration_id & 0xFF) ^ _G[arbitration_id >> 8][counter]


def data_ids(arbitration_id: int) -> list[int]:
    """The 16-entry DataIDList of *arbitration_id* (what cantools' ``autosar.e2e.data_ids`` takes)."""
    return [data_id(arbitration_id, c) for c in range(COUNTER_MODULO)]


def crc_word(word: int, did: int) -> int:
    """CRC of payload bytes 1..7 given as one little-endian int (``byte1 | byte2 << 8 ...``).

    This is the codec's hot path: four table lookups. ``did`` is the data id for the counter in
    the low nibble of ``word``.
    """
    t = _T16
    s = t[(word & 0xFFFF) ^ 0xFF]
    s = t[((word >> 16) & 0xFFFF) ^ s]
    s = t[((word >> 32) & 0xFFFF) ^ s]
    return t[(((word >> 48) & 0xFF) ^ s) | (did << 8)] ^ CRC8_H2F_XOROUT


def _payload_word(payload: Buffer) -> int:
    b = bytes(payload)
    if len(b) != PAYLOAD_LENGTH:
        raise ValueError(f"E2E payload must be {PAYLOAD_LENGTH} bytes, got {len(b)}")
    return int.from_bytes(b[1:], "little")


def compute_crc(payload: Buffer, arbitration_id: int) -> int:
    """Expected byte 0 of an 8-byte *payload* sent under *arbitration_id* (byte 0 is ignored)."""
    w = _payload_word(payload)
    return crc_word(w, data_id(arbitration_id, w & 0x0F))


def check_crc(payload: Buffer, arbitration_id: int) -> bool:
    """True if byte 0 of *payload* is the right CRC for *arbitration_id*."""
    return bytes(payload)[:1] == bytes([compute_crc(payload, arbitration_id)])


def apply_crc(payload: bytearray, arbitration_id: int) -> bytearray:
    """Write the CRC into byte 0 of *payload* in place and return it (tests, fault injection)."""
    payload[0] = compute_crc(payload, arbitration_id)
    return payload


class AliveCounter:
    """The sender's 4-bit alive counter: ``next()`` returns 0, 1, ... 15, 0, ...

    One per transmitted message id; a receiver accepts a delta of 1 (or a bounded loss).
    """

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        if not 0 <= start < COUNTER_MODULO:
            raise ValueError(f"alive counter start {start} is not in 0..15")
        self._value = start

    def next(self) -> int:
        """Return the counter for the frame about to be sent and advance (wraps 15 -> 0)."""
        v = self._value
        self._value = (v + 1) & 0x0F
        return v

    @property
    def peek(self) -> int:
        """The value the next call to :meth:`next` will return."""
        return self._value

    def reset(self, start: int = 0) -> None:
        """Restart the sequence (a receiver sees a jump; use after the link was down)."""
        if not 0 <= start < COUNTER_MODULO:
            raise ValueError(f"alive counter start {start} is not in 0..15")
        self._value = start

    def __repr__(self) -> str:
        return f"AliveCounter(next={self._value})"

"""Exact on-the-wire length of classic CAN frames (bit stuffing included), vectorised.

Bus load is usually quoted with a worst-case stuffing guess; we have the frame contents, so we
serialise each frame (SOF .. CRC), compute its CRC-15, and count the stuff bits the controller
really inserts. numpy does it column by column for all frames of the same layout at once, so a
long trace costs milliseconds, not a Python loop per bit.

Layouts (ISO 11898-1, classic CAN):
  standard data  SOF ID[11] RTR IDE r0 DLC[4] DATA[8n]                 -> 19 + 8n bits, then CRC
  extended data  SOF ID[11] SRR IDE ID[18] RTR r1 r0 DLC[4] DATA[8n]   -> 39 + 8n bits, then CRC
  after the CRC: CRC delimiter, ACK slot, ACK delimiter, EOF[7], intermission[3] = 13 bits
Stuffing applies from SOF to the end of the CRC.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache

import numpy as np

CRC15_POLY = 0x4599
TRAILER_BITS = 1 + 1 + 1 + 7 + 3
BATCH = 65536


def _crc15_bitwise(bits: Sequence[int]) -> int:
    """Reference CRC-15/CAN of a bit sequence (used to build the linear map and in tests)."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= CRC15_POLY
    return crc


@lru_cache(maxsize=64)
def _crc_matrix(length: int) -> np.ndarray:
    """(length, 15) GF(2) matrix M with CRC(bits) = bits @ M (mod 2); CRC-15 is linear (init 0)."""
    contrib = np.zeros((length, 15), dtype=np.int32)
    crc = CRC15_POLY  # a single 1 bit processed from the zero state
    shifts = np.arange(14, -1, -1)
    for j in range(length - 1, -1, -1):
        contrib[j] = (crc >> shifts) & 1
        # the same unit bit one position earlier = one more zero bit processed afterwards
        top = (crc >> 14) & 1
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    return contrib


def _bits(values: np.ndarray, width: int) -> np.ndarray:
    shifts = np.arange(width - 1, -1, -1, dtype=np.uint64)
    return ((values.astype(np.uint64)[:, None] >> shifts) & 1).astype(np.uint8)


def _stuff_count(bits: np.ndarray) -> np.ndarray:
    """Stuff bits inserted into each row (SOF..CRC), simulating the transmitter's rule."""
    n = bits.shape[0]
    last = np.full(n, 2, dtype=np.uint8)
    run = np.zeros(n, dtype=np.int32)
    count = np.zeros(n, dtype=np.int32)
    for k in range(bits.shape[1]):
        b = bits[:, k]
        same = b == last
        run = np.where(same, run + 1, 1)
        last = b.copy()
        stuffed = run == 5
        if stuffed.any():
            count += stuffed
            # the inserted complement bit starts a new run of length 1
            last = np.where(stuffed, 1 - b, last).astype(np.uint8)
            run = np.where(stuffed, 1, run)
    return count


def frame_bits(
    arbitration_id: np.ndarray,
    extended: np.ndarray,
    remote: np.ndarray,
    dlc: np.ndarray,
    data: np.ndarray,
) -> np.ndarray:
    """Total bits on the wire (incl. stuffing, EOF and intermission) of each classic frame.

    ``data`` is an (N, 8) uint8 array (unused bytes ignored). Returns an int array of length N.
    """
    arbitration_id = np.asarray(arbitration_id, dtype=np.int64)
    extended = np.asarray(extended, dtype=bool)
    remote = np.asarray(remote, dtype=bool)
    dlc = np.clip(np.asarray(dlc, dtype=np.int64), 0, 15)
    data = np.asarray(data, dtype=np.uint8).reshape(-1, 8)
    out = np.zeros(len(dlc), dtype=np.int64)
    nbytes = np.where(remote, 0, np.minimum(dlc, 8))
    keys = extended.astype(np.int64) * 100 + remote.astype(np.int64) * 10 + nbytes
    for key in np.unique(keys):
        idx = np.nonzero(keys == key)[0]
        ext, rtr, nb = bool(key // 100), bool((key // 10) % 10), int(key % 10)
        for start in range(0, len(idx), BATCH):
            sel = idx[start : start + BATCH]
            out[sel] = _frame_bits_group(
                arbitration_id[sel], dlc[sel], data[sel, :nb], ext, rtr
            )
    return out


def _frame_bits_group(
    ids: np.ndarray, dlc: np.ndarray, data: np.ndarray, ext: bool, rtr: bool
) -> np.ndarray:
    n = len(ids)
    zero = np.zeros((n, 1), dtype=np.uint8)
    one = np.ones((n, 1), dtype=np.uint8)
    rtr_bit = one if rtr else zero
    if ext:
        parts = [
            zero,  # SOF
            _bits(ids >> 18, 11),
            one,  # SRR (recessive)
            one,  # IDE (recessive = extended)
            _bits(ids & 0x3FFFF, 18),
            rtr_bit,
            zero,  # r1
            zero,  # r0
            _bits(dlc, 4),
        ]
    else:
        parts = [zero, _bits(ids & 0x7FF, 11), rtr_bit, zero, zero, _bits(dlc, 4)]
    if data.shape[1]:
        parts.append(np.unpackbits(data, axis=1))
    head = np.concatenate(parts, axis=1)
    crc = (head.astype(np.int32) @ _crc_matrix(head.shape[1])) & 1
    stuffed_region = np.concatenate([head, crc.astype(np.uint8)], axis=1)
    return stuffed_region.shape[1] + _stuff_count(stuffed_region) + TRAILER_BITS


def nominal_bits(extended: bool, remote: bool, dlc: int) -> int:
    """Bits of a frame before stuffing (for documentation and sanity checks)."""
    nb = 0 if remote else min(dlc, 8)
    return (39 if extended else 19) + 8 * nb + 15 + TRAILER_BITS


def max_stuff_bits(extended: bool, remote: bool, dlc: int) -> int:
    """The textbook worst case: one stuff bit per 4 bits after the first 5 of the region."""
    nb = 0 if remote else min(dlc, 8)
    region = (39 if extended else 19) + 8 * nb + 15
    return (region - 1) // 4


def bus_load(
    t_s: np.ndarray,
    bits: np.ndarray,
    bitrate: float,
    window_s: float = 0.1,
) -> dict[str, float | int]:
    """Mean and peak (per ``window_s``) load of frames ending at ``t_s`` with ``bits`` each."""
    t_s = np.asarray(t_s, dtype=np.float64)
    bits = np.asarray(bits, dtype=np.int64)
    total = int(bits.sum())
    n = len(bits)
    if n == 0:
        return {
            "frames": 0,
            "bits": 0,
            "duration_s": 0.0,
            "bits_per_s": 0.0,
            "bitrate": bitrate,
            "percent": 0.0,
            "peak_percent": 0.0,
            "peak_window_s": window_s,
            "mean_bits_per_frame": 0.0,
        }
    # a frame received at t occupied the bus during the bits/bitrate before t
    start = float(t_s.min() - bits[np.argmin(t_s)] / bitrate)
    duration = max(float(t_s.max()) - start, bits.max() / bitrate)
    bps = total / duration
    nwin = max(int(np.ceil(duration / window_s)), 1)
    win = np.minimum(((t_s - start) / window_s).astype(np.int64), nwin - 1)
    per_win = np.bincount(win, weights=bits, minlength=nwin)
    peak = float(per_win.max() / window_s / bitrate * 100.0) if duration >= window_s else None
    return {
        "frames": n,
        "bits": total,
        "duration_s": duration,
        "bits_per_s": bps,
        "bitrate": bitrate,
        "percent": bps / bitrate * 100.0,
        "peak_percent": peak if peak is not None else bps / bitrate * 100.0,
        "peak_window_s": window_s,
        "mean_bits_per_frame": total / n,
    }

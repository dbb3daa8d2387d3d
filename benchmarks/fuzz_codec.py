#!/usr/bin/env python3
"""Fuzz the wire format: random frames into codec.decode and RxValidator.

    python benchmarks/fuzz_codec.py [--frames 2000000] [--seed 1]

Frame mix (seeded, reproducible): fully random frames (ids, flags, DLC, lengths), defined ids
with random bytes, valid frames with 1..3 flipped bits, valid frames with heavier corruption
(random bytes, more bits, or moved to another id), random payloads with a *correct* CRC (to
reach the field checks), valid frames with a bad flag (extended/remote/error/FD), and intact
valid frames. Asserted for every frame:

* decode raises nothing but DecodeError, the validator raises nothing at all;
* nothing is accepted whose CRC is wrong (checked with an independent bitwise CRC-8-H2F),
  whose id is not a standard 11-bit id of a defined type, or whose DLC is not 8;
* every 1..3-bit corruption of a valid frame is rejected (Hamming distance 4);
* every accepted frame re-encodes to exactly the bytes received (no silent loss);
* the validator accepts a subset of what decode accepts, only its node, and its counts add up.

Exit status 1 on any violation. tests/test_fuzz_codec.py runs ``run()`` with 100k frames.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

if __package__ in (None, ""):  # run as a script from a checkout
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can

from otsm_rt import codec, e2e
from otsm_rt.codec import DecodeError, MsgType, Reject
from otsm_rt.validate import RxValidator

TYPES = list(MsgType)
VALIDATOR_NODE = 5


def crc_reference(aid: int, data: bytes) -> int:
    """Bitwise CRC-8-H2F over bytes 1..7 + data id: independent of the table-driven code."""
    crc = 0xFF
    for b in bytes(data[1:8]) + bytes([e2e.data_id(aid, data[1] & 0x0F)]):
        crc ^= b
        for _ in range(8):
            crc = ((crc << 1) ^ 0x2F) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def random_frame(rng: random.Random) -> codec.Frame:
    """A valid frame of a random type with random in-range fields."""
    t = rng.choice(TYPES)
    c = rng.randrange(16)
    u = rng.uniform
    if t is MsgType.ENCODER:
        return codec.Encoder(u(-134, 134), u(-52, 52), rng.randrange(16), c)
    if t is MsgType.FORCE_COMMAND:
        return codec.ForceCommand(u(-2, 2), rng.randrange(16), rng.random() < 0.5,
                                  rng.random() < 0.5, c)  # fmt: skip
    if t is MsgType.SETPOINT:
        return codec.Setpoint(u(-134, 134), u(-52, 52), c)
    if t is MsgType.CONTROL:
        return codec.Control(rng.choice(list(codec.ControlCmd)), rng.choice((1, 2, 3)), c)
    if t is MsgType.CONTROLLER_STATUS:
        return codec.ControllerStatus(rng.randrange(5), rng.randrange(128), rng.randrange(128),
                                      rng.random() < 0.5, rng.randrange(1 << 16),
                                      rng.randrange(1 << 16), c)  # fmt: skip
    if t is MsgType.CONTROLLER_REJECTS:
        return codec.ControllerRejects(rng.randrange(1, 12), rng.getrandbits(32), c)
    if t is MsgType.EMULATOR_STATUS:
        return codec.EmulatorStatus(rng.randrange(5), rng.randrange(8), rng.getrandbits(24),
                                    rng.getrandbits(16), c)  # fmt: skip
    if t is MsgType.EMULATOR_DEBUG:
        return codec.EmulatorDebug(u(-1, 1), u(-500, 500), c)
    return codec.EmulatorFaults(rng.randrange(1, 8), rng.getrandbits(32), c)


def msg(aid: int, data: bytes | bytearray, *, ext: bool = False, remote: bool = False,
        error: bool = False, fd: bool = False, dlc: int | None = None) -> can.Message:  # fmt: skip
    return can.Message(arbitration_id=aid, is_extended_id=ext, is_remote_frame=remote,
                       is_error_frame=error, is_fd=fd, data=data,
                       dlc=len(data) if dlc is None else dlc)  # fmt: skip


@dataclass
class FuzzResult:
    frames: int = 0
    decode_accepted: int = 0
    validator_accepted: int = 0
    low_weight_corruptions: int = 0  # 1..3-bit corruptions of valid frames (all must fail)
    crc_collisions: int = 0  # heavy corruption that happened to carry a valid CRC (1/256)
    by_category: Counter = field(default_factory=Counter)
    by_reason: Counter = field(default_factory=Counter)
    violations: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def fail(self, what: str) -> None:
        if len(self.violations) < 20:
            self.violations.append(what)


def one_frame(rng: random.Random) -> tuple[str, can.Message, bytes | None]:
    """(category, message, original payload if this is a corrupted valid frame)."""
    k = rng.random()
    if k < 0.15:  # anything at all
        ext = rng.random() < 0.2
        aid = rng.getrandbits(29 if ext else 11)
        n = rng.choice((8, 8, 8, rng.randrange(0, 65)))
        data = bytes(rng.getrandbits(8) for _ in range(n))
        return "random", msg(aid, data, ext=ext, remote=rng.random() < 0.05,
                             error=rng.random() < 0.05, fd=rng.random() < 0.05,
                             dlc=rng.choice((None, None, rng.randrange(0, 16)))), None  # fmt: skip
    node = rng.choice((VALIDATOR_NODE, VALIDATOR_NODE, rng.randrange(64)))
    if k < 0.35:  # a defined id, random bytes
        aid = (node << 5) | rng.choice(TYPES)
        return "random_bytes", msg(aid, bytes(rng.getrandbits(8) for _ in range(8))), None
    good = codec.encode(random_frame(rng), node)
    aid, data = good.arbitration_id, bytearray(good.data)
    if k < 0.55:  # 1..3 bit errors
        for b in rng.sample(range(64), rng.randint(1, 3)):
            data[b >> 3] ^= 1 << (b & 7)
        return "bitflip_1_3", msg(aid, data), bytes(good.data)
    if k < 0.65:  # heavy corruption
        how = rng.randrange(3)
        if how == 0:
            data[rng.randrange(8)] = rng.getrandbits(8)
        elif how == 1:
            for b in rng.sample(range(64), rng.randint(4, 16)):
                data[b >> 3] ^= 1 << (b & 7)
        else:  # masquerade: intact bytes under another defined id
            other = aid
            while other == aid:
                other = (rng.randrange(64) << 5) | rng.choice(TYPES)
            aid = other
        if bytes(data) == bytes(good.data) and aid == good.arbitration_id:
            data[0] ^= 0xFF
        return "corrupt_heavy", msg(aid, data), bytes(good.data)
    if k < 0.80:  # random payload with a correct CRC: exercises the field checks
        data = bytearray(rng.getrandbits(8) for _ in range(8))
        e2e.apply_crc(data, aid)
        return "sealed_random", msg(aid, data), None
    if k < 0.88:  # a valid frame with one bad frame flag
        flag = rng.randrange(4)
        return "bad_flag", msg(aid, data, ext=flag == 0, remote=flag == 1, error=flag == 2,
                               fd=flag == 3), None  # fmt: skip
    return "valid", good, None


def run(frames: int, seed: int = 1) -> FuzzResult:
    rng = random.Random(seed)
    res = FuzzResult()
    v = RxValidator(VALIDATOR_NODE, TYPES, max_delta=3)
    t0 = time.perf_counter()
    for i in range(frames):
        cat, m, original = one_frame(rng)
        res.frames += 1
        res.by_category[cat] += 1
        snapshot = (bytes(m.data), m.arbitration_id, m.dlc, m.is_extended_id,
                    m.is_remote_frame, m.is_error_frame, m.is_fd)  # fmt: skip
        try:
            frame = codec.decode(m)
        except DecodeError as exc:
            frame = None
            res.by_reason[exc.reason.name] += 1
            if "0x" not in exc.detail and exc.reason is not Reject.WRONG_DLC:
                res.fail(f"#{i} {cat}: detail does not name the id: {exc.detail}")
        except Exception as exc:  # noqa: BLE001 - the point of the fuzzer
            res.fail(f"#{i} {cat}: decode raised {exc!r} for {m}")
            continue
        data, aid = snapshot[0], snapshot[1]
        if frame is not None:
            res.decode_accepted += 1
            if snapshot[3:] != (False, False, False, False) or snapshot[2] != 8 or len(data) != 8:
                res.fail(f"#{i} {cat}: accepted a frame with bad flags/DLC: {m}")
            elif not 0 <= aid <= 0x7FF or codec.split_id(aid)[1] is None:
                res.fail(f"#{i} {cat}: accepted undefined id 0x{aid:X}")
            elif data[0] != crc_reference(aid, data):
                res.fail(f"#{i} {cat}: accepted with a bad CRC: {m}")
            elif bytes(codec.encode(frame, aid >> 5).data) != data:
                res.fail(f"#{i} {cat}: {frame} does not re-encode to {data.hex()}")
            if cat == "corrupt_heavy":
                res.crc_collisions += 1
        if cat == "bitflip_1_3":
            res.low_weight_corruptions += 1
            if frame is not None:
                res.fail(f"#{i}: a 1..3-bit error was not detected: {original!r} -> {m}")
        if cat == "valid" and frame is None:
            res.fail(f"#{i}: a valid frame was rejected: {m}")
        try:
            vf = v.check(m)
        except Exception as exc:  # noqa: BLE001
            res.fail(f"#{i} {cat}: validator raised {exc!r}")
            continue
        if vf is not None:
            res.validator_accepted += 1
            if frame is None or vf != frame:
                res.fail(f"#{i} {cat}: validator accepted what decode did not: {m}")
            if aid >> 5 != VALIDATOR_NODE:
                res.fail(f"#{i} {cat}: validator accepted node {aid >> 5}")
    res.seconds = time.perf_counter() - t0
    if v.accepted + v.total_rejected != res.frames or sum(v.counts) != v.total_rejected:
        res.fail(f"validator counts do not add up: {v!r} counts={v.counts}")
    if v.accepted != res.validator_accepted:
        res.fail("validator.accepted disagrees with the frames it returned")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=2_000_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    res = run(args.frames, args.seed)
    print(f"machine: host   frames: {res.frames}   seed: {args.seed}   "
          f"{res.seconds:.1f} s ({res.frames / res.seconds / 1e3:.0f} k frames/s incl. "
          f"generation and checks)")  # fmt: skip
    print("categories:", dict(sorted(res.by_category.items())))
    print("decode rejections:", dict(sorted(res.by_reason.items())))
    print(f"decode accepted: {res.decode_accepted}   validator accepted: "
          f"{res.validator_accepted}")  # fmt: skip
    print(
        f"1..3-bit corruptions: {res.low_weight_corruptions} (all rejected unless listed "
        f"below)   heavy corruptions with a valid CRC by chance: {res.crc_collisions}"
    )
    if res.violations:
        print(f"VIOLATIONS ({len(res.violations)} shown):")
        for v in res.violations:
            print("  ", v)
        return 1
    print("no violations")
    return 0


if __name__ == "__main__":
    sys.exit(main())

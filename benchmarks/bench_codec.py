#!/usr/bin/env python3
"""Wire-format speed: microseconds per encode / decode / validator check, per message type.

    python benchmarks/bench_codec.py [--number 100000] [--repeat 7] [--cantools]

Prints the best of --repeat runs (the least disturbed by other load; this is a noisy 2-core
machine) and the median. --cantools adds cantools' encode/decode of the same frames for
comparison (what the codec would cost if it used the DBC at run time). Figures only: no
thresholds.
"""

from __future__ import annotations

import argparse
import platform
import socket
import statistics
import sys
import timeit
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from otsm_rt import codec, e2e
from otsm_rt.codec import MsgType
from otsm_rt.validate import RxValidator

NODE = 1

FRAMES: list[codec.Frame] = [
    codec.Encoder(-0.123456, 1.2345, 0, 5),
    codec.ForceCommand(-1.0, 5, False, False, 5),
    codec.Setpoint(0.25, 0.0, 1),
    codec.Control(codec.ControlCmd.ENABLE, codec.Target.ALL, 2),
    codec.ControllerStatus(codec.State.ACTIVE, 0, 2, False, 12, 87, 3),
    codec.ControllerRejects(codec.Reject.BAD_CRC, 4, 4),
    codec.EmulatorStatus(codec.EmuState.RUNNING, 0, 0, 35, 6),
    codec.EmulatorDebug(0.31, 1.0, 7),
    codec.EmulatorFaults(codec.FaultKind.DROP, 3, 8),
]


def per_call_us(stmt, number: int, repeat: int) -> tuple[float, float]:
    runs = timeit.repeat(stmt, number=number, repeat=repeat)
    per = [r / number * 1e6 for r in runs]
    return min(per), statistics.median(per)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--number", type=int, default=100_000, help="calls per run")
    ap.add_argument("--repeat", type=int, default=7, help="runs (best and median reported)")
    ap.add_argument("--cantools", action="store_true", help="also time cantools")
    args = ap.parse_args(argv)
    n, r = args.number, args.repeat

    print(
        f"machine: host ({socket.gethostname()}, {platform.processor() or platform.machine()},"
        f" Python {platform.python_version()})   best/median of {r} x {n} calls, us per call"
    )
    cdb = codec.cantools_database(NODE) if args.cantools else None
    head = f"{'message':<18} {'encode':>15} {'decode':>15}"
    if cdb is not None:
        head += f" {'cantools enc':>15} {'cantools dec':>15}"
    print(head)
    for frame in FRAMES:
        msg = codec.encode(frame, NODE)
        enc = per_call_us(lambda f=frame: codec.encode(f, NODE), n, r)
        dec = per_call_us(lambda m=msg: codec.decode(m), n, r)
        line = (f"{type(frame).__name__:<18} {enc[0]:>7.2f}/{enc[1]:<7.2f}"
                f" {dec[0]:>7.2f}/{dec[1]:<7.2f}")  # fmt: skip
        if cdb is not None:
            cm = cdb.get_message_by_frame_id(msg.arbitration_id)
            sigs = codec.to_signals(frame)
            sigs["CRC"] = msg.data[0]
            data = bytes(msg.data)
            ce = per_call_us(lambda cm=cm, s=sigs: cm.encode(s), max(n // 10, 1), r)
            cd = per_call_us(lambda cm=cm, d=data: cm.decode(d), max(n // 10, 1), r)
            line += f" {ce[0]:>7.2f}/{ce[1]:<7.2f} {cd[0]:>7.2f}/{cd[1]:<7.2f}"
        print(line)

    # the controller's receive path: validator.check on an in-sequence Encoder stream
    v = RxValidator(NODE, [MsgType.ENCODER, MsgType.SETPOINT, MsgType.CONTROL])
    stream = [codec.encode(codec.Encoder(0.1, 0.2, 0, c), NODE) for c in range(16)]
    it = iter(range(1 << 62))

    def check_next() -> None:
        v.check(stream[next(it) & 15])

    chk = per_call_us(check_next, n, r)
    bad = codec.encode(FRAMES[0], NODE)
    bad.data[0] ^= 0xFF
    rej = per_call_us(lambda: v.check(bad), n, r)
    other = codec.encode(FRAMES[0], NODE + 1)
    foreign = per_call_us(lambda: v.check(other), n, r)
    w = int.from_bytes(bytes(stream[3].data[1:]), "little")
    crc = per_call_us(lambda: e2e.crc_word(w, 0x5A), n, r)
    print(f"{'validator accept':<18} {chk[0]:>7.2f}/{chk[1]:<7.2f}  (Encoder, in sequence)")
    print(f"{'validator BAD_CRC':<18} {rej[0]:>7.2f}/{rej[1]:<7.2f}")
    print(f"{'validator WRONG_NODE':<18} {foreign[0]:>5.2f}/{foreign[1]:<7.2f}")
    print(f"{'e2e.crc_word':<18} {crc[0]:>7.2f}/{crc[1]:<7.2f}")
    assert v.lost_frames == 0 and v.counts[codec.Reject.BAD_CRC] > 0
    return 0


if __name__ == "__main__":
    sys.exit(main())

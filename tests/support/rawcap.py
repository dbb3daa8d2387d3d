"""A raw SocketCAN capture with kernel timestamps (SO_TIMESTAMPNS), like ``candump -L``.

Run as ``python rawcap.py CHANNEL OUT`` (it raises itself to SCHED_FIFO 90 when permitted, so
a stalled test process cannot make it lose frames); each line is ``t_ns id_hex data_hex``.
SIGTERM ends it; the last line is ``# overflow N`` (frames the kernel dropped, SO_RXQ_OVFL).
"""

from __future__ import annotations

import os
import signal
import socket
import struct
import sys

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
_FRAME = struct.Struct("=IB3x8s")


def main(channel: str, out: str) -> int:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    except OSError:
        pass
    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
    s.bind((channel,))
    s.settimeout(0.2)  # so that SIGTERM is noticed on a quiet bus
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    overflow = 0
    with open(out, "w") as f:
        print("ready", flush=True)
        while not stop:
            try:
                data, anc, _, _ = s.recvmsg(16, 256)
            except (InterruptedError, TimeoutError):
                continue
            t_ns = 0
            for level, kind, val in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, ns = struct.unpack("=qq", val[:16])
                    t_ns = sec * 1_000_000_000 + ns
                elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL:
                    overflow = struct.unpack("=I", val[:4])[0]
            cid, dlc, payload = _FRAME.unpack(data)
            f.write(f"{t_ns} {cid:x} {payload[:dlc].hex()}\n")
        f.write(f"# overflow {overflow}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))

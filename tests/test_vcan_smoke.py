"""SocketCAN smoke tests on a real vcan0 (native, or inside the UML guest via tools/run-tests).

Why: everything above the wire format assumes the kernel delivers frames between sockets and
processes, filters by id in the kernel, and stamps each frame with SO_TIMESTAMPNS. These tests
prove that on the vcan0 the integration tests will use, and print the cross-process round trip
so a run's log shows what latency the bench can expect there (a figure, never a threshold).
"""

from __future__ import annotations

import os
import socket
import struct
import subprocess
import sys
import textwrap
import time

import can
import pytest
from support.transport import VCAN_CHANNEL as CHANNEL

pytestmark = pytest.mark.vcan

WHERE = "UML guest" if os.environ.get("OTSM_UML_GUEST") == "1" else "native vcan"
CAN_FRAME = struct.Struct("=IB3x8s")
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
RECV_GUARD_S = 5.0  # liveness guard for a frame that must arrive; not a performance limit


def _bus(**kwargs) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=CHANNEL, **kwargs)


def _drain(bus: can.BusABC) -> None:
    while bus.recv(timeout=0) is not None:
        pass


def test_two_buses_exchange_frames_both_ways() -> None:
    with _bus() as a, _bus() as b:
        sent = [
            can.Message(arbitration_id=0x120 + i, data=bytes([i] * (i + 1)), is_extended_id=False)
            for i in range(8)
        ]
        for msg in sent:
            a.send(msg)
        got = [b.recv(timeout=RECV_GUARD_S) for _ in sent]
        assert all(m is not None for m in got)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, bytes(m.data)) for m in sent
        ]
        assert all(m.channel == CHANNEL or m.channel is None for m in got)

        ext = can.Message(arbitration_id=0x1ABCDE0, data=b"\x01\x02", is_extended_id=True)
        b.send(ext)
        back = a.recv(timeout=RECV_GUARD_S)
        assert back is not None and back.is_extended_id and back.arbitration_id == 0x1ABCDE0
        # Neither bus hears its own frames (recv_own_msgs is off by default).
        assert a.recv(timeout=0.05) is None
        assert b.recv(timeout=0.05) is None


def test_kernel_filters_drop_other_ids() -> None:
    filters = [{"can_id": 0x123, "can_mask": 0x7FF, "extended": False}]
    with _bus(can_filters=filters) as rx, _bus() as tx:
        for arb in (0x124, 0x023, 0x123, 0x7FF, 0x123):
            tx.send(can.Message(arbitration_id=arb, data=[1], is_extended_id=False))
        # A matching sentinel last: once it is read, everything sent before it was delivered.
        tx.send(can.Message(arbitration_id=0x123, data=[0xEE], is_extended_id=False))
        # Read the socket underneath python-can: a non-matching id would show up here if the
        # filter were applied in user space instead of in the kernel.
        raw = rx.socket
        raw.settimeout(RECV_GUARD_S)
        got = []
        while not got or got[-1][1] != 0xEE:
            can_id, _dlc, data = CAN_FRAME.unpack(raw.recv(16))
            got.append((can_id & socket.CAN_SFF_MASK, data[0]))
        assert got == [(0x123, 1), (0x123, 1), (0x123, 0xEE)]


def test_frames_carry_so_timestampns_kernel_timestamps() -> None:
    rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        rx.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        rx.bind((CHANNEL,))
        rx.settimeout(RECV_GUARD_S)
        with _bus() as tx, _bus() as pyrx:
            before = time.time()
            tx.send(can.Message(arbitration_id=0x321, data=b"ts", is_extended_id=False))
            frame, anc, _flags, _addr = rx.recvmsg(16, socket.CMSG_SPACE(16))
            via_python_can = pyrx.recv(timeout=RECV_GUARD_S)
            after = time.time()
        assert CAN_FRAME.unpack(frame)[0] == 0x321
        stamps = [d for lvl, typ, d in anc if lvl == socket.SOL_SOCKET and typ == SO_TIMESTAMPNS]
        assert len(stamps) == 1, f"no SCM_TIMESTAMPNS control message in {anc!r}"
        sec, nsec = struct.unpack("@qq", stamps[0][:16])
        assert 0 <= nsec < 1_000_000_000
        kernel_ts = sec + nsec * 1e-9
        # The stamp is taken by the kernel between our send and our receive (same clock).
        assert before - 1e-6 <= kernel_ts <= after + 1e-6
        assert via_python_can is not None
        assert before - 1e-6 <= via_python_can.timestamp <= after + 1e-6
    finally:
        rx.close()


ECHO_CHILD = textwrap.dedent(
    """
    import sys
    import can
    bus = can.Bus(interface="socketcan", channel=sys.argv[1],
                  can_filters=[{"can_id": 0x100, "can_mask": 0x7FF},
                               {"can_id": 0x1FF, "can_mask": 0x7FF}])
    print("ready", flush=True)
    n = 0
    while True:
        msg = bus.recv(timeout=30)
        if msg is None or msg.arbitration_id == 0x1FF:
            break
        bus.send(can.Message(arbitration_id=0x101, data=msg.data, is_extended_id=False))
        n += 1
    bus.shutdown()
    print(f"echoed {n}", flush=True)
    """
)


def _percentile(sorted_vals: list[float], q: float) -> float:
    idx = min(len(sorted_vals) - 1, max(0, round(q / 100 * (len(sorted_vals) - 1))))
    return sorted_vals[idx]


def test_cross_process_round_trip(
    capsys: pytest.CaptureFixture[str], record_testsuite_property
) -> None:
    n = 500
    child = subprocess.Popen(
        [sys.executable, "-c", ECHO_CHILD, CHANNEL],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        rtts: list[float] = []
        with _bus(can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}]) as bus:
            _drain(bus)
            for i in range(n):
                payload = struct.pack("<IHH", i, 0xCAFE, i & 0xFFFF)
                t0 = time.perf_counter()
                bus.send(can.Message(arbitration_id=0x100, data=payload, is_extended_id=False))
                echo = bus.recv(timeout=RECV_GUARD_S)
                t1 = time.perf_counter()
                assert echo is not None, f"frame {i} was not echoed"
                assert echo.arbitration_id == 0x101 and bytes(echo.data) == payload
                rtts.append((t1 - t0) * 1e6)
            bus.send(can.Message(arbitration_id=0x1FF, data=b"", is_extended_id=False))
        out, _ = child.communicate(timeout=30)
        assert child.returncode == 0
        assert out.strip() == f"echoed {n}"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    rtts.sort()
    p50, p99, mx = _percentile(rtts, 50), _percentile(rtts, 99), rtts[-1]
    for key, val in (("rtt_p50_us", p50), ("rtt_p99_us", p99), ("rtt_max_us", mx)):
        record_testsuite_property(f"vcan_{key}", round(val, 1))
    with capsys.disabled():
        print(
            f"\n[{WHERE}] {CHANNEL} cross-process round trip over {n} frames: "
            f"p50 {p50:.0f} us, p90 {_percentile(rtts, 90):.0f} us, p99 {p99:.0f} us, "
            f"max {mx:.0f} us"
        )

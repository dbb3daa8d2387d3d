"""The lean SocketCAN path of the controller loop: raw socket in, raw socket out, no can.Message.

Why: measured per frame (issue 14), python-can's ``recv`` (a ``can.Message``, a ``select``,
logging) and ``send`` (logging, ``build_can_frame``) cost more than the whole control law, and
each clock read is a system call in a UML guest. python-can still opens the bus (its
conventions, filters, error-frame mask, SO_TIMESTAMPNS); on SocketCAN :func:`otsm_rt.controller.run`
then drives the bus' own socket through a :class:`LeanPort`:

* one ``poll`` until a frame or the deadline, then a non-blocking ``recvmsg_into`` drain of
  everything queued into preallocated buffers, each with its kernel receive timestamp
  (SO_TIMESTAMPNS, CLOCK_REALTIME; put on the loop's clock with :attr:`LeanPort.offset`);
* this node's classic 8-byte Encoder/Setpoint/Control frames go to the core's batch protocol
  as bytes (:meth:`~otsm_rt.controller.ControllerCore.take_encoder`/``take_host``: the same
  validator, CRC tables and sequence rule as the generic path, through the codec's byte-level
  halves ``word_of``/``seal``); every other frame (error, remote, FD, extended, foreign, wrong
  length) becomes a ``can.Message`` as python-can builds it and takes the generic ``take``;
* the answer is packed into a prebuilt ``can_frame`` and sent with one ``send``.

Clock reads: one ``clock()`` per wake-up for ``now`` and one after the answer's ``send`` for
its reaction-latency sample; the wall-minus-loop offset is resampled at most once per
:data:`OFFSET_RESAMPLE_S` (a wall-clock step is seen within that, and until then a frame
stamped after ``now`` is taken as arriving ``now``, as on the generic path).
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import can

__all__ = ["LeanPort", "OFFSET_RESAMPLE_S", "lean_capable"]

OFFSET_RESAMPLE_S = 1.0
CAN_MTU = 16
CANFD_MTU = 72
_EFF = 0x80000000
_RTR = 0x40000000
_ERR = 0x20000000
_ID_MASK = 0x1FFFFFFF
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TS = struct.Struct("@ll")
_ANC_SIZE = socket.CMSG_SPACE(_TS.size) if hasattr(socket, "CMSG_SPACE") else 64
_TX_HEADER = struct.Struct("=IB3x")
_U64 = struct.Struct("<Q")


def lean_capable(bus: can.BusABC) -> bool:
    """True for python-can's SocketCAN bus (it has the raw ``socket`` this path drives)."""
    return type(bus).__name__ == "SocketcanBus" and getattr(bus, "socket", None) is not None


class LeanPort:
    """Preallocated receive buffers and the prebuilt answer frame for one socket and node."""

    def __init__(self, sock: Any, cmd_id: int, capacity: int, *,
                 clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time) -> None:
        self.sock = sock
        self._recv_into = sock.recvmsg_into
        self._send = sock.send
        self._clock = clock
        self._wall = wall
        self._poll: Any = None
        if isinstance(sock, socket.socket):
            self._poll = select.poll()
            self._poll.register(sock.fileno(), select.POLLIN)
        self.bufs = [bytearray(CANFD_MTU) for _ in range(capacity)]
        self._views = [memoryview(b) for b in self.bufs]
        self._heads = [v[:4].cast("I") for v in self._views]
        self._datas = [v[8:16] for v in self._views]
        self._iov = [[v] for v in self._views]
        self.sizes = [0] * capacity
        self.stamps = [0.0] * capacity
        self.capacity = capacity
        self.tx = bytearray(CAN_MTU)
        _TX_HEADER.pack_into(self.tx, 0, cmd_id, 8)
        self.offset = 0.0               # wall - loop clock
        self._offset_due = -math.inf

    def drain(self, timeout: float) -> int:
        """Wait up to *timeout* s for a frame, then take everything queued (at most
        ``capacity``) without blocking; the number of frames now in the buffers."""
        if timeout > 0.0 and self._poll is not None and not self._poll.poll(
                math.ceil(timeout * 1e3)):
            return 0
        recv = self._recv_into
        iov = self._iov
        sizes = self.sizes
        stamps = self.stamps
        n = 0
        while n < self.capacity:
            try:
                nbytes, anc, _flags, _addr = recv(iov[n], _ANC_SIZE, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            sizes[n] = nbytes
            ts = 0.0
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, ns = _TS.unpack_from(data)
                    ts = sec + ns * 1e-9
            stamps[n] = ts
            n += 1
        return n

    def now(self) -> float:
        """The one clock read of a wake-up; resamples :attr:`offset` when it is due."""
        now = self._clock()
        if now >= self._offset_due:
            self.offset = self._wall() - now
            self._offset_due = now + OFFSET_RESAMPLE_S
        return now

    def feed(self, core: Any, n: int, now: float) -> tuple[list[can.Message], int]:
        """The *n* drained frames through *core*'s batch protocol: ``(frames to send,
        answer word or -1)``; send the frames first, then the answer (:meth:`send_answer`)."""
        core.begin_batch()
        enc_id, sp_id, ctl_id = core._enc_id, core._sp_id, core._ctl_id
        take_encoder = core.take_encoder
        heads, datas, bufs, sizes, stamps = (self._heads, self._datas, self.bufs, self.sizes,
                                             self.stamps)
        offset = self.offset
        for i in range(n):
            ts = stamps[i]
            if ts:
                arrival = ts - offset
                if arrival > now:
                    arrival = now
            else:
                arrival = now
            cid = heads[i][0]
            if sizes[i] == CAN_MTU and bufs[i][4] == 8:
                if cid == enc_id:
                    take_encoder(arrival, datas[i], ts, now)
                    continue
                if cid == sp_id or cid == ctl_id:
                    core.take_host(arrival, cid, datas[i], now)
                    continue
            core.take(arrival, self.message(i), now)
        w = core.finish_batch(now)
        return core._b_out, w

    def send_answer(self, w: int) -> None:
        """One ``send`` of the prebuilt frame carrying the sealed word *w* (raises OSError)."""
        _U64.pack_into(self.tx, 8, w)
        self._send(self.tx)

    def sent_at(self) -> float:
        """Wall time of a send just done (the latency sample's clock read)."""
        return self._clock() + self.offset

    def message(self, i: int) -> can.Message:
        """Buffer *i* as python-can's SocketCAN backend would hand it over (the generic path
        for every frame the lean one does not take: error, remote, FD, extended, foreign)."""
        buf = self.bufs[i]
        cid = self._heads[i][0]
        length = buf[4]
        fd = self.sizes[i] == CANFD_MTU
        return can.Message(
            timestamp=self.stamps[i], arbitration_id=cid & _ID_MASK,
            is_extended_id=bool(cid & _EFF), is_remote_frame=bool(cid & _RTR),
            is_error_frame=bool(cid & _ERR), is_fd=fd, dlc=length,
            data=bytes(buf[8:8 + length]), is_rx=True, check=False)

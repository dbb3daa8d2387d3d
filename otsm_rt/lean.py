"""The lean SocketCAN path of the controller loop: raw socket in, raw socket out, no can.Message.

Why: measured per frame (issue 14), python-can's ``recv`` (a ``can.Message``, a ``select``,
logging) and ``send`` (logging, ``build_can_frame``) cost more than the whole control law, and
each clock read is a system call in a UML guest. python-can still opens the bus (its
conventions, filters, error-frame mask, SO_TIMESTAMPNS); on SocketCAN :func:`otsm_rt.controller.run`
then drives the bus' own socket through a :class:`LeanPort`:

* one ``poll`` until a frame or the deadline, then one non-blocking ``recvmmsg`` (libc, through
  ctypes) that takes everything queued into preallocated buffers, each with its kernel receive
  timestamp (SO_TIMESTAMPNS, CLOCK_REALTIME; put on the loop's clock with
  :attr:`LeanPort.offset`). Two system calls per wake-up whatever the queue holds: in a UML
  guest each one costs 7-14 us, more than the control law. Where libc has no ``recvmmsg`` (or
  for a socket object without a descriptor) the same drain is a ``recvmsg_into`` loop;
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

import ctypes
import errno
import math
import select
import socket
import struct
import time
from collections.abc import Callable
from typing import Any

import can

__all__ = ["FrameSocketBus", "LeanPort", "OFFSET_RESAMPLE_S", "lean_capable"]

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
_CMSG_HEAD = struct.Struct("@Nii")            # struct cmsghdr: len, level, type
_CMSG_DATA = socket.CMSG_LEN(0) if hasattr(socket, "CMSG_LEN") else _CMSG_HEAD.size
_CMSG_ALIGN = ctypes.sizeof(ctypes.c_size_t) - 1
_CTL_SIZE = 64                                # room for SO_TIMESTAMPNS and one more cmsg


class _IoVec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
                ("iov", ctypes.POINTER(_IoVec)), ("iovlen", ctypes.c_size_t),
                ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("hdr", _MsgHdr), ("len", ctypes.c_uint)]


def _libc_recvmmsg() -> Any:
    """libc's ``recvmmsg`` (Linux), or None where there is none."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _libc_recvmmsg()


def lean_capable(bus: can.BusABC) -> bool:
    """True for python-can's SocketCAN bus (it has the raw ``socket`` this path drives) and
    for a :class:`FrameSocketBus`."""
    if isinstance(bus, FrameSocketBus):
        return True
    return type(bus).__name__ == "SocketcanBus" and getattr(bus, "socket", None) is not None


class FrameSocketBus(can.BusABC):
    """A python-can bus over one end of a ``SOCK_SEQPACKET`` socketpair carrying ``struct
    can_frame``/``canfd_frame`` datagrams, with SO_TIMESTAMPNS on.

    Why: where the kernel has no CAN (these hosts, errno 97) the lean path still runs
    unchanged -- ``poll``, ``recvmmsg`` with kernel stamps, ``send`` of a prebuilt frame -- so
    host tests cover :func:`otsm_rt.controller.run` on it and ``benchmarks/bench_hotpath.py``
    measures it beside a C echo on the same socket API. The generic path works on it too (it
    packs and parses with python-can's own SocketCAN helpers). Not a CAN bus: no filters, no
    error frames, no arbitration; whatever the peer writes is what arrives.
    """

    def __init__(self, channel: Any = None, sock: socket.socket | None = None,
                 **kwargs: Any) -> None:
        """*sock*: the socket; or *channel* ``fd:N``, an inherited descriptor of one (as
        ``can.Bus(interface="socketpair", channel="fd:5")`` through python-can's registry)."""
        from can.interfaces.socketcan.socketcan import build_can_frame, capture_message

        if sock is None:
            text = str(channel or "")
            if not text.startswith("fd:") or not text[3:].isdigit():
                raise ValueError(f"socketpair channel {channel!r}: expected fd:N, an inherited "
                                 "descriptor of a SOCK_SEQPACKET socketpair end")
            try:
                sock = socket.socket(fileno=int(text[3:]))
            except OSError as exc:
                raise ValueError(f"socketpair channel {channel!r}: {exc.strerror or exc}") from exc
            if sock.type != socket.SOCK_SEQPACKET:
                sock.detach()
                raise ValueError(f"socketpair channel {channel!r}: descriptor is not a "
                                 "SOCK_SEQPACKET socket")
        channel = channel or "socketpair"
        self.socket = sock
        self.channel_info = f"socketpair fd {sock.fileno()}"
        self._build = build_can_frame
        self._capture = capture_message
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        kwargs.pop("receive_own_messages", None)
        super().__init__(channel=channel, **kwargs)
        self.channel = channel

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self.socket.send(self._build(msg))
        except OSError as exc:
            raise can.CanOperationError(f"Failed to send: {exc.strerror}", exc.errno) from exc

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            ready = select.select([self.socket], [], [], timeout)[0]
        except (OSError, ValueError) as exc:
            raise can.CanOperationError(f"Failed to receive: {exc}") from exc
        if not ready:
            return None, False
        try:
            msg = self._capture(self.socket)
        except struct.error:  # recvmsg returned 0 bytes: end of stream
            raise can.CanOperationError("Failed to receive: the socketpair peer closed it",
                                        errno.ECONNRESET) from None
        if msg is not None:
            msg.channel = self.channel
        return msg, False

    def fileno(self) -> int:
        return self.socket.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self.socket.close()


class LeanPort:
    """Preallocated receive buffers and the prebuilt answer frame for one socket and node."""

    def __init__(self, sock: Any, cmd_id: int, capacity: int, *,
                 clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time, mmsg: bool = True) -> None:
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
        self._mm: Any = None
        if _RECVMMSG is not None and mmsg and self._poll is not None:
            self._setup_mmsg(sock.fileno())
        self.tx = bytearray(CAN_MTU)
        _TX_HEADER.pack_into(self.tx, 0, cmd_id, 8)
        self.offset = 0.0               # wall - loop clock
        self._offset_due = -math.inf

    def _setup_mmsg(self, fd: int) -> None:
        """The ``struct mmsghdr`` array over :attr:`bufs` and one control buffer per frame."""
        cap = self.capacity
        self._fd = fd
        self._ctl = bytearray(_CTL_SIZE * cap)
        ctl_base = ctypes.addressof(ctypes.c_char.from_buffer(self._ctl))
        self._iovs = (_IoVec * cap)()
        self._mm = (_MMsgHdr * cap)()
        self._pins = [(ctypes.c_char * CANFD_MTU).from_buffer(b) for b in self.bufs]
        for i in range(cap):
            self._iovs[i].base = ctypes.addressof(self._pins[i])
            self._iovs[i].len = CANFD_MTU
            h = self._mm[i].hdr
            h.iov = ctypes.pointer(self._iovs[i])
            h.iovlen = 1
            h.control = ctl_base + i * _CTL_SIZE
            h.controllen = _CTL_SIZE
        self._mm_addr = ctypes.addressof(self._mm)
        # Views made once: reading a ctypes sub-structure builds a new object each time, and
        # the drain must not allocate per frame.
        self._hdrs = [self._mm[i] for i in range(cap)]
        self._msghdrs = [m.hdr for m in self._hdrs]

    def _drain_mmsg(self) -> int:
        """One non-blocking ``recvmmsg``: every queued frame with its stamp (raises OSError)."""
        n = _RECVMMSG(self._fd, self._mm_addr, self.capacity, socket.MSG_DONTWAIT, None)
        if n < 0:
            err = ctypes.get_errno()
            if err == errno.EAGAIN or err == errno.EINTR:
                return 0
            raise OSError(err, f"recvmmsg: {errno.errorcode.get(err, err)}")
        if n == 0:  # a stream's end (the peer of a socketpair is gone); never on CAN_RAW
            raise OSError(errno.ECONNRESET, "recvmmsg: end of stream, the peer closed it")
        ctl = self._ctl
        hdrs = self._hdrs
        msghdrs = self._msghdrs
        sizes = self.sizes
        stamps = self.stamps
        for i in range(n):
            size = hdrs[i].len
            if not size:  # end of stream: recvmmsg reports it as empty datagrams
                for j in range(i, n):
                    msghdrs[j].controllen = _CTL_SIZE
                if i:
                    return i  # hand over what came first; the next drain reports the end
                raise OSError(errno.ECONNRESET, "recvmmsg: end of stream, the peer closed it")
            sizes[i] = size
            h = msghdrs[i]
            end = h.controllen
            h.controllen = _CTL_SIZE        # the kernel wrote the length it used
            base = i * _CTL_SIZE
            end += base
            off = base
            ts = 0.0
            while off + _CMSG_DATA <= end:
                clen, level, kind = _CMSG_HEAD.unpack_from(ctl, off)
                if clen < _CMSG_DATA:
                    break
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, ns = _TS.unpack_from(ctl, off + _CMSG_DATA)
                    ts = sec + ns * 1e-9
                off += (clen + _CMSG_ALIGN) & ~_CMSG_ALIGN
            stamps[i] = ts
        return n

    @property
    def uses_recvmmsg(self) -> bool:
        """True when one ``recvmmsg`` drains the socket (else a ``recvmsg_into`` loop)."""
        return self._mm is not None

    def drain(self, timeout: float) -> int:
        """Wait up to *timeout* s for a frame, then take everything queued (at most
        ``capacity``) without blocking; the number of frames now in the buffers."""
        if timeout > 0.0 and self._poll is not None and not self._poll.poll(
                math.ceil(timeout * 1e3)):
            return 0
        if self._mm is not None:
            return self._drain_mmsg()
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
            if not nbytes:
                if n:
                    break  # hand over what came first; the next drain reports the end
                raise OSError(errno.ECONNRESET, "recvmsg: end of stream, the peer closed it")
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

"""``otsm-trace record``: every frame on the bus -> an MCAP file Foxglove can plot.

Process layout (the writer never shares a process with a 1 ms loop):

* the **receive thread** blocks in the socket and puts ``(t_ns, can.Message)`` into a bounded
  queue; when the queue is full the frame is counted as dropped (never blocks the socket);
* the **main thread** decodes (:func:`otsm_rt.codec.decode`, the only decoder), converts to
  JSON and writes MCAP in small chunks (:class:`~otsm_tools.trace.mcap_io.TraceWriter`); it also
  handles SIGTERM/SIGINT, which finish the file properly (last chunk, summary, indexes).

Nothing is lost silently (see :mod:`otsm_tools.trace.integrity` for how a trace says so):

* on a stop the receive thread **drains** the socket until it is empty (``--drain-s`` bounds
  it) before the file is closed: a recorder stalled behind real-time loops has seconds of
  frames queued in its socket, all received before the stop;
* the socket buffer is sized for seconds of a fully loaded bus (SO_RCVBUFFORCE where permitted,
  else SO_RCVBUF; what the kernel granted is logged and recorded);
* the kernel's drop count is read exactly at the stop (SO_MEMINFO), not only as SO_RXQ_OVFL on
  a later frame; every loss, kernel or queue, is a ``/recorder/loss`` message where it
  happened, and ``recording_end`` says ``complete`` or why not;
* the CLI runs the recorder at SCHED_FIFO below the control loops (:func:`default_priority`),
  so they preempt it but ordinary processes do not starve it.

Timestamps (log time of every message = the frame's receive time, ns since the Unix epoch):

* SocketCAN: python-can's socketcan backend enables ``SO_TIMESTAMPNS`` on its socket; the kernel
  stamps each frame with CLOCK_REALTIME when the driver hands it to the network stack (software
  RX timestamp), and python-can turns that into ``msg.timestamp`` (float seconds, ~0.24 us
  resolution at today's epoch). python-can never asks for hardware timestamps. The recorder
  therefore reads the socket itself (``recvmsg`` on python-can's configured socket, frames
  parsed with python-can's own ``dissect_can_frame``), which keeps the kernel's exact
  nanoseconds, adds ``SO_RXQ_OVFL`` so frames the *kernel* dropped because the socket buffer
  overflowed are counted too, and with ``--timestamps hardware`` asks for ``SO_TIMESTAMPING``
  raw hardware stamps (used when the driver fills them, else the software stamp, counted).
  Hardware stamps run on the controller's clock, not CLOCK_REALTIME, so never mix them with
  another recorder's software stamps.
* other python-can interfaces (``virtual`` in tests): ``msg.timestamp`` as the backend sets it
  (virtual: ``time.time()`` at send).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import platform
import queue
import select
import signal
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import can

from otsm_rt import codec
from otsm_rt.codec import MsgType, Reject
from otsm_tools.trace import schemas as ts
from otsm_tools.trace.frames import Gate
from otsm_tools.trace.integrity import LOSS_SCHEMA, LOSS_SCHEMA_NAME, TOPIC_LOSS
from otsm_tools.trace.mcap_io import DEFAULT_CHUNK_SIZE, TraceError, TraceWriter
from otsm_tools.trace.reference import ReferenceFollower

NS = 1_000_000_000
RATE_LIMIT_NS = NS  # at most one /log line per key and second of receive time
DEFAULT_QUEUE = 200_000
#: Socket receive buffer asked for (the kernel doubles it for its bookkeeping). A queued classic
#: CAN frame costs one sk_buff, FRAME_TRUESIZE bytes of the buffer (measured: see
#: seconds_buffered); a fully loaded 1 Mbit/s bus carries FULL_BUS_FPS 8-byte frames a second.
DEFAULT_RCVBUF = 32 << 20
FRAME_TRUESIZE = 768
FULL_BUS_FPS = 8_000
#: On SIGTERM/SIGINT the socket is drained until empty, for at most this long.
DEFAULT_DRAIN_S = 5.0
#: Without a config naming the loops' priority: SCHED_FIFO 70, below the shipped loops' 80.
DEFAULT_PRIORITY = 70
PRIORITY_BELOW_LOOPS = 10


class LossMark:
    """A queue item that is not a frame: *lost* frames (of *kind*) before the next one."""

    __slots__ = ("kind", "lost", "total")

    def __init__(self, kind: str, lost: int, total: int) -> None:
        self.kind = kind
        self.lost = lost
        self.total = total


# ----------------------------------------------------------------------------- axis models


@dataclasses.dataclass
class AxisModel:
    """What the recorder needs to derive x1, x2, s and the regime for one axis."""

    node_id: int
    law: Any  # otsm_rt.laws.Law
    setpoint_position: float = 0.0
    setpoint_velocity: float = 0.0
    period_s: float = 0.001
    source: str = "defaults"
    limits: Any = None  # otsm_rt.config.LimitsConfig: set points the controller refuses

    @classmethod
    def from_controller_config(cls, cfg: Any, source: str) -> AxisModel:
        from otsm_rt import laws

        return cls(
            node_id=cfg.node_id,
            law=laws.make_law(cfg.law, cfg.mass, cfg.force_bound),
            setpoint_position=cfg.setpoint.position,
            setpoint_velocity=cfg.setpoint.velocity,
            period_s=cfg.period_s,
            source=source,
            limits=cfg.limits,
        )

    @classmethod
    def default(cls, node_id: int) -> AxisModel:
        """The reference example (alpha = 0.6, m = 0.1, U = 1), from the config defaults."""
        from otsm_rt import config

        cfg = config.controller_config_from_dict({"axis": {"node_id": node_id}})
        return cls.from_controller_config(cfg, "defaults (reference example)")


class _AxisState:
    """Per-axis live state of the recorder (reference and pairing, s per counter, last status)."""

    __slots__ = ("model", "ref", "enc_s", "last_enc_ns", "tracker", "cstate", "cfaults",
                 "cregime", "estate", "eflags", "emissed", "safe", "cmd_fault", "counts")

    def __init__(self, model: AxisModel) -> None:
        from otsm_rt.regime import RegimeTracker

        self.model = model
        self.ref = ReferenceFollower(model.setpoint_position, model.setpoint_velocity,
                                     model.limits)
        self.enc_s: list[float] = [math.nan] * 16
        self.last_enc_ns: int | None = None
        window = max(2, int(round(0.1 / model.period_s)))
        self.tracker = RegimeTracker(window)
        self.cstate: int | None = None
        self.cfaults = 0
        self.cregime: int | None = None
        self.estate: int | None = None
        self.eflags = 0
        self.emissed = 0
        self.safe: bool | None = None
        self.cmd_fault = False
        self.counts: dict[tuple[str, int], int] = {}


# ----------------------------------------------------------------------------- write path


class FrameRecorder:
    """Turns received frames into MCAP messages: raw, decoded (+ derived), rejected, /log.

    This is the whole write path; the live recorder, the self-test and the tests' synthetic
    traces all go through :meth:`record`.
    """

    def __init__(
        self,
        writer: TraceWriter,
        models: Mapping[int, AxisModel] | None = None,
        *,
        name: str = "otsm-trace",
    ) -> None:
        self.writer = writer
        self.models = dict(models or {})
        self.name = name
        self.axes: dict[int, _AxisState] = {}
        self.frames = 0
        self.decoded = 0
        self.rejected: dict[str, int] = {}
        self._rate: dict[Any, tuple[int, int]] = {}
        w = writer
        self._raw = w.channel(ts.TOPIC_RAW, ts.RAW_SCHEMA_NAME, ts.RAW_SCHEMA)
        self._rej = w.channel(ts.TOPIC_REJECTED, ts.REJECTED_SCHEMA_NAME, ts.REJECTED_SCHEMA)
        self._log = w.channel(ts.TOPIC_LOG, ts.LOG_SCHEMA_NAME, ts.LOG_SCHEMA)
        self._decoded: dict[int, int] = {}  # arbitration id -> channel id
        self._loss: int | None = None  # the /recorder/loss channel, made at the first loss
        self._dumps = ts.dumps
        self._raw_dict = ts.raw_dict
        self.gate = Gate()
        self._judge = self.gate.judge

    # -- public ---------------------------------------------------------------------------

    def record(self, msg: can.Message, t_ns: int | None = None) -> None:
        """Write one received frame (``t_ns``: receive time; default ``msg.timestamp``)."""
        if t_ns is None:
            t_ns = int(round(msg.timestamp * NS))
        self.frames += 1
        write = self.writer.write
        dumps = self._dumps
        write(self._raw, t_ns, dumps(self._raw_dict(msg)))
        frame, reason, detail, stage = self._judge(msg)
        if reason is not None:
            self._rejected(msg, t_ns, reason, detail, stage)
            if frame is None:
                return
        self.decoded += 1
        aid = msg.arbitration_id
        node = aid >> 5
        mtype = frame.msg_type
        axis = self.axes.get(node)
        if axis is None:
            axis = self._axis(node)
        d = ts.CONVERTERS[mtype](frame, node)
        handler = _DERIVE.get(mtype)
        if handler is not None:
            handler(self, axis, frame, d, t_ns, reason is None)
        cid = self._decoded.get(aid)
        if cid is None:
            topic = ts.decoded_topic(node, mtype)
            cid = self.writer.channel(topic, ts.frame_schema_name(mtype), ts.frame_schema(mtype),
                                      {"node": str(node), "arbitration_id": f"0x{aid:03X}"})
            self._decoded[aid] = cid
        write(cid, t_ns, dumps(d))

    def loss(self, t_ns: int, mark: LossMark) -> None:
        """A ``/recorder/loss`` message (and a /log warning): frames lost before ``t_ns``."""
        cid = self._loss
        if cid is None:
            cid = self._loss = self.writer.channel(TOPIC_LOSS, LOSS_SCHEMA_NAME, LOSS_SCHEMA)
        self.writer.write(cid, t_ns, self._dumps(
            {"kind": mark.kind, "lost": mark.lost, "total": mark.total}))
        where = "socket buffer overflowed" if mark.kind == "kernel" else "recorder queue full"
        self.log(t_ns, ts.LOG_ERROR, f"recorder lost {mark.lost} frames ({where}; {mark.total} "
                 f"{mark.kind} losses so far): the trace is incomplete here, not the bus",
                 file=TOPIC_LOSS, key=("loss", mark.kind))

    def log(self, t_ns: int, level: int, message: str, name: str | None = None,
            file: str = "", key: Any = None) -> None:
        """A foxglove.Log line; with ``key``, at most one per second of receive time."""
        if key is not None:
            last = self._rate.get(key)
            if last is not None and t_ns - last[0] < RATE_LIMIT_NS:
                self._rate[key] = (last[0], last[1] + 1)
                return
            suppressed = last[1] if last is not None else 0
            self._rate[key] = (t_ns, 0)
            if suppressed:
                message = f"{message} ({suppressed} similar suppressed)"
        self.writer.write(self._log, t_ns, ts.dumps(
            ts.log_dict(t_ns, level, message, name or self.name, file, 0)))

    # -- internals ------------------------------------------------------------------------

    def _axis(self, node: int) -> _AxisState:
        model = self.models.get(node)
        if model is None:
            model = AxisModel.default(node)
            self.models[node] = model
        axis = self.axes[node] = _AxisState(model)
        return axis

    def _rejected(self, msg: can.Message, t_ns: int, reason: Reject, detail: str,
                  stage: str) -> None:
        rname = reason.name if isinstance(reason, Reject) else str(reason)
        self.rejected[rname] = self.rejected.get(rname, 0) + 1
        self.writer.write(self._rej, t_ns, self._dumps(
            ts.rejected_dict(msg, int(reason), rname, detail, stage)))
        level = ts.LOG_ERROR if reason == Reject.ERROR_FRAME else ts.LOG_WARNING
        self.log(t_ns, level, f"rejected frame {rname}: {detail} "
                 f"({self.rejected[rname]} so far)", file=ts.TOPIC_REJECTED,
                 key=("rejected", rname))


def _derive_encoder(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                    t_ns: int, accepted: bool) -> None:
    x1, x2 = axis.ref.error(f.position, f.velocity, t_ns)
    s = axis.model.law.surface(x1, x2)
    d["x1"] = x1
    d["x2"] = x2
    d["s"] = s
    last = axis.last_enc_ns
    if last is not None:
        d["period_us"] = (t_ns - last) / 1000.0
    axis.last_enc_ns = t_ns
    if not accepted:
        return  # a receiver drops it (repeated/out-of-sequence counter): nothing answers it
    axis.ref.encoder(f.counter, t_ns)
    axis.enc_s[f.counter] = s


def _derive_command(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                    t_ns: int, accepted: bool) -> None:
    t_enc = axis.ref.command(f.answers, f.safe, t_ns, paired=accepted)
    if t_enc is not None:
        d["latency_us"] = (t_ns - t_enc) / 1000.0
        s = axis.enc_s[f.answers]
        d["s"] = s
        if not f.safe:
            axis.tracker.update(s, f.force)
            reg = axis.tracker.regime
            d["regime"] = int(reg)
            d["regime_name"] = getattr(reg, "name", str(reg))
    node = d["node"]
    topic = f"/axis{node}/command"
    if f.safe != axis.safe:
        if axis.safe is not None or f.safe:
            rec.log(t_ns, ts.LOG_INFO if not f.safe else ts.LOG_WARNING,
                    f"axis{node}: commands {'SAFE (u = 0)' if f.safe else 'active again'}",
                    name=f"axis{node}/controller", file=topic)
        axis.safe = f.safe
    if f.fault and not axis.cmd_fault:
        rec.log(t_ns, ts.LOG_ERROR, f"axis{node}: command carries the fault flag",
                name=f"axis{node}/controller", file=topic)
    axis.cmd_fault = f.fault


def _derive_setpoint(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                     t_ns: int, accepted: bool = True) -> None:
    if not accepted:
        return  # a receiver drops it (its sequence): the controller never saw it
    node = d["node"]
    if axis.ref.setpoint(f.position, f.velocity, t_ns):
        rec.log(t_ns, ts.LOG_INFO, f"axis{node}: set-point position {f.position:g} velocity "
                f"{f.velocity:g}", name=f"axis{node}/host", file=f"/axis{node}/setpoint")
        axis.tracker.reset()
    elif axis.ref.refused is not None:
        rec.log(t_ns, ts.LOG_WARNING, f"axis{node}: set point refused by the controller's "
                f"limits: {axis.ref.refused}", name=f"axis{node}/host",
                file=f"/axis{node}/setpoint")


def _derive_control(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                    t_ns: int, accepted: bool = True) -> None:
    node = d["node"]
    rec.log(t_ns, ts.LOG_INFO, f"axis{node}: control {d['command_name']} -> {d['target_name']}",
            name=f"axis{node}/host", file=f"/axis{node}/control")


def _derive_cstatus(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                    t_ns: int, accepted: bool = True) -> None:
    node = d["node"]
    name, topic = f"axis{node}/controller", f"/axis{node}/controller_status"
    st = int(f.state)
    if st != axis.cstate:
        old = "-" if axis.cstate is None else ts.enum_name(codec.State, axis.cstate)
        lvl = ts.LOG_ERROR if st == codec.State.FAULT else ts.LOG_INFO
        rec.log(t_ns, lvl, f"axis{node} controller: {old} -> {d['state_name']}",
                name=name, file=topic)
        axis.cstate = st
    faults = int(f.faults)
    new = faults & ~axis.cfaults
    gone = axis.cfaults & ~faults
    if new:
        rec.log(t_ns, ts.LOG_ERROR, f"axis{node} controller fault: "
                f"{ts.enum_name(codec.Fault, new)} (faults now {d['faults_name'] or 'none'})",
                name=name, file=topic)
    if gone:
        rec.log(t_ns, ts.LOG_INFO, f"axis{node} controller faults cleared: "
                f"{ts.enum_name(codec.Fault, gone)}", name=name, file=topic)
    axis.cfaults = faults
    rg = int(f.regime)
    if rg != axis.cregime:
        if axis.cregime is not None:
            rec.log(t_ns, ts.LOG_INFO, f"axis{node} regime: {d.get('regime_name', rg)}",
                    name=name, file=topic, key=(node, "regime"))
        axis.cregime = rg


def _derive_count(kind: str, enum_field: str, level: int) -> Callable[..., None]:
    def derive(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
               t_ns: int, accepted: bool = True) -> None:
        node = d["node"]
        key = (kind, int(getattr(f, enum_field)))
        prev = axis.counts.get(key)
        axis.counts[key] = f.count
        if prev is not None and f.count > prev:
            who = "emulator" if kind == "fault" else "controller"
            rec.log(t_ns, level, f"axis{node} {who}: {kind} {d[enum_field + '_name']} count "
                    f"{f.count} (+{f.count - prev})", name=f"axis{node}/{who}",
                    file=f"/axis{node}/{'emulator_faults' if kind == 'fault' else 'controller_rejects'}",
                    key=(node, key))

    return derive


def _derive_estatus(rec: FrameRecorder, axis: _AxisState, f: Any, d: dict[str, Any],
                    t_ns: int, accepted: bool = True) -> None:
    node = d["node"]
    name, topic = f"axis{node}/emulator", f"/axis{node}/emulator_status"
    st = int(f.state)
    if st != axis.estate:
        old = "-" if axis.estate is None else ts.enum_name(codec.EmuState, axis.estate)
        lvl = ts.LOG_INFO if st in (codec.EmuState.INIT, codec.EmuState.RUNNING,
                                    codec.EmuState.STOPPED) else ts.LOG_WARNING
        rec.log(t_ns, lvl, f"axis{node} emulator: {old} -> {d['state_name']}",
                name=name, file=topic)
        axis.estate = st
    flags = int(f.flags)
    if flags != axis.eflags:
        rec.log(t_ns, ts.LOG_WARNING if flags else ts.LOG_INFO,
                f"axis{node} emulator flags: {d['flags_name'] or 'none'}", name=name, file=topic)
        axis.eflags = flags
    if f.missed_periods > axis.emissed:
        rec.log(t_ns, ts.LOG_WARNING, f"axis{node} emulator missed periods: {f.missed_periods} "
                f"(+{f.missed_periods - axis.emissed}), lateness max {f.lateness_max_us} us",
                name=name, file=topic, key=(node, "missed"))
    axis.emissed = f.missed_periods


_DERIVE: dict[MsgType, Callable[..., None]] = {
    MsgType.ENCODER: _derive_encoder,
    MsgType.FORCE_COMMAND: _derive_command,
    MsgType.SETPOINT: _derive_setpoint,
    MsgType.CONTROL: _derive_control,
    MsgType.CONTROLLER_STATUS: _derive_cstatus,
    MsgType.CONTROLLER_REJECTS: _derive_count("rejects", "reason", ts.LOG_WARNING),
    MsgType.EMULATOR_STATUS: _derive_estatus,
    MsgType.EMULATOR_FAULTS: _derive_count("fault", "kind", ts.LOG_WARNING),
}


# ----------------------------------------------------------------------------- sources

SOL_CAN_RAW = 101
CAN_RAW_FD_FRAMES = 5
SO_TIMESTAMPNS = 35
SO_TIMESTAMPING = 37
SO_RXQ_OVFL = 40
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
SO_MEMINFO = 55
SK_MEMINFO_DROPS = 8
_MEMINFO_VARS = 9
SOF_TIMESTAMPING_RX_HARDWARE = 1 << 2
SOF_TIMESTAMPING_RX_SOFTWARE = 1 << 3
SOF_TIMESTAMPING_SOFTWARE = 1 << 4
SOF_TIMESTAMPING_RAW_HARDWARE = 1 << 6
_TIMESPEC = struct.Struct("@qq")
_TIMESPEC3 = struct.Struct("@qqqqqq")
_U32 = struct.Struct("@I")
CANFD_MTU = 72


class SocketcanSource:
    """Reads python-can's SocketCAN socket directly: exact ns stamps, kernel drop counter.

    See the module docstring for why. The socket (bind, filters, error-frame mask) stays as
    python-can configured it.
    """

    def __init__(self, bus: Any, timestamps: str = "software",
                 rcvbuf: int = DEFAULT_RCVBUF) -> None:
        from can.interfaces.socketcan.socketcan import dissect_can_frame

        self.bus = bus
        self.sock: socket.socket = bus.socket
        self._dissect = dissect_can_frame
        self.channel = getattr(bus, "channel", None) or getattr(bus, "channel_info", "")
        self.kernel_drops = 0
        self.hw_stamps = 0
        self.sw_stamps = 0
        self.notes: list[str] = []
        self.timestamps = timestamps
        s = self.sock
        with contextlib.suppress(OSError):
            s.setsockopt(SOL_CAN_RAW, CAN_RAW_FD_FRAMES, 1)
        self.rcvbuf_requested = rcvbuf
        self.rcvbuf_how = self._size_rcvbuf(rcvbuf)
        self.rcvbuf = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        try:
            s.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
            self.drop_counter = True
        except OSError as exc:
            self.drop_counter = False
            self.notes.append(f"SO_RXQ_OVFL unavailable ({exc}): kernel drops not counted")
        s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        if timestamps == "hardware":
            flags = (SOF_TIMESTAMPING_RX_HARDWARE | SOF_TIMESTAMPING_RAW_HARDWARE
                     | SOF_TIMESTAMPING_RX_SOFTWARE | SOF_TIMESTAMPING_SOFTWARE)
            try:
                s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPING, flags)
            except OSError as exc:
                self.notes.append(f"SO_TIMESTAMPING refused ({exc}): software timestamps")
        self._anc = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_U32.size) + \
            socket.CMSG_SPACE(_TIMESPEC3.size) + 64
        s.settimeout(None)
        s.setblocking(True)

    def _size_rcvbuf(self, want: int) -> str:
        """SO_RCVBUFFORCE (CAP_NET_ADMIN: past net.core.rmem_max), else SO_RCVBUF (capped by
        rmem_max); returns how, and notes a buffer smaller than asked for."""
        s = self.sock
        try:
            s.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, want)
            return "SO_RCVBUFFORCE"
        except OSError as exc:
            refused = exc.strerror or str(exc)
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, want)
        got = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if got < 2 * want:
            self.notes.append(
                f"receive buffer {got} bytes, not the {2 * want} asked for: SO_RCVBUFFORCE "
                f"refused ({refused}), SO_RCVBUF is capped by net.core.rmem_max (raise it, or "
                "give the recorder CAP_NET_ADMIN)")
        return "SO_RCVBUF"

    def read_drops(self) -> int:
        """The socket's exact drop count now (sk_drops via SO_MEMINFO), not only as of the last
        frame that carried SO_RXQ_OVFL; kept in :attr:`kernel_drops`."""
        try:
            raw = self.sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO_VARS * 4)
        except OSError:
            return self.kernel_drops
        if len(raw) >= (SK_MEMINFO_DROPS + 1) * 4:
            drops = struct.unpack_from("@I", raw, SK_MEMINFO_DROPS * 4)[0]
            if drops > self.kernel_drops:
                self.kernel_drops = drops
        return self.kernel_drops

    def queued_bytes(self) -> int | None:
        """Bytes of frames waiting in the socket (SO_MEMINFO rmem_alloc), None if unknown."""
        try:
            raw = self.sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO_VARS * 4)
        except OSError:
            return None
        return struct.unpack_from("@I", raw, 0)[0] if len(raw) >= 4 else None

    def recv(self, timeout: float) -> tuple[int, can.Message] | None:
        """One frame, waiting up to ``timeout`` s (None if none came)."""
        r, _, _ = select.select([self.sock], [], [], timeout)
        if not r:
            return None
        return self._parse(*self.sock.recvmsg(CANFD_MTU, self._anc))

    def recv_batch(self, timeout: float, max_frames: int = 1024) -> list[tuple[int, can.Message]]:
        """Wait up to ``timeout`` s for a frame, then take every frame already queued.

        The kernel stamped each frame on arrival, so reading them in batches costs no timing
        accuracy -- only the socket buffer must hold a poll interval's worth (sized in
        ``__init__``; an overflow is counted by SO_RXQ_OVFL).
        """
        r, _, _ = select.select([self.sock], [], [], timeout)
        if not r:
            return []
        out: list[tuple[int, Any]] = []
        recvmsg, anc, parse = self.sock.recvmsg, self._anc, self._parse
        for _ in range(max_frames):
            try:
                item = recvmsg(CANFD_MTU, anc, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            before = self.kernel_drops
            frame = parse(*item)
            if self.kernel_drops != before:  # the kernel dropped frames just before this one
                lost = self.kernel_drops - before
                out.append((frame[0], LossMark("kernel", lost, self.kernel_drops)))
            out.append(frame)
        return out

    def _parse(self, cf: bytes, anc: list[tuple[int, int, bytes]], flags: int, addr: Any
               ) -> tuple[int, can.Message]:
        t_sw = t_hw = 0
        for level, typ, data in anc:
            if level != socket.SOL_SOCKET:
                continue
            if typ == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(data)
                t_sw = sec * NS + nsec
            elif typ == SO_RXQ_OVFL and len(data) >= _U32.size:
                # the socket's own sk_drops since it was opened (all of them ours)
                self.kernel_drops = _U32.unpack_from(data)[0]
            elif typ == SO_TIMESTAMPING and len(data) >= _TIMESPEC3.size:
                v = _TIMESPEC3.unpack_from(data)
                t_hw = v[4] * NS + v[5]
                if not t_sw:
                    t_sw = v[0] * NS + v[1]
        if t_hw and self.timestamps == "hardware":
            t_ns = t_hw
            self.hw_stamps += 1
        else:
            t_ns = t_sw or time.time_ns()
            self.sw_stamps += 1
        can_id, dlc, fdflags, data = self._dissect(cf)
        ext = bool(can_id & 0x80000000)
        msg = can.Message(
            timestamp=t_ns / NS,
            arbitration_id=can_id & (0x1FFFFFFF if ext else 0x7FF),
            is_extended_id=ext,
            is_remote_frame=bool(can_id & 0x40000000),
            is_error_frame=bool(can_id & 0x20000000),
            is_fd=len(cf) == CANFD_MTU,
            bitrate_switch=bool(fdflags & 0x01),
            error_state_indicator=bool(fdflags & 0x02),
            is_rx=not bool(flags & socket.MSG_DONTROUTE),
            dlc=dlc,
            data=data,
            channel=self.channel,
            check=False,
        )
        return t_ns, msg


class BusSource:
    """Any other python-can bus: ``msg.timestamp`` as the backend sets it."""

    kernel_drops = 0
    drop_counter = False
    notes: list[str] = []

    def __init__(self, bus: Any) -> None:
        self.bus = bus

    def recv(self, timeout: float) -> tuple[int, can.Message] | None:
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        return int(round(msg.timestamp * NS)), msg


class SelfTestSource:
    """Synthetic frames at ``rate_hz`` through the real write path (hidden ``--self-test-rate``).

    Why: python-can's ``virtual`` bus does not cross processes, and this host has no vcan; the
    SIGKILL test and the benchmark still need a recorder *process* with traffic. Each period
    (encoder rate = rate/2) carries an Encoder frame and the ForceCommand answering it, every
    50th period an EmulatorStatus and a ControllerStatus; timestamps are ``time.time_ns()``.
    """

    kernel_drops = 0
    drop_counter = False
    notes = ["self-test source: synthetic frames, no bus"]

    def __init__(self, rate_hz: float, node_id: int = 0, count: int | None = None) -> None:
        if not rate_hz > 0:
            raise ValueError(f"--self-test-rate must be > 0, got {rate_hz}")
        self.rate = float(rate_hz)
        self.node = node_id
        self.count = count
        self.generated = 0
        self._t0 = time.monotonic_ns()
        self._k = 0
        self._pending: list[can.Message] = []
        self._enc_ctr = codec.AliveCounter()
        self._cmd_ctr = codec.AliveCounter()
        self._st_ctr = codec.AliveCounter()
        self._cst_ctr = codec.AliveCounter()
        self._x, self._v, self._dt = -1.0, 0.0, 2.0 / self.rate

    def _period(self) -> list[can.Message]:
        """One control period of a bang-bang double integrator (m = 0.1, U = 1, alpha = 0.6)."""
        x, v, dt = self._x, self._v, self._dt
        s = x + 0.6 * 0.1 * v * abs(v)
        u = -1.0 if s > 0 else (1.0 if s < 0 else 0.0)
        self._v = v + u / 0.1 * dt
        self._x = x + v * dt
        c = self._enc_ctr.next()
        out = [
            codec.encode(codec.Encoder(max(-100.0, min(100.0, x)), max(-50.0, min(50.0, v)),
                                       0, c), self.node),
            codec.encode(codec.ForceCommand(u, c, False, False, self._cmd_ctr.next()), self.node),
        ]
        if self._k % 100 == 0:
            out.append(codec.encode(codec.EmulatorStatus(codec.EmuState.RUNNING, 0, 0, 0,
                                                         self._st_ctr.next()), self.node))
            out.append(codec.encode(codec.ControllerStatus(codec.State.ACTIVE, 0, 0, False, 0,
                                                           100, self._cst_ctr.next()), self.node))
        return out

    def recv(self, timeout: float) -> tuple[int, can.Message] | None:
        if self.count is not None and self.generated >= self.count:
            time.sleep(timeout)
            return None
        due = self._t0 + int(self.generated * NS / self.rate)
        now = time.monotonic_ns()
        if due > now:
            wait = (due - now) / NS
            if wait > timeout:
                time.sleep(timeout)
                return None
            if wait > 0.0002:
                time.sleep(wait)
        if not self._pending:
            self._pending = self._period()
            self._pending.reverse()
            self._k += 1
        msg = self._pending.pop()
        self.generated += 1
        t_ns = time.time_ns()
        msg.timestamp = t_ns / NS
        return t_ns, msg


# ----------------------------------------------------------------------------- metadata


def versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("otsm-rt", "python-can", "mcap", "numpy"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def host_info() -> dict[str, str]:
    u = platform.uname()
    return {"hostname": u.node, "system": u.system, "kernel": u.release, "machine": u.machine,
            "cpus": str(os.cpu_count() or 0)}


@dataclasses.dataclass
class LoadedConfig:
    path: str
    kind: str  # controller | plant | scenario
    text: str
    resolved: dict[str, Any]
    obj: Any


class RecordConfigError(Exception):
    """A --config/--scenario file that cannot be used (the message names file and key)."""


def load_config_file(path: str | os.PathLike[str]) -> LoadedConfig:
    """Load a controller, plant or scenario YAML, whichever it is (all three are tried)."""
    from otsm_rt import config

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise RecordConfigError(f"{p}: cannot read config file: {exc.strerror or exc}") from exc
    try:
        raw, _ = config.load_yaml(p)
    except config.ConfigError as exc:
        raise RecordConfigError(str(exc)) from exc
    keys = set(raw) if isinstance(raw, dict) else set()
    if keys & {"controller", "plant", "duration_s", "name", "description"}:
        order = ("scenario",)
    else:
        order = ("controller", "plant")
    errors = []
    for kind in order:
        try:
            if kind == "scenario":
                obj = config.load_scenario(p)
            elif kind == "controller":
                obj = config.load_controller_config(p)
            else:
                obj = config.load_plant_config(p)
        except config.ConfigError as exc:
            errors.append(f"as {kind} config: {exc}")
            continue
        if kind == "scenario":
            resolved = {"name": obj.name, "description": obj.description,
                        "duration_s": obj.duration_s, "controller": config.to_dict(obj.controller),
                        "plant": config.to_dict(obj.plant)}
        else:
            resolved = config.to_dict(obj)
        return LoadedConfig(str(p), kind, text, resolved, obj)
    raise RecordConfigError(f"{p}: not a valid otsm-rt config file: " + "; ".join(errors))


def models_from_configs(configs: Sequence[LoadedConfig]) -> dict[int, AxisModel]:
    models: dict[int, AxisModel] = {}
    for c in configs:
        ctrl = c.obj.controller if c.kind == "scenario" else (c.obj if c.kind == "controller"
                                                              else None)
        if ctrl is not None:
            models[ctrl.node_id] = AxisModel.from_controller_config(ctrl, c.path)
    return models


def write_config_metadata(writer: TraceWriter, configs: Sequence[LoadedConfig]) -> None:
    """``config/<i>`` records (file text + resolved config as JSON) and ``scenario``."""
    for i, c in enumerate(configs):
        writer.metadata(f"config/{i}", {"path": c.path, "kind": c.kind, "yaml": c.text,
                                        "resolved_json": json.dumps(c.resolved)})
        if c.kind == "scenario":
            writer.metadata("scenario", {"name": c.obj.name, "description": c.obj.description,
                                         "duration_s": str(c.obj.duration_s), "path": c.path})


def parse_meta(items: Iterable[str]) -> dict[str, str]:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or not k.strip():
            raise ValueError(f"--meta expects key=value, got {it!r}")
        out[k.strip()] = v
    return out


# ----------------------------------------------------------------------------- the recorder


@dataclasses.dataclass
class RecordResult:
    path: str
    frames: int = 0
    messages: int = 0
    dropped_queue: int = 0
    dropped_kernel: int = 0
    kernel_drops_counted: bool = False
    duration_s: float = 0.0
    rejected: dict[str, int] = dataclasses.field(default_factory=dict)
    max_queue: int = 0
    stop_reason: str = ""
    cpu_s: float = 0.0  # whole process (both threads, plus a self-test generator)
    writer_cpu_s: float = 0.0  # the writer thread: decode, JSON, MCAP, compression
    rx_cpu_s: float = 0.0  # the receive thread
    error: str = ""  # a write failure (the file holds what was written before it)
    notes: list[str] = dataclasses.field(default_factory=list)
    drained: int = 0  # frames read from the socket after the stop request
    drain_s: float = 0.0
    drain_end: str = ""  # empty | frame after the stop | time bound (N s) | not drained
    left_in_socket_bytes: int | None = None  # still queued when a bounded drain gave up
    rcvbuf: int | None = None  # bytes the kernel granted (None: not a socket)
    rcvbuf_how: str = ""

    @property
    def drops(self) -> int:
        return self.dropped_queue + self.dropped_kernel

    @property
    def complete(self) -> bool:
        """Nothing lost that the recorder could know of, the file finished, the drain done."""
        return not self.incomplete_why

    @property
    def incomplete_why(self) -> str:
        why = []
        if self.drops:
            why.append(f"{self.drops} frames lost by the recorder (queue {self.dropped_queue}, "
                       f"kernel {self.dropped_kernel})")
        if self.drain_end not in DRAIN_DONE:
            left = (f" with {self.left_in_socket_bytes} bytes still queued"
                    if self.left_in_socket_bytes else "")
            why.append(f"the stop drain did not empty the socket: {self.drain_end}{left}")
        if self.error:
            why.append(self.error)
        return "; ".join(why)

    def summary(self) -> str:
        kd = str(self.dropped_kernel) if self.kernel_drops_counted else "not counted"
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        rate = self.frames / self.duration_s if self.duration_s > 0 else 0.0
        verdict = "complete" if self.complete else f"INCOMPLETE: {self.incomplete_why}"
        return (f"otsm-trace record: {self.frames} frames ({rate:.0f}/s) -> {self.path} "
                f"({self.messages} messages) in {self.duration_s:.2f} s; dropped {self.drops} "
                f"(queue {self.dropped_queue}, kernel {kd}); drained {self.drained} at stop "
                f"({self.drain_end or 'n/a'}); rejected: {rej}; stopped by "
                f"{self.stop_reason}; trace {verdict}")


#: How a drain that left nothing behind ends ("" = nothing to drain: the source ended).
DRAIN_DONE = frozenset({"empty", "frame after the stop", ""})


def seconds_buffered(rcvbuf: int) -> float:
    """How long a granted receive buffer holds a fully loaded 1 Mbit/s bus (an estimate)."""
    return rcvbuf / (FRAME_TRUESIZE * FULL_BUS_FPS)


class Recorder:
    """One recording: a source (bus, or synthetic), a receive thread, the writer (caller's thread).

    ``run()`` returns when ``duration_s`` has elapsed, ``stop()`` was called, or SIGTERM/SIGINT
    arrived (signal handlers are installed only when run in the main thread). On a stop the
    receive thread drains the source until it is empty (frames stamped after the stop end it
    too; at most ``drain_s``), the writer writes everything queued, and only then is the file
    closed -- a frame on the bus before the stop is in the trace or counted as lost.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        source: Any,
        interface: str | None = None,
        channel: Any = None,
        duration_s: float | None = None,
        configs: Sequence[LoadedConfig] = (),
        meta: Mapping[str, str] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        queue_max: int = DEFAULT_QUEUE,
        argv: Sequence[str] | None = None,
        flush_interval_s: float = 1.0,
        poll_s: float = 0.005,
        drain_s: float = DEFAULT_DRAIN_S,
        realtime: Mapping[str, str] | None = None,
    ) -> None:
        self.out = Path(out)
        self.source = source
        self.interface = interface
        self.channel = channel
        self.duration_s = duration_s
        self.configs = list(configs)
        self.meta = dict(meta or {})
        self.queue_max = queue_max
        if not 0 <= poll_s <= 0.1:
            raise ValueError(f"poll interval must be within 0..100 ms, got {poll_s * 1e3:g} ms")
        if not (math.isfinite(drain_s) and drain_s >= 0):
            raise ValueError(f"drain time must be >= 0 seconds, got {drain_s:g}")
        self.poll_s = poll_s
        self.drain_s = drain_s
        self.realtime = dict(realtime or {})
        self.argv = list(argv) if argv is not None else list(sys.argv)
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._stop_ns = 0  # wall time of the stop request (frames stamped later end the drain)
        self._rx_stop = threading.Event()
        self._q: queue.SimpleQueue[tuple[int, Any]] = queue.SimpleQueue()
        self.dropped = 0
        self._unmarked_queue_drops = 0  # queue drops not yet announced by a LossMark
        self.rx_errors = 0
        self.rx_cpu_s = 0.0
        self.max_queue = 0
        self.drained = 0
        self.drain_end = ""
        self.drain_took_s = 0.0
        self.writer = TraceWriter(out, chunk_size=chunk_size, compression=compression,
                                  flush_interval_s=flush_interval_s)
        self.recorder = FrameRecorder(self.writer, models_from_configs(self.configs))
        try:
            self._write_metadata(chunk_size, compression)
        except OSError as exc:
            self.writer.abort()
            raise TraceError(out, f"cannot write: {exc.strerror or exc}") from exc

    def _write_metadata(self, chunk_size: int, compression: str) -> None:
        w = self.writer
        src = self.source
        rcvbuf = getattr(src, "rcvbuf", None)
        w.metadata("recording", {
            "interface": str(self.interface), "channel": str(self.channel),
            "started_utc": datetime.now(UTC).isoformat(timespec="microseconds"),
            "command": " ".join(self.argv), "pid": str(os.getpid()),
            "source": type(src).__name__,
            "timestamps": getattr(src, "timestamps", "backend (msg.timestamp)"),
            "chunk_size": str(chunk_size), "compression": compression,
            "kernel_drop_counter": str(bool(getattr(src, "drop_counter", False))),
            "rcvbuf_granted": str(rcvbuf) if rcvbuf is not None else "n/a",
            "rcvbuf_requested": str(getattr(src, "rcvbuf_requested", "n/a")),
            "rcvbuf_how": getattr(src, "rcvbuf_how", "n/a"),
            "rcvbuf_full_bus_s": f"{seconds_buffered(rcvbuf):.2f}" if rcvbuf else "n/a",
            "drain_s": f"{self.drain_s:g}",
            "queue_max": str(self.queue_max),
            "notes": "; ".join(getattr(src, "notes", []) or []),
        })
        if self.realtime:
            w.metadata("recorder_realtime", self.realtime)
        w.metadata("versions", versions())
        w.metadata("host", host_info())
        write_config_metadata(w, self.configs)
        axes = {str(n): {"law": m.law.describe(), "mass": m.law.mass,
                         "force_bound": m.law.force_bound, "alpha": m.law.alpha,
                         "setpoint_position": m.setpoint_position,
                         "setpoint_velocity": m.setpoint_velocity, "period_s": m.period_s,
                         "source": m.source}
                for n, m in self.recorder.models.items()}
        w.metadata("derived", {"axes_json": json.dumps(axes),
                               "default": "otsm alpha=0.6 mass=0.1 force_bound=1 (reference)"})
        if self.meta:
            w.metadata("user", self.meta)

    def stop(self, reason: str = "stop()") -> None:
        if not self._stop.is_set():
            self._stop_reason = reason
            self._stop_ns = time.time_ns()
            self._stop.set()

    def _rx_loop(self) -> None:
        recv = self.source.recv
        put = self._q.put
        qsize = self._q.qsize
        cap = self.queue_max
        stop = self._rx_stop
        cpu0 = time.thread_time()
        try:
            self._rx_body(recv, put, qsize, cap, stop)
            self._drain()
        finally:
            self.rx_cpu_s = time.thread_time() - cpu0

    def _rx_error(self, exc: BaseException) -> None:
        """Count a receive error, say so at 1, 10, 100 and every 1000th, back off 10 ms."""
        self.rx_errors += 1
        if self.rx_errors in (1, 10, 100) or self.rx_errors % 1000 == 0:
            print(f"otsm-trace record: receive error ({self.rx_errors}): {exc}", file=sys.stderr)
        time.sleep(0.01)

    def _offer(self, items: list[tuple[int, Any]]) -> None:
        """Queue what fits; count the rest as dropped and announce them before the next frame
        that does fit (a LossMark), so the trace says where it has a hole."""
        n = self._q.qsize()
        room = self.queue_max - n
        if self._unmarked_queue_drops and room > 0 and items:
            self._q.put((items[0][0], LossMark("queue", self._unmarked_queue_drops,
                                               self.dropped)))
            self._unmarked_queue_drops = 0
            room -= 1
            n += 1
        if len(items) > room:
            lost = sum(1 for _, m in items[max(room, 0):] if m.__class__ is not LossMark)
            self.dropped += lost
            self._unmarked_queue_drops += lost
            items = items[: max(room, 0)]
        n += len(items)
        if n > self.max_queue:
            self.max_queue = n
        put = self._q.put
        for it in items:
            put(it)

    def _rx_body(self, recv: Any, put: Any, qsize: Any, cap: int, stop: threading.Event
                 ) -> None:
        batch = getattr(self.source, "recv_batch", None)
        if batch is not None and self.poll_s > 0:
            self._rx_batches(batch, stop)
            return
        src = self.source
        offer = self._offer
        while not stop.is_set():
            before = src.kernel_drops
            try:
                item = recv(0.1)
            except (can.CanError, OSError) as exc:
                self._rx_error(exc)
                continue
            if item is None:
                continue
            after = src.kernel_drops
            if after != before:
                offer([(item[0], LossMark("kernel", after - before, after)), item])
            else:
                offer([item])

    def _rx_batches(self, batch: Any, stop: threading.Event) -> None:
        """Kernel-stamped sources: wake at most every ``poll_s`` and drain the socket."""
        sleep = time.sleep
        poll = self.poll_s
        offer = self._offer
        while not stop.is_set():
            try:
                items = batch(0.1)
            except (can.CanError, OSError) as exc:
                self._rx_error(exc)
                continue
            if not items:
                continue
            offer(items)
            if len(items) < 1024:
                sleep(poll)

    def _drain(self) -> None:
        """After the stop: read the source until it is empty, a frame stamped after the stop
        arrives, or ``drain_s`` passed. Everything read is queued for the writer."""
        src = self.source
        batch = getattr(src, "recv_batch", None)
        t0 = time.monotonic()
        deadline = t0 + self.drain_s
        until_ns = self._stop_ns or time.time_ns()
        end = "empty"
        n = 0
        while True:
            if time.monotonic() >= deadline:
                end = f"time bound ({self.drain_s:g} s)"
                break
            try:
                if batch is not None:
                    items = batch(0.0)
                else:
                    one = src.recv(0.0)
                    items = [one] if one is not None else []
            except (can.CanError, OSError) as exc:
                end = f"receive error ({exc})"
                break
            if not items:
                break
            n += sum(1 for _, m in items if m.__class__ is not LossMark)
            self._offer(items)
            if items[-1][0] > until_ns:
                end = "frame after the stop"
                break
        self.drained = n
        self.drain_end = end
        self.drain_took_s = time.monotonic() - t0

    def run(self) -> RecordResult:
        installed: list[tuple[int, Any]] = []
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                def handler(signum: int, frame: Any) -> None:
                    self.stop(signal.Signals(signum).name)
                installed.append((sig, signal.signal(sig, handler)))
        cpu0 = time.process_time()
        wcpu0 = time.thread_time()
        t0 = time.monotonic()
        deadline = t0 + self.duration_s if self.duration_s is not None else None
        rx = threading.Thread(target=self._rx_loop, name="otsm-trace-rx", daemon=True)
        rx.start()
        rcvbuf = getattr(self.source, "rcvbuf", None)
        self.recorder.log(time.time_ns(), ts.LOG_INFO, f"recording started: interface "
                          f"{self.interface} channel {self.channel}"
                          + (f"; receive buffer {rcvbuf} bytes granted "
                             f"({getattr(self.source, 'rcvbuf_how', '?')}, ~"
                             f"{seconds_buffered(rcvbuf):.1f} s of a fully loaded 1 Mbit/s bus)"
                             if rcvbuf else ""))
        self.ready.set()
        get = self._q.get
        get_nowait = self._q.get_nowait
        record = self.recorder.record
        loss = self.recorder.loss
        writer = self.writer
        Empty = queue.Empty

        def write(t_ns: int, msg: Any) -> None:
            if msg.__class__ is LossMark:
                loss(t_ns, msg)
            else:
                record(msg, t_ns)

        def write_queued(limit: float) -> int:
            """Write up to *limit* queued items without blocking; how many were written."""
            n = 0
            while n < limit:
                try:
                    t_ns, msg = get_nowait()
                except Empty:
                    break
                write(t_ns, msg)
                n += 1
            return n

        error = ""
        poll = self.poll_s
        stopping = False
        join_s = self.drain_s + 2.0
        try:
            while True:
                if poll > 0 or stopping:
                    # batches: the writer wakes ~1/poll times a second, not once per frame
                    if write_queued(5000) < 5000:
                        # never spin: at SCHED_FIFO a busy writer would starve the receive
                        # thread (same priority, one CPU) and the drain would never end
                        time.sleep(poll if not stopping else 0.001)
                else:
                    try:
                        t_ns, msg = get(timeout=0.05)
                    except Empty:
                        pass
                    else:
                        write(t_ns, msg)
                        write_queued(1999)  # drain a burst without re-checking the clock
                writer.maybe_flush()
                if not stopping:
                    if deadline is not None and time.monotonic() >= deadline \
                            and not self._stop.is_set():
                        self._stop_reason = f"--duration {self.duration_s:g} s"
                        self._stop_ns = time.time_ns()
                        self._stop.set()
                    if self._stop.is_set():
                        stopping = True  # the receive thread drains the socket, then ends
                        self._rx_stop.set()
                        rx_deadline = time.monotonic() + join_s
                elif (not rx.is_alive() or time.monotonic() >= rx_deadline) \
                        and self._q.qsize() == 0:
                    break
        except OSError as exc:  # disk full, file system gone: stop, say so, keep what is there
            error = f"{self.out}: write failed: {exc.strerror or exc}"
            self._stop_reason = "write error"
        finally:
            self._rx_stop.set()
            rx.join(timeout=join_s)
            for sig, old in installed:
                signal.signal(sig, old)
        if not error:
            try:
                write_queued(math.inf)  # what was received before the stop is written, not lost
            except OSError as exc:
                error = f"{self.out}: write failed: {exc.strerror or exc}"
        src = self.source
        read_drops = getattr(src, "read_drops", None)
        marked_kernel = int(getattr(src, "kernel_drops", 0))
        kernel = read_drops() if read_drops is not None else marked_kernel
        left = None
        if self.drain_end.startswith("time bound"):
            queued = getattr(src, "queued_bytes", None)
            left = queued() if queued is not None else None
        duration = time.monotonic() - t0
        result = RecordResult(
            path=str(self.out), frames=self.recorder.frames, messages=0,
            dropped_queue=self.dropped,
            dropped_kernel=kernel,
            kernel_drops_counted=bool(getattr(src, "drop_counter", False)),
            duration_s=duration, rejected=dict(self.recorder.rejected),
            max_queue=self.max_queue, stop_reason=self._stop_reason or "end",
            notes=list(getattr(src, "notes", []) or []),
            drained=self.drained, drain_s=self.drain_took_s,
            drain_end=self.drain_end or ("not drained" if rx.is_alive() else ""),
            left_in_socket_bytes=left, rcvbuf=getattr(src, "rcvbuf", None),
            rcvbuf_how=getattr(src, "rcvbuf_how", ""),
        )
        result.messages = writer.messages
        if error:
            result.error = error
            writer.abort()  # the mcap writer's state is unknown now: no summary over it
        else:
            try:
                now = time.time_ns()
                if kernel > marked_kernel:  # dropped after the last frame the socket queued
                    loss(now, LossMark("kernel", kernel - marked_kernel, kernel))
                if self._unmarked_queue_drops:
                    loss(now, LossMark("queue", self._unmarked_queue_drops, self.dropped))
                level = ts.LOG_INFO if result.complete else ts.LOG_ERROR
                self.recorder.log(now, level, result.summary())
                writer.metadata("recording_end", {
                    "frames": str(result.frames), "dropped_queue": str(result.dropped_queue),
                    "dropped_kernel": str(result.dropped_kernel)
                    if result.kernel_drops_counted else "not counted",
                    "lost": str(result.drops),
                    "complete": "true" if result.complete else "false",
                    "incomplete_why": result.incomplete_why,
                    "duration_s": f"{duration:.6f}", "stop_reason": result.stop_reason,
                    "stop_utc": datetime.fromtimestamp((self._stop_ns or now) / NS, UTC)
                    .isoformat(timespec="microseconds"),
                    "drained": str(result.drained), "drain_s": f"{result.drain_s:.6f}",
                    "drain_end": result.drain_end,
                    "left_in_socket_bytes": str(left) if left is not None else "n/a",
                    "rejected_json": json.dumps(result.rejected),
                    "max_queue": str(result.max_queue), "rx_errors": str(self.rx_errors),
                    "hw_timestamps": str(getattr(src, "hw_stamps", 0)),
                })
                result.messages = writer.messages
                writer.close()
            except OSError as exc:
                result.error = f"{self.out}: write failed: {exc.strerror or exc}"
                writer.abort()
        result.cpu_s = time.process_time() - cpu0
        result.writer_cpu_s = time.thread_time() - wcpu0
        result.rx_cpu_s = self.rx_cpu_s
        return result


# ----------------------------------------------------------------------------- priority


def default_priority(configs: Sequence[LoadedConfig]) -> int:
    """SCHED_FIFO priority for the recorder: PRIORITY_BELOW_LOOPS under the lowest loop
    priority of the given controller/plant configs (so the control loops always preempt it),
    DEFAULT_PRIORITY without one; never below 1 (still above every SCHED_OTHER process)."""
    prios = []
    for c in configs:
        objs = [c.obj.controller, c.obj.plant] if c.kind == "scenario" else [c.obj]
        for o in objs:
            rt = getattr(o, "realtime", None)
            p = getattr(rt, "priority", None)
            if rt is not None and getattr(rt, "enabled", True) and isinstance(p, int):
                prios.append(p)
    if not prios:
        return DEFAULT_PRIORITY
    return max(1, min(prios) - PRIORITY_BELOW_LOOPS)


def setup_priority(priority: int | None) -> dict[str, str]:
    """Run this process (its threads to come) at SCHED_FIFO ``priority``; None: leave it.

    Why: the loops it records run at SCHED_FIFO; an ordinary recorder is starved behind them
    (on one CPU for seconds), its socket overflows and the trace has holes. The loops are
    event-driven and idle most of the time, so a recorder just below them costs them nothing.
    Refused (no CAP_SYS_NICE / RLIMIT_RTPRIO, an RT-group cgroup): a warning on stderr, the
    recording goes on at the normal policy. Returns what it got, for the trace's metadata.
    """
    import logging
    import types

    from otsm_rt import rt

    if priority is None:
        return {"requested": "none", "sched": rt.policy_name(os.sched_getscheduler(0)),
                "priority": str(os.sched_getparam(0).sched_priority)}
    quiet = logging.getLogger("otsm.trace.realtime")
    quiet.propagate = False
    quiet.addHandler(logging.NullHandler())
    cfg = types.SimpleNamespace(enabled=True, priority=priority, mlockall=False, gc="off",
                                timer_slack_ns=None, cpus=None)
    report = rt.setup_realtime(cfg, quiet)
    out = {"requested": f"SCHED_FIFO/{priority}", "sched": report.sched,
           "priority": str(report.priority)}
    if report.warnings:
        out["warning"] = "; ".join(report.warnings)
        print(f"otsm-trace record: WARNING: cannot run at SCHED_FIFO/{priority} "
              f"({out['warning']}); recording at {report.sched}: the real-time loops may "
              "starve it and frames may be lost (counted)", file=sys.stderr, flush=True)
    return out


def open_source(interface: str | None, channel: Any, timestamps: str,
                bus_kwargs: Mapping[str, Any] | None = None,
                rcvbuf: int = DEFAULT_RCVBUF) -> tuple[Any, Any]:
    """Open the bus like every otsm-rt process (:func:`otsm_rt.bus.open_bus`, no filters)."""
    from otsm_rt.bus import open_bus

    kwargs = dict(bus_kwargs or {})
    bus = open_bus(None, interface, channel, **kwargs)
    if type(bus).__name__ == "SocketcanBus" and getattr(bus, "socket", None) is not None:
        return bus, SocketcanSource(bus, timestamps, rcvbuf)
    return bus, BusSource(bus)


def notifier() -> Any:
    """sd_notify READY/STOPPING for the bench and systemd (no-op without NOTIFY_SOCKET)."""
    try:
        from otsm_rt.sdnotify import Notifier
    except ImportError:  # pragma: no cover
        return None
    return Notifier()

"""``otsm-trace record``: every frame on the bus -> an MCAP file Foxglove can plot.

Process layout (the writer never shares a process with a 1 ms loop):

* the **receive thread** blocks in the socket and puts ``(t_ns, can.Message)`` into a bounded
  queue; when the queue is full the frame is counted as dropped (never blocks the socket);
* the **main thread** decodes (:func:`otsm_rt.codec.decode`, the only decoder), converts to
  JSON and writes MCAP in small chunks (:class:`~otsm_tools.trace.mcap_io.TraceWriter`); it also
  handles SIGTERM/SIGINT, which finish the file properly (last chunk, summary, indexes).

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
from otsm_tools.trace.mcap_io import DEFAULT_CHUNK_SIZE, TraceError, TraceWriter
from otsm_tools.trace.reference import ReferenceFollower

NS = 1_000_000_000
RATE_LIMIT_NS = NS  # at most one /log line per key and second of receive time
DEFAULT_QUEUE = 200_000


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

    def __init__(self, bus: Any, timestamps: str = "software", rcvbuf: int = 8 << 20) -> None:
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
        for opt in (getattr(socket, "SO_RCVBUFFORCE", 33), socket.SO_RCVBUF):
            try:
                s.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
                break
            except OSError:
                continue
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
        out = []
        recvmsg, anc, parse = self.sock.recvmsg, self._anc, self._parse
        for _ in range(max_frames):
            try:
                item = recvmsg(CANFD_MTU, anc, socket.MSG_DONTWAIT)
            except BlockingIOError:
                break
            out.append(parse(*item))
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

    @property
    def drops(self) -> int:
        return self.dropped_queue + self.dropped_kernel

    def summary(self) -> str:
        kd = str(self.dropped_kernel) if self.kernel_drops_counted else "not counted"
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items())) or "none"
        rate = self.frames / self.duration_s if self.duration_s > 0 else 0.0
        return (f"otsm-trace record: {self.frames} frames ({rate:.0f}/s) -> {self.path} "
                f"({self.messages} messages) in {self.duration_s:.2f} s; dropped {self.drops} "
                f"(queue {self.dropped_queue}, kernel {kd}); rejected: {rej}; "
                f"stopped by {self.stop_reason}")


class Recorder:
    """One recording: a source (bus, or synthetic), a receive thread, the writer (caller's thread).

    ``run()`` returns when ``duration_s`` has elapsed, ``stop()`` was called, or SIGTERM/SIGINT
    arrived (signal handlers are installed only when run in the main thread).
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
        self.poll_s = poll_s
        self.argv = list(argv) if argv is not None else list(sys.argv)
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._stop_reason = ""
        self._rx_stop = threading.Event()
        self._q: queue.SimpleQueue[tuple[int, can.Message]] = queue.SimpleQueue()
        self.dropped = 0
        self.rx_errors = 0
        self.rx_cpu_s = 0.0
        self.max_queue = 0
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
        w.metadata("recording", {
            "interface": str(self.interface), "channel": str(self.channel),
            "started_utc": datetime.now(UTC).isoformat(timespec="microseconds"),
            "command": " ".join(self.argv), "pid": str(os.getpid()),
            "source": type(src).__name__,
            "timestamps": getattr(src, "timestamps", "backend (msg.timestamp)"),
            "chunk_size": str(chunk_size), "compression": compression,
            "kernel_drop_counter": str(bool(getattr(src, "drop_counter", False))),
            "notes": "; ".join(getattr(src, "notes", []) or []),
        })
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
        finally:
            self.rx_cpu_s = time.thread_time() - cpu0

    def _rx_error(self, exc: BaseException) -> None:
        """Count a receive error, say so at 1, 10, 100 and every 1000th, back off 10 ms."""
        self.rx_errors += 1
        if self.rx_errors in (1, 10, 100) or self.rx_errors % 1000 == 0:
            print(f"otsm-trace record: receive error ({self.rx_errors}): {exc}", file=sys.stderr)
        time.sleep(0.01)

    def _rx_body(self, recv: Any, put: Any, qsize: Any, cap: int, stop: threading.Event
                 ) -> None:
        batch = getattr(self.source, "recv_batch", None)
        if batch is not None and self.poll_s > 0:
            self._rx_batches(batch, put, qsize, cap, stop)
            return
        while not stop.is_set():
            try:
                item = recv(0.1)
            except (can.CanError, OSError) as exc:
                self._rx_error(exc)
                continue
            if item is None:
                continue
            n = qsize()
            if n >= cap:
                self.dropped += 1
                continue
            if n > self.max_queue:
                self.max_queue = n
            put(item)

    def _rx_batches(self, batch: Any, put: Any, qsize: Any, cap: int,
                    stop: threading.Event) -> None:
        """Kernel-stamped sources: wake at most every ``poll_s`` and drain the socket."""
        sleep = time.sleep
        poll = self.poll_s
        while not stop.is_set():
            try:
                items = batch(0.1)
            except (can.CanError, OSError) as exc:
                self._rx_error(exc)
                continue
            if not items:
                continue
            n = qsize()
            room = cap - n
            if len(items) > room:
                self.dropped += len(items) - max(room, 0)
                items = items[: max(room, 0)]
            n += len(items)
            if n > self.max_queue:
                self.max_queue = n
            for it in items:
                put(it)
            if len(items) < 1024:
                sleep(poll)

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
        self.recorder.log(time.time_ns(), ts.LOG_INFO, f"recording started: interface "
                          f"{self.interface} channel {self.channel}")
        self.ready.set()
        get = self._q.get
        get_nowait = self._q.get_nowait
        record = self.recorder.record
        writer = self.writer
        Empty = queue.Empty
        error = ""
        poll = self.poll_s
        try:
            while True:
                if poll > 0:
                    # batches: the writer wakes ~1/poll times a second, not once per frame
                    n = 0
                    while n < 5000:
                        try:
                            t_ns, msg = get_nowait()
                        except Empty:
                            break
                        record(msg, t_ns)
                        n += 1
                    if n < 5000:
                        time.sleep(poll)
                else:
                    try:
                        t_ns, msg = get(timeout=0.05)
                    except Empty:
                        pass
                    else:
                        record(msg, t_ns)
                        for _ in range(2000):  # drain a burst without re-checking the clock
                            try:
                                t_ns, msg = get_nowait()
                            except Empty:
                                break
                            record(msg, t_ns)
                writer.maybe_flush()
                if self._stop.is_set():
                    break
                if deadline is not None and time.monotonic() >= deadline:
                    self._stop_reason = f"--duration {self.duration_s:g} s"
                    break
        except OSError as exc:  # disk full, file system gone: stop, say so, keep what is there
            error = f"{self.out}: write failed: {exc.strerror or exc}"
            self._stop_reason = "write error"
        finally:
            self._rx_stop.set()
            rx.join(timeout=2.0)
            for sig, old in installed:
                signal.signal(sig, old)
        if not error:
            try:
                while True:  # what was received before the stop is written, not lost
                    try:
                        t_ns, msg = get_nowait()
                    except Empty:
                        break
                    record(msg, t_ns)
            except OSError as exc:
                error = f"{self.out}: write failed: {exc.strerror or exc}"
        duration = time.monotonic() - t0
        result = RecordResult(
            path=str(self.out), frames=self.recorder.frames, messages=0,
            dropped_queue=self.dropped,
            dropped_kernel=int(getattr(self.source, "kernel_drops", 0)),
            kernel_drops_counted=bool(getattr(self.source, "drop_counter", False)),
            duration_s=duration, rejected=dict(self.recorder.rejected),
            max_queue=self.max_queue, stop_reason=self._stop_reason or "end",
            notes=list(getattr(self.source, "notes", []) or []),
        )
        result.messages = writer.messages
        if error:
            writer.abort()  # the mcap writer's state is unknown now: no summary over it
        else:
            try:
                level = ts.LOG_WARNING if result.drops else ts.LOG_INFO
                self.recorder.log(time.time_ns(), level, result.summary())
                writer.metadata("recording_end", {
                    "frames": str(result.frames), "dropped_queue": str(result.dropped_queue),
                    "dropped_kernel": str(result.dropped_kernel)
                    if result.kernel_drops_counted else "not counted",
                    "duration_s": f"{duration:.6f}", "stop_reason": result.stop_reason,
                    "rejected_json": json.dumps(result.rejected),
                    "max_queue": str(result.max_queue), "rx_errors": str(self.rx_errors),
                    "hw_timestamps": str(getattr(self.source, "hw_stamps", 0)),
                })
                result.messages = writer.messages
                writer.close()
            except OSError as exc:
                error = f"{self.out}: write failed: {exc.strerror or exc}"
                writer.abort()
        result.error = error
        result.cpu_s = time.process_time() - cpu0
        result.writer_cpu_s = time.thread_time() - wcpu0
        result.rx_cpu_s = self.rx_cpu_s
        return result


def open_source(interface: str | None, channel: Any, timestamps: str,
                bus_kwargs: Mapping[str, Any] | None = None) -> tuple[Any, Any]:
    """Open the bus like every otsm-rt process (:func:`otsm_rt.bus.open_bus`, no filters)."""
    from otsm_rt.bus import open_bus

    kwargs = dict(bus_kwargs or {})
    bus = open_bus(None, interface, channel, **kwargs)
    if type(bus).__name__ == "SocketcanBus" and getattr(bus, "socket", None) is not None:
        return bus, SocketcanSource(bus, timestamps)
    return bus, BusSource(bus)


def notifier() -> Any:
    """sd_notify READY/STOPPING for the bench and systemd (no-op without NOTIFY_SOCKET)."""
    try:
        from otsm_rt.sdnotify import Notifier
    except ImportError:  # pragma: no cover
        return None
    return Notifier()

"""The lean SocketCAN path against the generic one: same bytes out, same decisions, same rejects.

The codec is the one definition of the wire format; the lean path reaches it through its
byte-level halves. Here randomised frames (valid, corrupted, wrong length, remote, extended,
error, foreign, out of sequence) go through both paths -- ``ControllerCore.on_frames`` with
``can.Message`` objects, and :class:`otsm_rt.lean.LeanPort` from raw ``can_frame`` bytes -- into
two identical cores, and everything must agree: frames sent byte for byte, state, faults,
validator counts by reason and the last reason.
"""

from __future__ import annotations

import struct

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt import codec
from otsm_rt.codec import ControlCmd, MsgType, Target
from otsm_rt.config import ControllerConfig
from otsm_rt.controller import ControllerCore
from otsm_rt.lean import CAN_MTU, CANFD_MTU, LeanPort

NODE = 3
TS = struct.Struct("@ll")


class FakeSocket:
    """recvmsg_into/send of a CAN_RAW socket, from a list of (can_frame bytes, wall stamp)."""

    def __init__(self) -> None:
        self.queue: list[tuple[bytes, float]] = []
        self.sent: list[bytes] = []

    def recvmsg_into(self, buffers, ancbufsize, flags):
        if not self.queue:
            raise BlockingIOError
        raw, ts = self.queue.pop(0)
        buffers[0][:len(raw)] = raw
        sec = int(ts)
        anc = [(1, 35, TS.pack(sec, round((ts - sec) * 1e9)))] if ts else []
        return len(raw), anc, 0, None

    def send(self, data) -> int:
        self.sent.append(bytes(data))
        return len(data)


def raw_frame(msg: can.Message) -> bytes:
    """*msg* as the kernel hands it to a CAN_RAW socket (classic or FD ``can_frame``)."""
    cid = msg.arbitration_id
    if msg.is_extended_id:
        cid |= 0x80000000
    if msg.is_remote_frame:
        cid |= 0x40000000
    if msg.is_error_frame:
        cid |= 0x20000000
    data = bytes(msg.data)
    size = CANFD_MTU if msg.is_fd else CAN_MTU
    return (struct.pack("=IB3x", cid, len(data)) + data).ljust(size, b"\0")


def cores() -> tuple[ControllerCore, ControllerCore]:
    cfg = ControllerConfig(mass=0.1, force_bound=1.0, period_s=1e-3, node_id=NODE)
    return (ControllerCore(cfg, auto_enable=True), ControllerCore(cfg, auto_enable=True))


def feed_both(generic: ControllerCore, lean: ControllerCore, port: LeanPort, sock: FakeSocket,
              batch: list[can.Message], now: float) -> tuple[list[bytes], list[bytes]]:
    """One wake-up on each path; the frames each sends, as (id, data) bytes."""
    g = [struct.pack("=I", m.arbitration_id) + bytes(m.data)
         for m in generic.on_frames([(generic.arrival(m, now), m) for m in batch], now)]
    sock.queue = [(raw_frame(m), m.timestamp) for m in batch]
    n = port.drain(0.0)
    assert n == len(batch)
    out, w = port.feed(lean, n, now)
    lo = [struct.pack("=I", m.arbitration_id) + bytes(m.data) for m in out]
    if w >= 0:
        port.send_answer(w)
        lo.append(sock.sent[-1][:4] + sock.sent[-1][8:16])
    return g, lo


def encoder_msg(counter: int, x: float, v: float, ts: float) -> can.Message:
    m = codec.encode(codec.Encoder(x, v, 0, counter), NODE)
    m.timestamp = ts
    return m


@st.composite
def frame(draw: st.DrawFn, counter: int, ts: float) -> can.Message:
    """A frame a controller may meet: mostly valid Encoder frames, then every kind of bad one."""
    kind = draw(st.sampled_from(
        ["enc", "enc", "enc", "enc", "bad_crc", "short", "rtr", "ext", "err", "foreign",
         "setpoint", "control", "fd", "junk"]))
    x = draw(st.floats(-1.0, 1.0))
    v = draw(st.floats(-5.0, 5.0))
    c = draw(st.sampled_from([counter, counter, counter, (counter + 2) & 15,
                              (counter + 9) & 15, (counter - 1) & 15]))
    m = encoder_msg(c, x, v, ts)
    if kind == "bad_crc":
        m.data[0] ^= 1 << draw(st.integers(0, 7))
    elif kind == "short":
        m.data = m.data[:draw(st.integers(0, 7))]
        m.dlc = len(m.data)
    elif kind == "rtr":
        m = can.Message(arbitration_id=m.arbitration_id, is_extended_id=False,
                        is_remote_frame=True, dlc=0, timestamp=ts)
    elif kind == "ext":
        m.is_extended_id = True
    elif kind == "err":
        m = can.Message(arbitration_id=0x40, is_error_frame=True, is_extended_id=False,
                        data=bytes(8), timestamp=ts)
    elif kind == "foreign":
        m.arbitration_id = codec.frame_id(NODE + 1, MsgType.ENCODER)
    elif kind == "setpoint":
        m = codec.encode(codec.Setpoint(x / 2, 0.0, c), NODE)
        m.timestamp = ts
    elif kind == "control":
        cmd = draw(st.sampled_from([ControlCmd.ENABLE, ControlCmd.DISABLE,
                                    ControlCmd.CLEAR_FAULT]))
        m = codec.encode(codec.Control(cmd, Target.CONTROLLER, c), NODE)
        m.timestamp = ts
    elif kind == "fd":
        m.is_fd = True
    elif kind == "junk":
        m.data = bytearray(draw(st.binary(min_size=8, max_size=8)))
    return m


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_lean_path_matches_the_generic_path_frame_for_frame(data: st.DataObject) -> None:
    generic, lean = cores()
    sock = FakeSocket()
    port = LeanPort(sock, codec.frame_id(NODE, MsgType.FORCE_COMMAND), 64,
                    clock=lambda: 0.0, wall=lambda: 100.0)
    port.now()  # offset = wall - clock = 100
    generic.clock_offset = lean.clock_offset = port.offset
    now = 0.0
    counter = 0
    for _ in range(data.draw(st.integers(1, 12))):
        now += 1e-3
        size = data.draw(st.integers(1, 4))
        batch = [data.draw(frame((counter + k) & 15, 100.0 + now - 1e-4)) for k in range(size)]
        counter = (counter + size) & 15
        g, lo = feed_both(generic, lean, port, sock, batch, now)
        assert lo == g
        for attr in ("state", "faults", "cycles", "superseded", "stale", "foreign_frames",
                     "error_frames", "last_answered", "last_force"):
            assert getattr(lean, attr) == getattr(generic, attr), attr
        assert lean.validator.counts == generic.validator.counts
        assert lean.validator.last_reason == generic.validator.last_reason
        assert lean.validator.lost_frames == generic.validator.lost_frames


@settings(max_examples=300, deadline=None)
@given(force=st.floats(-1e6, 1e6, allow_nan=False), answers=st.integers(0, 15),
       safe=st.booleans(), fault=st.booleans(), counter=st.integers(0, 15),
       node=st.integers(0, codec.NODE_MAX))
def test_force_word_is_the_codecs_encoding(force, answers, safe, fault, counter, node) -> None:
    aid = codec.frame_id(node, MsgType.FORCE_COMMAND)
    w = codec.seal(codec.force_word(force, answers, safe, fault, counter), aid)
    msg = codec.encode(codec.ForceCommand(force, answers, safe, fault, counter), node)
    assert w.to_bytes(8, "little") == bytes(msg.data)
    assert codec.decode(codec.message(aid, w)) == codec.decode(msg)


@settings(max_examples=300, deadline=None)
@given(raw=st.binary(min_size=8, max_size=8), seal=st.booleans(),
       t=st.sampled_from([MsgType.ENCODER, MsgType.SETPOINT, MsgType.CONTROL]))
def test_check_data_and_word_reject_like_check(raw: bytes, seal: bool, t: MsgType) -> None:
    """Random payloads (half with a valid CRC): the byte-level checks give the message check's
    verdict, decoded frame and reject reason."""
    from otsm_rt.validate import RxValidator

    aid = codec.frame_id(NODE, t)
    w = int.from_bytes(raw, "little")
    if seal:
        w = codec.seal(w & ~0xFF, aid)
    data = w.to_bytes(8, "little")
    types = (MsgType.ENCODER, MsgType.SETPOINT, MsgType.CONTROL)
    a, b = RxValidator(NODE, types), RxValidator(NODE, types)
    ref = a.check(can.Message(arbitration_id=aid, is_extended_id=False, data=data))
    if t is MsgType.ENCODER:
        got = b.check_word(aid, data)
        assert (got >= 0) == (ref is not None)
        if ref is not None:
            assert codec.Encoder(*codec.encoder_fields(got)) == ref
    else:
        assert b.check_data(aid, memoryview(bytearray(data))) == ref
    assert (b.counts, b.last_reason, b.last_detail) == (a.counts, a.last_reason, a.last_detail)


def test_the_lean_path_is_chosen_on_socketcan_only() -> None:
    """Auto selection: python-can's SocketCAN bus (it has the raw socket), no other backend."""
    from otsm_rt.lean import lean_capable

    class SocketcanBus:  # the name and the socket attribute are what the choice looks at
        socket = FakeSocket()

    bus = can.Bus(interface="virtual", channel="otsm-lean-choice")
    try:
        assert not lean_capable(bus)
    finally:
        bus.shutdown()
    assert lean_capable(SocketcanBus())  # type: ignore[arg-type]


# ------------------------------------------------------------ the real kernel path, on the host
import socket  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from otsm_rt.controller import LoopHooks, run  # noqa: E402
from otsm_rt.lean import FrameSocketBus  # noqa: E402

IO_TIMEOUT_S = 30.0  # liveness guard for a socketpair read, not a performance limit


def _pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    b.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS
    return a, b


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 0x7FF), st.sampled_from([CAN_MTU, CANFD_MTU]),
                          st.binary(min_size=0, max_size=64)), min_size=1, max_size=20),
       st.integers(1, 24))
def test_recvmmsg_drains_what_the_recvmsg_loop_drains(frames, capacity) -> None:
    """One recvmmsg and the recvmsg_into loop hand over the same frames, sizes and kernel stamps
    (the stamps come from the kernel once per datagram, so the same queue is read twice via
    MSG_PEEK-free copies: each path gets its own identical queue)."""
    got = []
    for mmsg in (True, False):
        a, b = _pair()
        port = LeanPort(b, 0x10, capacity, mmsg=mmsg)
        assert port.uses_recvmmsg is mmsg
        for cid, size, data in frames:
            a.send((struct.pack("=IB3x", cid, min(len(data), 64)) + data).ljust(size, b"\0")[:size])
        seen = []
        while True:
            n = port.drain(0.0)
            if not n:
                break
            assert n <= capacity
            seen += [(port.sizes[i], bytes(port.bufs[i][:port.sizes[i]]), port.stamps[i] > 0)
                     for i in range(n)]
        got.append(seen)
        a.close()
        b.close()
    assert got[0] == got[1]
    assert len(got[0]) == len(frames) and all(stamped for _, _, stamped in got[0])


@pytest.mark.parametrize("mmsg", [True, False])
def test_a_closed_peer_is_a_dead_bus_on_both_drains(mmsg) -> None:
    a, b = _pair()
    port = LeanPort(b, 0x10, 4, mmsg=mmsg)
    a.send(raw_frame(encoder_msg(1, 0.0, 0.0, 0.0)))
    a.close()
    assert port.drain(0.5) == 1  # what came first is handed over
    with pytest.raises(OSError, match="closed"):
        port.drain(0.5)
    b.close()


def test_frame_socket_bus_channel_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="expected fd:N"):
        FrameSocketBus(channel="vcan0")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        with pytest.raises(ValueError, match="not a SOCK_SEQPACKET"):
            FrameSocketBus(channel=f"fd:{s.fileno()}")
    finally:
        s.close()
    a, b = _pair()
    bus = can.Bus(interface="socketpair", channel=f"fd:{b.fileno()}")  # python-can's registry
    try:
        from otsm_rt.lean import lean_capable

        assert isinstance(bus, FrameSocketBus) and lean_capable(bus)
    finally:
        bus.shutdown()
        a.close()


class _Plant:
    """The test's end of the pair: Encoder frames out, ForceCommand answers back."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        sock.settimeout(IO_TIMEOUT_S)
        self.counter = 0

    def send(self, x: float = -0.5) -> int:
        c = self.counter
        self.counter = (c + 1) & 15
        self.sock.send(raw_frame(encoder_msg(c, x, 0.0, 0.0)))
        return c

    def answer(self, timeout: float = IO_TIMEOUT_S) -> codec.ForceCommand | None:
        """The next ForceCommand within *timeout* s (status frames in between are skipped)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return None
            self.sock.settimeout(left)
            try:
                raw = self.sock.recv(72)
            except TimeoutError:
                return None
            cid, = struct.unpack_from("=I", raw)
            if cid == codec.frame_id(NODE, MsgType.FORCE_COMMAND):
                return codec.decode(can.Message(arbitration_id=cid, data=raw[8:16],
                                                is_extended_id=False))


def _start(lean: bool, hooks: LoopHooks | None = None, timeout_periods: float = 10.0):
    from otsm_rt.config.controller import WatchdogConfig

    a, b = _pair()
    cfg = ControllerConfig(mass=0.1, force_bound=1.0, period_s=1e-3, node_id=NODE,
                           watchdog=WatchdogConfig(feedback_timeout_periods=timeout_periods))
    core = ControllerCore(cfg, auto_enable=True)
    bus = FrameSocketBus(sock=b)
    stop = threading.Event()
    th = threading.Thread(target=run, args=(bus, core), kwargs=dict(stop=stop, lean=lean,
                                                                    hooks=hooks), daemon=True)
    th.start()
    return _Plant(a), core, stop, th


@pytest.mark.parametrize("lean", [True, False], ids=["lean", "generic"])
def test_run_answers_every_encoder_frame_over_a_real_socket(lean) -> None:
    """The whole loop on the host's kernel: poll, drain, kernel stamps, core, send."""
    plant, core, stop, th = _start(lean)
    try:
        for _ in range(30):
            c = plant.send(-0.5)
            cmd = plant.answer()
            assert cmd is not None and cmd.answers == c
            if not cmd.safe:
                assert cmd.force == 1.0  # x = -0.5 at rest: full force towards 0
            time.sleep(0.001)
        assert core.state.name == "ACTIVE" and core.commands >= 30
        assert core.latency_us.summary()["count"] > 0  # stamped by the kernel, measured
    finally:
        stop.set()
        th.join(IO_TIMEOUT_S)
        plant.sock.close()
    assert not th.is_alive()


@pytest.mark.parametrize("lean", [True, False], ids=["lean", "generic"])
def test_after_a_stall_only_fresh_feedback_is_answered(lean) -> None:
    """A loop stalled (a slow hook is a stalled loop) past max_feedback_age (2 ms) with a frame
    in hand: no answer to it -- counted stale -- and the next fresh frame is answered again. The
    feedback timeout is 1 s here, so the stall is not also a lost link."""
    stall = threading.Event()

    def on_frame(msg: can.Message) -> None:
        if stall.is_set():
            stall.clear()
            time.sleep(0.02)  # 20 ms: ten times max_feedback_age

    plant, core, stop, th = _start(lean, LoopHooks(on_frame=on_frame), timeout_periods=1000.0)
    try:
        for _ in range(5):
            c = plant.send()
            cmd = plant.answer()
            assert cmd is not None and cmd.answers == c
        stall.set()
        plant.send()
        assert plant.answer(timeout=0.2) is None  # the stale frame got no answer at all
        assert core.stale == 1 and core.state.name == "ACTIVE"
        c = plant.send()
        cmd = plant.answer()
        assert cmd is not None and cmd.answers == c and not cmd.safe
    finally:
        stop.set()
        th.join(IO_TIMEOUT_S)
        plant.sock.close()

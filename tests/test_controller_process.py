"""The daemon as a process: CLI exit codes, the RT loop on a bus, SIGTERM, sd_notify, bus errors.

Bus scenarios run on both transports (the ``transport`` fixture, tests/support/transport.py):
``virtual`` (the loop in a thread of this process; python-can's virtual bus does not cross
processes) and ``socketcan`` (marked ``vcan``: ``otsm-controller`` as a subprocess on the vcan
channel, the scripted plant in this process).
The plant runs in lock-step (it waits for the command answering each encoder frame), so the
outcome never depends on the machine's speed; the feedback timeout is raised for the same
reason except where feedback loss is the point of the test.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from support.transport import VIRTUAL, Transport, virtual_channel

from otsm_rt import codec
from otsm_rt.bus import open_bus
from otsm_rt.cli import main
from otsm_rt.codec import ControlCmd, Fault, MsgType, Reject, State
from otsm_rt.config import ControllerConfig, load_controller_config
from otsm_rt.controller import ControllerCore, LoopHooks, run
from otsm_rt.sdnotify import Notifier

try:
    from plant_emulator.plant import Plant
except ImportError:  # pragma: no cover
    Plant = None

REPO = Path(__file__).resolve().parent.parent
CONFIG = REPO / "config" / "controller.yaml"
NODE = 9
M, U, DT = 0.1, 1.0, 1e-3
# Lock-step plant: the loop's wall-clock timeout must not depend on this machine's speed.
CALM = ["axis.node_id=9", "watchdog.feedback_timeout_periods=200",
        "watchdog.max_feedback_age_periods=200"]


class DoubleIntegrator:
    """m x'' = u (exact ZOH), used when plant_emulator.plant is not there."""

    def __init__(self, x0: float, v0: float = 0.0) -> None:
        self.x, self.v = x0, v0

    def step(self, u: float, xi: float, dt: float) -> float:
        u = max(-U, min(U, u))
        a = (u + xi) / M
        self.x += (self.v + 0.5 * a * dt) * dt
        self.v += a * dt
        return u


def new_plant(x0: float):
    return Plant(M, U, x0, 0.0, "zoh") if Plant is not None else DoubleIntegrator(x0)


# ------------------------------------------------------------------------------ sd_notify
class NotifySocket:
    """A fake systemd: an abstract AF_UNIX datagram socket (works on hostfs too)."""

    def __init__(self) -> None:
        self.name = f"@otsm-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.messages: list[tuple[float, str]] = []

    def read(self, timeout: float = 0.0) -> list[str]:
        """Everything that arrived, waiting up to *timeout* for the first datagram."""
        got = []
        self.sock.settimeout(timeout if timeout > 0 else None)
        if timeout <= 0:
            self.sock.setblocking(False)
        while True:
            try:
                data = self.sock.recv(4096)
            except (BlockingIOError, TimeoutError):
                break
            for line in data.decode().splitlines():
                got.append(line)
                self.messages.append((time.monotonic(), line))
            self.sock.setblocking(False)
        return got

    def wait_for(self, line: str, timeout: float = 10.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if line in self.read(0.05):
                return True
        return False

    def close(self) -> None:
        self.sock.close()


# ------------------------------------------------------------------------------ the daemon
class Daemon:
    """otsm-controller on *transport*: a subprocess where the bus crosses processes
    (socketcan), else a thread of this process running run() (virtual)."""

    def __init__(self, transport: Transport, overrides: list[str],
                 notify: NotifySocket, watchdog_usec: int | None = None,
                 hooks: LoopHooks | None = None) -> None:
        self.transport, self.overrides = transport, overrides
        self.notify = notify
        self.watchdog_usec = watchdog_usec
        self.hooks = hooks
        self.stop = threading.Event()
        self.rc: int | None = None
        self.proc: subprocess.Popen | None = None
        self.thread: threading.Thread | None = None
        self.core: ControllerCore | None = None
        self.stderr = ""

    def start(self) -> None:
        env = {"NOTIFY_SOCKET": self.notify.name}
        if self.watchdog_usec:
            env["WATCHDOG_USEC"] = str(self.watchdog_usec)
        if self.transport.crosses_processes:
            args = [sys.executable, "-m", "otsm_rt.cli", "--config", str(CONFIG),
                    "--interface", self.transport.kind, "--channel", self.transport.channel,
                    "--auto-enable", "--no-rt", "--log-level", "info"]
            for o in self.overrides:
                args += ["--set", o]
            penv = dict(os.environ, **env, PYTHONPATH=str(REPO))
            self._err = tempfile.TemporaryFile(mode="w+")  # a pipe could fill and block it
            self.proc = subprocess.Popen(args, cwd=REPO, env=penv, stdout=subprocess.DEVNULL,
                                         stderr=self._err, text=True)
            return
        cfg = load_controller_config(CONFIG, self.overrides)
        bus = open_bus(cfg.bus, self.transport.kind, self.transport.channel,
                       node_id=cfg.node_id)
        self.core = ControllerCore(cfg, auto_enable=True)
        notifier = Notifier(env=env)

        def target() -> None:
            self.rc = run(bus, self.core, notifier, stop=self.stop, hooks=self.hooks)

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def wait_ready(self, timeout: float = 20.0) -> None:
        if not self.notify.wait_for("READY=1", timeout):
            self.terminate()
            raise AssertionError(f"controller never sent READY=1; stderr:\n{self.stderr}")

    def terminate(self, timeout: float = 10.0) -> int:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.rc = self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                raise
            finally:
                self._err.seek(0)
                self.stderr = self._err.read()
        elif self.thread is not None:
            self.stop.set()
            self.thread.join(timeout)
            assert not self.thread.is_alive(), "run() did not return after stop"
        return self.rc


class PlantSide:
    """The scripted plant: encoder frames out, commands in, lock-step on the answers."""

    def __init__(self, bus: can.BusABC, x0: float = -1.0) -> None:
        self.bus = bus
        self.plant = new_plant(x0)
        self.enc = codec.AliveCounter()
        self.ctl = codec.AliveCounter()
        self.frames: list = []       # every decoded frame from the controller, in order
        self.good_sent = 0

    def send_encoder(self, corrupt: bool = False) -> int:
        c = self.enc.next()
        msg = codec.encode(codec.Encoder(position=self.plant.x, velocity=self.plant.v,
                                         counter=c), NODE)
        if corrupt:
            data = bytearray(msg.data)
            data[0] ^= 0xA5
            msg = can.Message(arbitration_id=msg.arbitration_id, data=bytes(data),
                              is_extended_id=False)
            self.enc = codec.AliveCounter(c)  # the good frame re-uses the counter
        else:
            self.good_sent += 1
        self.bus.send(msg)
        return c

    def send_control(self, cmd: ControlCmd) -> None:
        self.bus.send(codec.encode(codec.Control(command=cmd, counter=self.ctl.next()), NODE))

    def _recv(self, timeout: float):
        msg = self.bus.recv(timeout)
        if msg is None or msg.is_error_frame:
            return None
        try:
            f = codec.decode(msg)
        except codec.DecodeError:
            return None
        if codec.split_id(msg.arbitration_id)[0] != NODE:
            return None
        self.frames.append(f)
        return f

    def wait_answer(self, counter: int, timeout: float = 5.0):
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            f = self._recv(left)
            if isinstance(f, codec.ForceCommand) and f.answers == counter:
                return f
        return None

    def handshake(self, timeout: float = 20.0):
        """Send encoder frames until one is answered (the daemon may still be starting)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            cmd = self.wait_answer(self.send_encoder(), 0.05)
            if cmd is not None:
                return cmd
        raise AssertionError("the controller never answered an encoder frame")

    def cycle(self, xi: float = 0.0, corrupt: bool = False):
        if corrupt:
            self.send_encoder(corrupt=True)
        cmd = self.wait_answer(self.send_encoder())
        assert cmd is not None, "no command answered the encoder frame"
        self.plant.step(cmd.force, xi, DT)
        return cmd

    def cycle_until_active(self, max_cycles: int = 50):
        """Keep feedback flowing until a command is no longer safe (the Control frame sent
        before is processed in bus order, so this takes one or two cycles)."""
        for _ in range(max_cycles):
            cmd = self.cycle()
            if not cmd.safe:
                return cmd
        return cmd

    def collect(self, duration: float) -> list:
        end = time.monotonic() + duration
        out = []
        while (left := end - time.monotonic()) > 0:
            f = self._recv(left)
            if f is not None:
                out.append(f)
        return out


def plant_bus(transport: Transport) -> can.BusABC:
    filters = [{"can_id": codec.frame_id(NODE, t), "can_mask": 0x7FF, "extended": False}
               for t in (MsgType.FORCE_COMMAND, MsgType.CONTROLLER_STATUS,
                         MsgType.CONTROLLER_REJECTS)]
    return transport.bus(can_filters=filters, receive_own_messages=False)


@pytest.fixture
def notify():
    n = NotifySocket()
    yield n
    n.close()


def start_pair(transport: Transport, notify: NotifySocket, overrides=CALM, **kw):
    daemon = Daemon(transport, list(overrides), notify, **kw)
    bus = plant_bus(transport)
    daemon.start()
    daemon.wait_ready()
    return daemon, PlantSide(bus)


# ------------------------------------------------------------------------------ scenarios
def test_closed_loop_over_the_bus_converges_and_answers_every_frame(transport, notify):
    daemon, side = start_pair(transport, notify)
    try:
        side.handshake()
        t_opt = 2.0 * math.sqrt(M * 1.0 / U)
        cmds = [side.cycle() for _ in range(int(3 * t_opt / DT))]
        rc = daemon.terminate()
        side.collect(0.3)
    finally:
        daemon.terminate()
        side.bus.shutdown()
    assert rc == 0, daemon.stderr
    assert all(-U <= c.force <= U and not c.safe for c in cmds)
    forces = {c.force for c in cmds}
    assert {-U, U} <= forces <= {-U, 0.0, U}  # it switched, and only ever commands +-U or 0
    assert abs(side.plant.x) < 1e-2
    status = [f for f in side.frames if isinstance(f, codec.ControllerStatus)]
    assert status and status[-1].state == State.STOPPED
    assert max(f.rejected_total for f in status) == 0


def test_sigterm_sends_the_safe_command_last(transport, notify):
    daemon, side = start_pair(transport, notify)
    try:
        side.handshake()
        for _ in range(50):
            side.cycle()
        assert not side.frames[-1].safe
        rc = daemon.terminate()
        side.collect(0.3)
    finally:
        side.bus.shutdown()
    assert rc == 0, daemon.stderr
    last = side.frames[-1]
    assert isinstance(last, codec.ForceCommand) and last.safe and last.force == 0.0
    before = side.frames[-2]
    assert isinstance(before, codec.ControllerStatus) and before.state == State.STOPPED
    assert "STOPPING=1" in [m for _, m in notify.messages] or notify.wait_for("STOPPING=1", 1.0)


def test_feedback_loss_over_the_bus_latches_fault_and_keeps_sending_safe(transport, notify):
    fast_timeout = ["axis.node_id=9", "watchdog.feedback_timeout_periods=50",
                    "watchdog.max_feedback_age_periods=50"]
    daemon, side = start_pair(transport, notify, overrides=fast_timeout)
    try:
        side.handshake()
        for _ in range(20):
            last = side.cycle()
        assert not last.safe
        silent = side.collect(0.6)  # the plant stops talking
        safe_cmds = [f for f in silent if isinstance(f, codec.ForceCommand)]
        status = [f for f in silent if isinstance(f, codec.ControllerStatus)]
        assert len(safe_cmds) >= 2, "safe command must keep coming at the nominal rate"
        assert all(c.safe and c.force == 0.0 and c.fault for c in safe_cmds)
        assert status[-1].state == State.FAULT
        assert status[-1].faults & Fault.FEEDBACK_TIMEOUT
        # feedback back: still latched
        cmd = side.cycle()
        assert cmd.safe and cmd.force == 0.0
        side.send_control(ControlCmd.CLEAR_FAULT)
        cmd = side.cycle_until_active()  # --auto-enable: ACTIVE again after the clear
        assert not cmd.safe and abs(cmd.force) == U
    finally:
        rc = daemon.terminate()
        side.bus.shutdown()
    assert rc == 0, daemon.stderr


def test_bad_frames_over_the_bus_are_counted_and_never_answered(transport, notify):
    daemon, side = start_pair(transport, notify)
    try:
        side.handshake()
        good0, i0 = side.good_sent, len(side.frames)
        n, corrupt_every = 200, 20
        cmds = [side.cycle(corrupt=(k % corrupt_every == 0)) for k in range(n)]
        n_total = n
        # ControllerRejects is round robin over 11 reasons at the status rate: keep the loop
        # running (clean frames) until the BAD_CRC slot came round.
        end = time.monotonic() + 10.0
        while time.monotonic() < end and not any(
                isinstance(f, codec.ControllerRejects) and f.reason == Reject.BAD_CRC
                and f.count for f in side.frames[i0:]):
            cmds.append(side.cycle())
            n_total += 1
    finally:
        rc = daemon.terminate()
        side.bus.shutdown()
    assert rc == 0, daemon.stderr
    assert side.good_sent - good0 == n_total and len(cmds) == n_total
    answered = [f for f in side.frames[i0:] if isinstance(f, codec.ForceCommand) and not f.safe]
    assert len(answered) == n_total  # one command per good frame, none for a bad one
    status = [f for f in side.frames if isinstance(f, codec.ControllerStatus)]
    assert max(f.rejected_total for f in status) == n // corrupt_every
    bad_crc = [f.count for f in side.frames
               if isinstance(f, codec.ControllerRejects) and f.reason == Reject.BAD_CRC]
    assert bad_crc and max(bad_crc) == n // corrupt_every
    assert all(f.state != State.FAULT for f in status)


# ------------------------------------------------------------------------------ sd_notify
def _count(notify: NotifySocket, line: str) -> int:
    return sum(m == line for _, m in notify.messages)


def test_sd_notify_ready_then_periodic_watchdog_then_stopping(transport, notify):
    daemon, side = start_pair(transport, notify, watchdog_usec=100_000)
    try:
        side.handshake()
        deadline = time.monotonic() + 20.0
        while _count(notify, "WATCHDOG=1") < 3 and time.monotonic() < deadline:
            side.cycle()
            notify.read()
        assert _count(notify, "WATCHDOG=1") >= 3
        rc = daemon.terminate()
    finally:
        daemon.terminate()
        side.bus.shutdown()
    assert rc == 0, daemon.stderr
    notify.read(0.2)
    lines = [m for _, m in notify.messages]
    assert lines[0] == "READY=1"
    assert lines.index("READY=1") < lines.index("WATCHDOG=1") < lines.index("STOPPING=1")
    assert "WATCHDOG=1" not in lines[lines.index("STOPPING=1"):]
    assert lines.count("READY=1") == 1 and lines.count("STOPPING=1") == 1
    status = [m for m in lines if m.startswith("STATUS=")]
    assert any(m.startswith("STATUS=ACTIVE") for m in status)  # state changes are published
    assert status[-1].startswith("STATUS=stopping")


def test_sd_notify_watchdog_stops_when_the_loop_stalls(notify):
    stall_requested = threading.Event()
    stalled = threading.Event()
    release = threading.Event()

    def on_frame(_msg) -> None:
        if stall_requested.is_set():
            stalled.set()
            release.wait(30.0)

    watchdog_usec = 100_000  # pings every 50 ms
    daemon, side = start_pair(Transport.of(VIRTUAL), notify, watchdog_usec=watchdog_usec,
                              hooks=LoopHooks(on_frame=on_frame))
    try:
        side.handshake()
        # periodic pings while healthy
        deadline = time.monotonic() + 10.0
        while (sum(m == "WATCHDOG=1" for _, m in notify.messages) < 3
               and time.monotonic() < deadline):
            notify.read(0.05)
        assert sum(m == "WATCHDOG=1" for _, m in notify.messages) >= 3
        # stall the loop inside a frame handler
        stall_requested.set()
        side.send_encoder()
        assert stalled.wait(10.0)
        notify.read()  # anything sent before the stall began
        during = []
        t_end = time.monotonic() + 3 * watchdog_usec / 1e6
        while time.monotonic() < t_end:
            during += notify.read(0.02)
        assert "WATCHDOG=1" not in during, "a stalled loop must not ping the watchdog"
        stall_requested.clear()
        release.set()
        assert notify.wait_for("WATCHDOG=1", 10.0), "pings must resume with the loop"
    finally:
        release.set()
        rc = daemon.terminate()
        side.bus.shutdown()
    assert rc == 0
    notify.read(0.1)
    lines = [m for _, m in notify.messages]
    assert lines[0] == "READY=1"
    i_stop = lines.index("STOPPING=1")
    i_wd = lines.index("WATCHDOG=1")
    assert 0 < i_wd < i_stop
    assert "WATCHDOG=1" not in lines[i_stop:]
    assert any(m.startswith("STATUS=") for m in lines)


def test_no_watchdog_pings_after_an_internal_fault(notify):
    daemon, side = start_pair(Transport.of(VIRTUAL), notify, watchdog_usec=100_000)
    try:
        side.handshake()
        assert notify.wait_for("WATCHDOG=1", 10.0)
        daemon.core.on_internal_error(RuntimeError("injected"), time.monotonic())
        time.sleep(0.1)
        notify.read()
        during = []
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            during += notify.read(0.02)
        assert "WATCHDOG=1" not in during
    finally:
        rc = daemon.terminate()
        side.bus.shutdown()
    assert rc == 0


# ------------------------------------------------------------------------------ CLI
def write_cfg(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "controller.yaml"
    p.write_text(text)
    return p


def test_bad_config_exits_2_naming_the_key_before_touching_the_bus(tmp_path):
    bad = write_cfg(tmp_path, CONFIG.read_text().replace("alpha: 0.6", "alpha: -0.6"))
    # socketcan on vcan0: if the bus were opened first, the error would be about the bus
    r = subprocess.run([sys.executable, "-m", "otsm_rt.cli", "--config", str(bad),
                        "--interface", "socketcan", "--channel", "otsmnope0"],
                       cwd=REPO, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 2
    assert "law.alpha" in r.stderr and str(bad) in r.stderr
    assert "otsmnope0" not in r.stderr


def test_missing_config_and_bad_override_exit_2(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert main(["--config", str(missing), "--interface", "virtual",
                 "--channel", virtual_channel()]) == 2
    assert main(["--config", str(CONFIG), "--interface", "virtual",
                 "--channel", virtual_channel(), "--set", "watchdog.no_such_key=1"]) == 2


def test_bad_config_sends_nothing_on_the_bus(tmp_path, capsys):
    ch = virtual_channel()
    listener = can.Bus(interface="virtual", channel=ch)
    try:
        bad = write_cfg(tmp_path, CONFIG.read_text().replace("mass: 0.1", "mass: .nan"))
        assert main(["--config", str(bad), "--interface", "virtual", "--channel", ch]) == 2
        assert listener.recv(0.1) is None
    finally:
        listener.shutdown()
    err = capsys.readouterr().err
    assert "mass" in err and str(bad) in err


def test_unopenable_bus_exits_2_naming_interface_and_channel(capsys):
    assert main(["--config", str(CONFIG), "--interface", "socketcan", "--channel", "otsmnope0",
                 "--no-rt"]) == 2
    err = capsys.readouterr().err
    assert "interface=socketcan" in err and "otsmnope0" in err


def test_main_handles_sigterm_in_the_main_thread():
    """The real signal handler: SIGTERM from another thread -> safe command last, exit 0."""
    ch = virtual_channel()
    bus = plant_bus(Transport(VIRTUAL, ch))
    side = PlantSide(bus)
    result: dict = {}

    def plant_thread() -> None:
        try:
            side.handshake()
            for _ in range(30):
                side.cycle()
            result["active"] = not side.frames[-1].safe
            os.kill(os.getpid(), signal.SIGTERM)
            side.collect(0.5)
        except BaseException as exc:
            result["error"] = exc
            os.kill(os.getpid(), signal.SIGTERM)

    th = threading.Thread(target=plant_thread, daemon=True)
    th.start()
    args = ["--config", str(CONFIG), "--interface", "virtual", "--channel", ch, "--auto-enable",
            "--no-rt", "--duration", "60"]
    for o in CALM:
        args += ["--set", o]
    rc = main(args)
    th.join(10.0)
    bus.shutdown()
    assert "error" not in result, result.get("error")
    assert rc == 0 and result["active"]
    last = side.frames[-1]
    assert isinstance(last, codec.ForceCommand) and last.safe and last.force == 0.0


def test_main_duration_stops_cleanly(capsys):
    ch = virtual_channel()
    listener = plant_bus(Transport(VIRTUAL, ch))
    args = ["--config", str(CONFIG), "--interface", "virtual", "--channel", ch, "--no-rt",
            "--duration", "0.3", "--set", "axis.node_id=9"]
    try:
        assert main(args) == 0
        frames = []
        while (m := listener.recv(0.05)) is not None:
            frames.append(codec.decode(m))
    finally:
        listener.shutdown()
    status = [f for f in frames if isinstance(f, codec.ControllerStatus)]
    assert status and all(f.state == State.INIT for f in status[:-1])
    assert status[-1].state == State.STOPPED
    assert isinstance(frames[-1], codec.ForceCommand) and frames[-1].safe
    err = capsys.readouterr().err
    assert "event=stats" in err and "event=stopped" in err


# ------------------------------------------------------------------------------ bus failures
class FlakyBus(can.BusABC):
    """Wraps a virtual bus; ``fail_sends`` makes send raise like a full/bus-off controller."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.fail_sends = False
        self.channel_info = "flaky " + inner.channel_info
        super().__init__(channel=None)

    def send(self, msg, timeout=None):
        if self.fail_sends:
            raise can.CanOperationError("Failed to transmit: No buffer space available", 105)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner.recv(timeout), True

    def shutdown(self):
        super().shutdown()
        self.inner.shutdown()


def _run_in_thread(bus, core, **kw):
    stop = threading.Event()
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("rc", run(bus, core, stop=stop, **kw)),
                          daemon=True)
    th.start()
    return stop, th, box


def test_send_failures_fault_bus_off_and_the_loop_survives():
    ch = virtual_channel()
    cfg = load_controller_config(CONFIG, CALM)
    flaky = FlakyBus(open_bus(cfg.bus, "virtual", ch, node_id=NODE))
    core = ControllerCore(cfg, auto_enable=True)
    side = PlantSide(plant_bus(Transport(VIRTUAL, ch)))
    stop, th, box = _run_in_thread(flaky, core)
    try:
        side.handshake()
        flaky.fail_sends = True
        side.send_encoder()
        deadline = time.monotonic() + 5
        while not core.faults & Fault.BUS_OFF and time.monotonic() < deadline:
            time.sleep(0.01)
        assert core.faults & Fault.BUS_OFF and core.state == State.FAULT
        assert th.is_alive()
        flaky.fail_sends = False
        cmd = side.cycle()  # the loop still answers, now with the safe command
        assert cmd.safe
        assert not core.bus_failing
        side.send_control(ControlCmd.CLEAR_FAULT)
        assert not side.cycle_until_active().safe
    finally:
        stop.set()
        th.join(10)
        side.bus.shutdown()
    assert box.get("rc") == 0


def test_dead_backend_is_reopened_with_backoff():
    ch = virtual_channel()
    cfg = load_controller_config(CONFIG, CALM)
    first = open_bus(cfg.bus, "virtual", ch, node_id=NODE)
    opened = []

    def reopen():
        b = open_bus(cfg.bus, "virtual", ch, node_id=NODE)
        opened.append(b)
        return b

    core = ControllerCore(cfg, auto_enable=True)
    side = PlantSide(plant_bus(Transport(VIRTUAL, ch)))
    stop, th, box = _run_in_thread(first, core, reopen=reopen)
    try:
        side.handshake()
        first.shutdown()  # the backend dies under the loop
        deadline = time.monotonic() + 10
        while not opened and time.monotonic() < deadline:
            time.sleep(0.02)
        assert opened, "the loop must reopen the bus"
        assert core.faults & Fault.BUS_OFF
        cmd = side.cycle()
        assert cmd.safe  # latched until cleared
        side.send_control(ControlCmd.CLEAR_FAULT)
        assert not side.cycle_until_active().safe
    finally:
        stop.set()
        th.join(10)
        side.bus.shutdown()
    assert box.get("rc") == 0 and not th.is_alive()


def test_controller_config_default_period_matches_contract():
    assert ControllerConfig().period_s == pytest.approx(1e-3)

"""otsm-ctl: the I/O-free builder and view, and the subcommands against a running axis.

The axis is the real controller loop (:func:`otsm_rt.controller.run`, no ``--auto-enable``) and
the real emulator loop (:func:`plant_emulator.emulator.run`) as threads on one python-can
``virtual`` channel, as ``otsm-bench --bus virtual`` runs them; ``otsm-ctl``'s ``main()`` talks
to them over the same channel. Both watchdogs are widened (GIL waits must not trip them, as in
tests/test_controller_process.py); every wait in a command line is a liveness guard.
"""

from __future__ import annotations

import io
import json
import sys
import threading
import uuid
from pathlib import Path

import can
import pytest

from otsm_rt import codec
from otsm_rt.clock import MonotonicClock, PeriodicScheduler
from otsm_rt.codec import (
    Control,
    ControlCmd,
    ControllerRejects,
    ControllerStatus,
    EmuFlag,
    EmulatorFaults,
    EmulatorStatus,
    EmuState,
    Encoder,
    Fault,
    FaultKind,
    ForceCommand,
    MsgType,
    Reject,
    Setpoint,
    State,
    Target,
)
from otsm_rt.config import load_controller_config, load_plant_config
from otsm_rt.controller import ControllerCore
from otsm_rt.controller import run as run_controller
from otsm_rt.regime import Regime
from otsm_rt.validate import RxValidator
from otsm_tools.ctl.axis import (
    BusView,
    Commander,
    PositionHold,
    command_done,
    fault_list,
    refusal,
)
from otsm_tools.ctl.cli import main
from otsm_tools.ctl.link import ENV_STATE_DIR, CounterStore
from otsm_tools.ctl.screen import Screen
from otsm_tools.ctl.watch import format_table
from plant_emulator import emulator as emu

REPO = Path(__file__).resolve().parent.parent
NODE = 3
#: Liveness guard for every command that waits (never a performance limit).
GUARD = "20"
CALM_CONTROLLER = [f"axis.node_id={NODE}", "watchdog.feedback_timeout_periods=200",
                   "watchdog.max_feedback_age_periods=200"]
CALM_PLANT = [f"axis.node_id={NODE}", "command_timeout_periods=200"]


@pytest.fixture(autouse=True)
def _state_dir(tmp_path, monkeypatch):
    """Each test keeps its alive counters to itself (and out of the user's runtime dir)."""
    monkeypatch.setenv(ENV_STATE_DIR, str(tmp_path / "ctl-state"))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL"):
        monkeypatch.delenv(var, raising=False)


# ============================================================================ builder
def test_commander_frames_are_the_codecs_bytes_with_a_nop_first():
    c = Commander(5, control=14, setpoint=15)
    msgs = c.control(ControlCmd.ENABLE)
    want = [codec.encode(Control(ControlCmd.NOP, Target.ALL, 14), 5),
            codec.encode(Control(ControlCmd.ENABLE, Target.ALL, 15), 5)]
    assert [(m.arbitration_id, bytes(m.data)) for m in msgs] == [
        (w.arbitration_id, bytes(w.data)) for w in want]
    sp = c.setpoint(0.5, -0.25)
    want = [codec.encode(Setpoint(0.5, -0.25, 15), 5), codec.encode(Setpoint(0.5, -0.25, 0), 5)]
    assert [bytes(m.data) for m in sp] == [bytes(w.data) for w in want]
    assert all(m.arbitration_id == codec.frame_id(5, MsgType.SETPOINT) for m in sp)
    assert c.counters == {"control": 0, "setpoint": 1}  # both wrapped 15 -> 0
    with pytest.raises(codec.EncodeError):
        c.setpoint(1e6)
    with pytest.raises(ValueError):
        Commander(64)


@pytest.mark.parametrize("kind", [MsgType.CONTROL, MsgType.SETPOINT])
def test_the_second_frame_of_a_pair_is_accepted_whatever_the_receiver_saw_before(kind):
    """The pair scheme: for every counter reference the controller may hold (or none), the
    frame that carries the command is accepted; with the right reference nothing is rejected."""
    for start in range(16):
        for last in [None, *range(16)]:
            v = RxValidator(NODE, [MsgType.CONTROL, MsgType.SETPOINT])
            if last is not None:
                v.check(codec.encode(Control(ControlCmd.NOP, counter=last), NODE) if
                        kind == MsgType.CONTROL else
                        codec.encode(Setpoint(0.0, counter=last), NODE))
            c = Commander(NODE, start, start)
            pair = c.control(ControlCmd.DISABLE) if kind == MsgType.CONTROL else c.setpoint(0.2)
            v.check(pair[0])
            got = v.check(pair[1])
            assert got is not None, (start, last, v.last_detail)
            assert (got.command == ControlCmd.DISABLE if kind == MsgType.CONTROL
                    else got.position == 0.2)
            if last is None or start == (last + 1) % 16:
                assert v.total_rejected == 0


def test_counter_store_round_trip_and_bad_files(tmp_path):
    path = tmp_path / "x" / "counters.json"
    store = CounterStore(path)
    assert store.load("vcan0", 1) == {"control": 0, "setpoint": 0}
    store.save("vcan0", 1, {"control": 5, "setpoint": 9})
    store.save("vcan0", 2, {"control": 7, "setpoint": 0})
    assert store.load("vcan0", 1) == {"control": 5, "setpoint": 9}
    assert store.load("can1", 1) == {"control": 0, "setpoint": 0}
    path.write_text("not json")
    assert store.load("vcan0", 2) == {"control": 0, "setpoint": 0}
    path.write_text(json.dumps({"vcan0/2": {"control": 99, "setpoint": 3}}))
    assert store.load("vcan0", 2) == {"control": 0, "setpoint": 3}


# ============================================================================ decoder
def _feed(view: BusView, frame, node: int, t: float):
    msg = codec.encode(frame, node)
    msg.timestamp = t
    return view.feed(msg)


def test_bus_view_decodes_each_frame_into_its_axis():
    v = BusView()
    t = 100.0
    for i, lat in enumerate((100, 200, 300, 400)):
        _feed(v, ControllerStatus(State.FAULT, Fault.FEEDBACK_TIMEOUT | Fault.LIMIT,
                                  Regime.SLIDING, True, 7, lat, i), NODE, t + 0.05 * i)
    _feed(v, Encoder(0.499, -0.01, 0, 1), NODE, t)
    _feed(v, ForceCommand(-1.0, 1, False, False, 1), NODE, t)
    _feed(v, Setpoint(0.5, 0.0, 2), NODE, t)
    _feed(v, ControllerRejects(Reject.BAD_CRC, 4, 0), NODE, t)
    _feed(v, ControllerRejects(Reject.REPEATED, 0, 1), NODE, t)
    _feed(v, EmulatorStatus(EmuState.RUNNING, EmuFlag.SILENT, 12, 345, 0), NODE, t)
    _feed(v, EmulatorFaults(FaultKind.DROP, 9, 0), NODE, t)
    _feed(v, Encoder(-2.0, 0.0, 0, 0), 1, t)  # another axis
    bad = codec.encode(Encoder(0.0, 0.0), NODE)
    bad.data[0] ^= 0xFF
    assert v.feed(bad) is None
    assert v.feed(can.Message(is_error_frame=True, arbitration_id=0x40)) is None
    assert v.feed(can.Message(arbitration_id=0x123456, is_extended_id=True, data=bytes(8))) \
        is None

    assert sorted(v.axes) == [1, NODE]
    ax = v.axes[NODE]
    d = ax.as_dict()
    assert d["state"] == "FAULT" and d["faults"] == ["FEEDBACK_TIMEOUT", "LIMIT"]
    assert d["regime"] == "SLIDING" and d["safe"] is True
    assert (d["position"], d["velocity"]) == (0.499, -0.01)
    assert d["setpoint"] == {"position": 0.5, "velocity": 0.0}
    assert d["x1"] == pytest.approx(-0.001)
    assert d["force"] == -1.0
    assert d["latency_us"]["last"] == 400 and d["latency_us"]["samples"] == 4
    assert d["latency_us"]["p99"] == pytest.approx(397.0)  # linear interpolation, 4 samples
    assert d["rejected_total"] == 7
    assert d["rejects"] == {"BAD_CRC": 4, "REPEATED": 0}
    assert d["emulator"]["state"] == "RUNNING" and d["emulator"]["flags"] == ["SILENT"]
    assert d["emulator"]["injected"] == {"DROP": 9}
    assert ax.status_interval == pytest.approx(0.05)
    assert ax.describe_state() == "FAULT (FEEDBACK_TIMEOUT|LIMIT)"
    assert json.loads(json.dumps(d)) == d
    assert v.bad_frames == {"BAD_CRC": 1} and v.error_frames == 1
    other = v.axes[1].as_dict()
    assert other["state"] is None and other["position"] == -2.0 and other["x1"] is None


def test_x1_follows_the_set_point_ramp_while_active_and_holds_while_safe():
    """Setpoint (0.5, v = 0.1): x_ref runs from the first active command (the controller's
    ramp, rebuilt from the frames) and stops where the last active command left it."""
    v = BusView()
    t0 = 50.0
    _feed(v, Setpoint(0.5, 0.1, 0), NODE, t0)
    _feed(v, Encoder(0.5, 0.0, 0, 0), NODE, t0 + 0.001)
    assert v.axes[NODE].x1 == pytest.approx(0.0)  # held at p until the axis runs
    _feed(v, ForceCommand(-1.0, 0, False, False, 0), NODE, t0 + 0.0012)  # ACTIVE from here
    for k in range(1, 11):  # 1 s of active answers, one per 0.1 s
        t = t0 + 0.001 + 0.1 * k
        _feed(v, Encoder(0.5, 0.1, 0, k % 16), NODE, t)
        _feed(v, ForceCommand(0.0, k % 16, False, False, k % 16), NODE, t + 0.0002)
    # the last Encoder frame is 1.0 s after the ramp started: x_ref = 0.5 + 0.1 * 1.0
    assert v.axes[NODE].x1 == pytest.approx(0.5 - 0.6, abs=1e-9)
    _feed(v, ForceCommand(0.0, 10, True, False, 11), NODE, t0 + 1.2)  # DISABLE: safe commands
    _feed(v, Encoder(0.6, 0.0, 0, 11), NODE, t0 + 2.0)
    assert v.axes[NODE].x1 == pytest.approx(0.0, abs=1e-9)  # halted at 0.6, not still moving


def test_command_done_is_the_controllers_lifecycle():
    def st(state, faults=0):
        return ControllerStatus(state, faults, 0, state != State.ACTIVE, 0, 0)

    assert command_done(ControlCmd.ENABLE, st(State.ACTIVE))
    assert not command_done(ControlCmd.ENABLE, st(State.READY))
    assert command_done(ControlCmd.DISABLE, st(State.READY))
    assert not command_done(ControlCmd.DISABLE, st(State.ACTIVE))
    for ok in (State.INIT, State.READY, State.ACTIVE):
        assert command_done(ControlCmd.CLEAR_FAULT, st(ok))
    assert not command_done(ControlCmd.CLEAR_FAULT, st(State.FAULT, Fault.LIMIT))
    assert command_done(ControlCmd.STOP, st(State.STOPPED))
    assert not command_done(ControlCmd.STOP, st(State.ACTIVE))
    text = refusal(ControlCmd.CLEAR_FAULT, st(State.FAULT, Fault.FEEDBACK_TIMEOUT))
    assert text.startswith("CLEAR_FAULT refused: still FAULT (FEEDBACK_TIMEOUT)")
    assert "clear the fault first" in refusal(ControlCmd.ENABLE, st(State.FAULT, Fault.LIMIT))
    assert "rejected 2 frame(s)" in refusal(ControlCmd.ENABLE, st(State.INIT), 2)
    assert fault_list(0) == [] and fault_list(0xFF) == [f.name for f in Fault]


def test_position_hold_needs_an_unbroken_run_of_the_hold_time():
    h = PositionHold(0.5, 1e-3, 0.05)
    for i, x in enumerate([0.0, 0.4999, 0.5005, 0.52, 0.5001, 0.5002, 0.4995]):
        h.sample(i * 0.02, x)
    assert h.reached is None  # runs 0.02..0.04 and 0.08..0.12 are each < 0.05 s long
    h.sample(0.14, 0.5)
    assert h.reached == pytest.approx(0.08)
    h.sample(0.16, 9.0)
    assert h.reached == pytest.approx(0.08)  # once reached, stays


def test_screen_redraws_in_place_on_a_tty_and_appends_otherwise():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    with Screen(out) as s:
        s.draw("a\nb")
        s.draw("c")
    text = out.getvalue()
    assert text.count("\x1b[H") == 3 and text.endswith("\x1b[?25h")
    assert "c\x1b[K\n\x1b[J" in text
    plain = io.StringIO()
    with Screen(plain) as s:
        s.draw("a\nb")
        s.draw("c")
    assert plain.getvalue() == "a\nb\n\nc\n"


def test_watch_table_has_one_row_per_axis():
    v = BusView()
    _feed(v, ControllerStatus(State.ACTIVE, 0, Regime.REACHING, False, 3, 250), 2, 10.0)
    _feed(v, ForceCommand(0.75, 0), 2, 10.0)
    _feed(v, Encoder(1.0, 0.0), 0, 10.0)
    lines = format_table(v, "virtual x", now=10.5).splitlines()
    assert "lat p99 us" in lines[1]
    rows = lines[2:]
    assert [r.split()[0] for r in rows] == ["0", "2"]
    assert rows[1].split()[1:4] == ["ACTIVE", "REACHING", "-"]
    assert "0.75" in rows[1] and "250" in rows[1]
    assert "no ControllerStatus" in rows[0]


# ============================================================================ on a virtual bus
class Axis:
    """Controller and emulator loops on one virtual channel (threads), stoppable one by one."""

    def __init__(self, controller_sets=(), plant_sets=()) -> None:
        self.channel = f"otsm-ctl-{uuid.uuid4().hex[:8]}"
        self.ccfg = load_controller_config(REPO / "config" / "controller.yaml",
                                           [*CALM_CONTROLLER, *controller_sets])
        self.pcfg = load_plant_config(REPO / "config" / "plant.yaml", [*CALM_PLANT, *plant_sets])
        self.core = ControllerCore(self.ccfg, auto_enable=False)
        self._stop_ctl = threading.Event()
        self._ctl_bus = self._bus()
        self.controller = threading.Thread(target=run_controller, daemon=True, args=(
            self._ctl_bus, self.core), kwargs={"stop": self._stop_ctl})
        self.plant: threading.Thread | None = None
        self._stop_plant = threading.Event()
        self._switch = sys.getswitchinterval()

    def _bus(self) -> can.BusABC:
        # No filter: the emulator's non-blocking drain must see every frame (see bench.virtual).
        return can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)

    def start(self) -> Axis:
        sys.setswitchinterval(1e-4)  # three loops in one GIL, as bench.virtual does
        self.controller.start()
        self.start_plant()
        return self

    def start_plant(self) -> None:
        core = emu.EmulatorCore(self.pcfg)
        bus = self._bus()
        self._stop_plant = stop = threading.Event()
        sched = PeriodicScheduler.from_period_s(self.pcfg.period_s, MonotonicClock())

        def body() -> None:
            try:
                emu.run(bus, core, sched, stop=stop)
            finally:
                bus.shutdown()

        self.plant = threading.Thread(target=body, daemon=True)
        self.plant.start()

    def stop_plant(self) -> None:
        self._stop_plant.set()
        assert self.plant is not None
        self.plant.join(10)

    def ctl(self, *argv: str) -> list[str]:
        return [*argv, "--interface", "virtual", "--channel", self.channel, "--node", str(NODE)]

    def close(self) -> None:
        self._stop_ctl.set()
        self.controller.join(10)
        if self.plant is not None:
            self.stop_plant()
        sys.setswitchinterval(self._switch)


@pytest.fixture
def axis():
    a = Axis().start()
    yield a
    a.close()


def run_ctl(capsys, argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def status_json(capsys, a: Axis) -> dict:
    rc, out, err = run_ctl(capsys, a.ctl("status", "--json", "--timeout", GUARD))
    assert rc == 0, err
    return json.loads(out)


def wait_state(capsys, a: Axis, pred, what: str) -> dict:
    """Poll ``status --json`` until *pred* (the controller reaches a state on its own)."""
    for _ in range(100):
        d = status_json(capsys, a)
        if pred(d):
            return d
    raise AssertionError(f"never {what}; last status {d}")


def test_lifecycle_on_a_running_axis(axis, capsys):
    a = axis
    d = wait_state(capsys, a, lambda d: d["state"] != "INIT", "left INIT")
    assert d["state"] == "READY" and d["faults"] == [] and d["node"] == NODE
    assert d["position"] == pytest.approx(-1.0, abs=1e-3)  # the plant at rest at its start
    assert d["emulator"] is not None

    rc, out, err = run_ctl(capsys, a.ctl("enable", "--timeout", GUARD))
    assert rc == 0, err
    assert "READY -> ACTIVE" in out
    rc, out, _ = run_ctl(capsys, a.ctl("enable", "--timeout", GUARD))
    assert rc == 0 and "nothing to do" in out

    rc, out, err = run_ctl(capsys, a.ctl("move", "0.25", "--wait", "--timeout", GUARD))
    assert rc == 0, err
    assert "at 0.25 +- 0.001 after" in out
    assert abs(a.core.last_position - 0.25) < 1e-3 * 5  # the controller's own view agrees
    assert a.core.reference.position == 0.25

    listener = can.Bus(interface="virtual", channel=a.channel, receive_own_messages=False,
                       can_filters=[{"can_id": codec.frame_id(NODE, MsgType.FORCE_COMMAND),
                                     "can_mask": 0x7FF, "extended": False}])
    try:
        rc, out, err = run_ctl(capsys, a.ctl("disable", "--timeout", GUARD))
        assert rc == 0, err
        assert "ACTIVE -> READY" in out
        cmds = [codec.decode(listener.recv(5.0)) for _ in range(400)]  # before and after
    finally:
        listener.shutdown()
    driving = [i for i, c in enumerate(cmds) if not c.safe]
    assert driving, "the axis was driven before the disable"
    safe_after = cmds[driving[-1] + 1:]
    assert len(safe_after) >= 100  # then only safe commands: u = 0 with the safe flag
    assert all(c.safe and c.force == 0.0 and not c.fault for c in safe_after)

    d = status_json(capsys, a)
    assert d["state"] == "READY" and d["rejected_total"] == 0  # the pairs cost no reject
    assert a.core.validator.total_rejected == 0


def test_fault_enable_refused_then_clear_once_the_cause_is_gone(axis, capsys):
    a = axis
    wait_state(capsys, a, lambda d: d["state"] == "READY", "READY")
    a.stop_plant()  # feedback stops: FEEDBACK_TIMEOUT latches
    d = wait_state(capsys, a, lambda d: d["state"] == "FAULT", "FAULT")
    assert d["faults"] == ["FEEDBACK_TIMEOUT"]

    rc, _, err = run_ctl(capsys, a.ctl("enable", "--timeout", "0.3"))
    assert rc == 1
    assert "ENABLE refused: still FAULT (FEEDBACK_TIMEOUT); clear the fault first" in err
    assert f"node {NODE} on virtual {a.channel}" in err

    a.start_plant()
    wait_state(capsys, a, lambda d: d["position"] is not None, "feedback again")
    rc, out, err = run_ctl(capsys, a.ctl("clear", "--timeout", GUARD))
    assert rc == 0, err
    assert "FAULT (FEEDBACK_TIMEOUT) -> READY" in out
    assert status_json(capsys, a)["faults"] == []


def test_clear_refused_while_the_cause_persists(capsys):
    a = Axis(controller_sets=["limits.position_min=-0.5"]).start()  # the plant starts at -1
    try:
        d = wait_state(capsys, a, lambda d: d["state"] == "FAULT", "FAULT")
        assert d["faults"] == ["LIMIT"]
        rc, _, err = run_ctl(capsys, a.ctl("clear", "--timeout", "0.5"))
        assert rc == 1
        assert "CLEAR_FAULT refused: still FAULT (LIMIT); the cause persists" in err
    finally:
        a.close()


def test_stop_ends_the_controller(axis, capsys):
    a = axis
    wait_state(capsys, a, lambda d: d["state"] == "READY", "READY")
    rc, out, err = run_ctl(capsys, a.ctl("stop", "--timeout", GUARD))
    assert rc == 0, err
    assert "STOP" in out and "READY -> " in out
    a.controller.join(10)
    assert not a.controller.is_alive() and a.core.state == State.STOPPED


def test_status_text_and_watch_once(axis, capsys):
    a = axis
    wait_state(capsys, a, lambda d: d["state"] == "READY", "READY")
    rc, out, err = run_ctl(capsys, a.ctl("status", "--timeout", GUARD))
    assert rc == 0, err
    lines = {ln.split()[0]: ln for ln in out.splitlines()[1:]}
    assert lines["state"].split()[1] == "READY" and lines["faults"].split()[1] == "none"
    assert "emulator" in lines and "RUNNING" in lines["emulator"]
    assert float(lines["position"].split()[1]) == pytest.approx(-1.0, abs=1e-3)
    assert "of 11 reasons seen" in lines["rejected"]

    rc, out, err = run_ctl(capsys, ["watch", "--once", "--interface", "virtual",
                                    "--channel", a.channel])
    assert rc == 0, err
    rows = [ln.split() for ln in out.splitlines()[2:]]
    assert [r[0] for r in rows] == [str(NODE)] and rows[0][1] == "READY"


def test_no_controller_names_node_and_channel(capsys):
    ch = f"otsm-ctl-{uuid.uuid4().hex[:8]}"
    other = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()

    def talk() -> None:  # a controller of node 1 only
        c = codec.AliveCounter()
        while not stop.wait(0.02):
            other.send(codec.encode(ControllerStatus(State.READY, 0, 0, True, 0, 0, c.next()), 1))

    th = threading.Thread(target=talk, daemon=True)
    th.start()
    try:
        for cmd in (["status"], ["enable"], ["move", "0.1"]):
            rc, out, err = run_ctl(capsys, [*cmd, "--interface", "virtual", "--channel", ch,
                                            "--node", "2", "--timeout", "0.3"])
            assert rc == 1 and out == ""
            assert f"no ControllerStatus from node 2 on virtual {ch}" in err
            assert "seen from node(s) 1" in err
    finally:
        stop.set()
        th.join(5)
        other.shutdown()


def test_bus_and_node_come_from_config_and_environment(tmp_path, capsys, monkeypatch):
    a = Axis().start()
    try:
        cfg = tmp_path / "axis.yaml"
        cfg.write_text((REPO / "config" / "controller.yaml").read_text()
                       .replace("node_id: 0", f"node_id: {NODE}")
                       .replace("interface: socketcan", "interface: virtual")
                       .replace("channel: vcan0", f"channel: {a.channel}"))
        rc, out, err = run_ctl(capsys, ["status", "--json", "--config", str(cfg),
                                        "--timeout", GUARD])
        assert rc == 0, err
        assert json.loads(out)["node"] == NODE
        assert json.loads(out)["bus"] == f"virtual {a.channel}"
        monkeypatch.setenv("CAN_INTERFACE", "virtual")
        monkeypatch.setenv("CAN_CHANNEL", a.channel)
        rc, out, err = run_ctl(capsys, ["status", "--json", "--node", str(NODE),
                                        "--timeout", GUARD])
        assert rc == 0, err
        assert json.loads(out)["node"] == NODE
    finally:
        a.close()


def test_usage_errors_exit_2(tmp_path, capsys):
    ch = f"otsm-ctl-{uuid.uuid4().hex[:8]}"
    base = ["--interface", "virtual", "--channel", ch]
    rc, _, err = run_ctl(capsys, ["move", "0.5", "--wait", "--velocity", "0.1", *base])
    assert rc == 2 and "--wait needs --velocity 0" in err
    rc, _, err = run_ctl(capsys, ["move", "1000", *base])
    assert rc == 2 and "position" in err
    rc, _, err = run_ctl(capsys, ["status", "--config", str(tmp_path / "nope.yaml")])
    assert rc == 2 and "nope.yaml" in err
    rc, _, err = run_ctl(capsys, ["status", "--interface", "socketcan",
                                  "--channel", "otsmnope0"])
    assert rc == 2 and "otsmnope0" in err
    with pytest.raises(SystemExit):
        main(["status", "--node", "64"])



@pytest.mark.parametrize("argv", [["status", "--node", str(NODE)], ["watch"]])
def test_live_views_redraw_until_ctrl_c_and_exit_0(axis, capsys, monkeypatch, argv):
    """Not a tty here, so each refresh is a block of its own; Ctrl-C (here: raised by the
    third wait for frames) ends the view with status 0."""
    from otsm_tools.ctl.link import Link

    wait_state(capsys, axis, lambda d: d["state"] == "READY", "READY")
    real = Link.pump
    refreshes = []

    def pump(self, view, seconds, until=None, on_frame=None):
        if until is None:  # the views' refresh wait
            refreshes.append(seconds)
            if len(refreshes) == 3:
                raise KeyboardInterrupt
        return real(self, view, seconds, until, on_frame)

    monkeypatch.setattr(Link, "pump", pump)
    live = ["--watch"] if argv[0] == "status" else []
    rc, out, _ = run_ctl(capsys, [*argv, *live, "--interface", "virtual",
                                  "--channel", axis.channel])
    assert rc == 0
    marker = "axis node" if argv[0] == "status" else "otsm-ctl watch"
    assert out.count(marker) >= 2 and "\x1b[" not in out  # redrawn, as plain blocks

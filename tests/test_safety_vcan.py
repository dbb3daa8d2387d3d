"""Time-aware safety on vcan, with the shipped processes (issue 12). Invariants only.

Captures come from :mod:`support.rawcap` (a raw socket with SO_TIMESTAMPNS at SCHED_FIFO 90):
kernel receive timestamps, independent of the recorder and of the processes under test.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from integration_helpers import CHANNEL, NODE, Bench, Probe, log_events, scenario, stats
from support.transport import VCAN_CHANNEL

from otsm_rt import codec
from otsm_rt.codec import DecodeError, Fault, MsgType

pytestmark = pytest.mark.vcan

NS = 1_000_000_000
RAWCAP = Path(__file__).parent / "support" / "rawcap.py"


@pytest.fixture
def figures(request, capsys):
    """figures(name, value): a measured figure, printed for the guest's log; never asserted."""
    def record(name: str, value: object) -> None:
        with capsys.disabled():
            print(f"\n[safety] {request.node.name}: {name} = {value}", end="")
    return record


class Capture:
    def __init__(self, out: Path) -> None:
        self.out = out
        self.proc = subprocess.Popen([sys.executable, str(RAWCAP), VCAN_CHANNEL, str(out)],
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "ready"

    def stop(self) -> list[tuple[int, int, bytes]]:
        self.proc.send_signal(signal.SIGTERM)
        assert self.proc.wait(timeout=10) == 0
        rows, overflow = [], None
        for line in self.out.read_text().splitlines():
            if line.startswith("# overflow"):
                overflow = int(line.split()[-1])
                continue
            t, cid, data = line.split()
            rows.append((int(t), int(cid, 16), bytes.fromhex(data)))
        assert overflow == 0, f"the capture lost {overflow} frames"
        return rows


def decoded(rows, mtype: MsgType) -> list[tuple[int, object]]:
    aid = codec.frame_id(NODE, mtype)
    out = []
    for t, cid, data in rows:
        if cid != aid:
            continue
        try:
            out.append((t, codec.decode(can.Message(arbitration_id=cid, data=data,
                                                    is_extended_id=False))))
        except DecodeError:
            pass
    return out


def stale_active_commands(rows, max_age_s: float) -> tuple[int, int]:
    """(active commands answering a frame older than *max_age_s* on the wire, active commands).

    The answered frame is the last Encoder frame before the command with that counter (a
    younger one than the true one if 16 or more were skipped: the count is a lower bound)."""
    last_by_ctr: dict[int, int] = {}
    bad = n = 0
    enc_id = codec.frame_id(NODE, MsgType.ENCODER)
    cmd_id = codec.frame_id(NODE, MsgType.FORCE_COMMAND)
    for t, cid, data in rows:
        if cid == enc_id:
            last_by_ctr[data[1] & 0x0F] = t
        elif cid == cmd_id:
            f = codec.decode(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            if f.safe:
                continue
            n += 1
            t_enc = last_by_ctr.get(f.answers)
            if t_enc is not None and t - t_enc > max_age_s * NS:
                bad += 1
    return bad, n


def test_controller_sigstop_sends_no_active_command_from_a_stale_frame(tmp_path, figures):
    # a max age the guest holds (its wake-ups are ms late), far below the 200 ms stall
    scn = scenario("friction", "controller.watchdog.max_feedback_age_periods=20",
                   "controller.watchdog.feedback_timeout_periods=100")
    max_age = scn.controller.max_feedback_age_s
    cap = Capture(tmp_path / "cap.txt")
    try:
        with Bench(tmp_path, scn) as b:
            b.start()
            b.run_for(1.5)
            pid = b.controller.proc.pid
            t_stop = time.time_ns()  # the capture's kernel timestamps are on this clock
            b.controller.proc.send_signal(signal.SIGSTOP)
            time.sleep(0.2)
            b.controller.proc.send_signal(signal.SIGCONT)
            t_cont = time.time_ns()
            b.run_for(1.0)
            assert b.stop(b.controller) == 0, b.controller.log_tail()
            assert b.stop(b.plant) == 0
            assert b.stop(b.recorder) == 0
            cst = stats(b.controller)
    finally:
        rows = cap.stop()
    bad, n = stale_active_commands(rows, max_age)
    figures("sigstop_active_commands_from_stale_frames", (bad, n))
    # the capture saw the loop answer before the stall and after it (no count of frames: the
    # guest's CPU decides how many fit in the run)
    active = [t for t, f in decoded(rows, MsgType.FORCE_COMMAND) if not f.safe]
    assert pid and n == len(active)
    assert any(t < t_stop for t in active) and any(t > t_cont for t in active), (n, t_stop, t_cont)
    assert bad == 0, f"{bad} active commands answered frames older than {max_age * 1e3} ms"
    # the loop saw its own stall and, resuming, answered the newest frame and dropped the ones
    # queued behind it (how many queued is the guest's business: at least one)
    queued = sum(1 for t, _ in decoded(rows, MsgType.ENCODER) if t_stop < t < t_cont)
    assert int(cst["overruns"]) >= 1, cst
    assert queued < 2 or int(cst["superseded"]) + int(cst["stale"]) >= 1, (queued, cst)
    assert cst["faults"] == "none", cst


def test_plant_delay_20_is_the_stale_fault(tmp_path, figures):
    scn = scenario("friction", "plant.stale_command_periods=3")
    with Bench(tmp_path, scn, plant_args=["--delay", "20"]) as b:
        b.start()
        with Probe([MsgType.CONTROLLER_STATUS]) as probe:
            st = probe.wait_for(lambda f: f.faults & Fault.FEEDBACK_STALE,
                                "ControllerStatus with FEEDBACK_STALE")
        assert b.stop(b.controller) == 0, b.controller.log_tail()
        assert b.stop(b.plant) == 0
        assert b.stop(b.recorder) == 0
        cst, pst = stats(b.controller), stats(b.plant)
        logged = log_events(b.controller, "fault")
    assert st.safe
    assert int(pst["stale_commands"]) >= 3 and int(cst["stale_by_drive"]) >= 3, (pst, cst)
    assert any("cause=FEEDBACK_STALE" in ln and "drive refuses" in ln for ln in logged), logged
    figures("delay20_stale_commands_stale_by_drive", (pst["stale_commands"],
                                                        cst["stale_by_drive"]))


def test_five_percent_crc_and_ten_percent_drops_ride_through(tmp_path, figures):
    scn = scenario("friction")  # the shipped E2E thresholds (the guest widens the timeouts)
    with Bench(tmp_path, scn, plant_args=["--corrupt-crc", "0.05", "--drop", "0.1"]) as b:
        b.start()
        b.run_for(3.0)
        assert b.stop(b.controller) == 0, b.controller.log_tail()
        assert b.stop(b.plant) == 0
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        cst, pst = stats(b.controller), stats(b.plant)
    assert cst["faults"] == "none", cst
    assert cst["feedback_link"] == "VALID", cst
    # the faults were really injected at their rates (binomial lower bounds, > 4 sigma below
    # the mean for any run length the guest manages; no frame count is assumed)
    ticks = int(pst["ticks"])
    assert int(pst["injected_corrupt_crc"]) >= 0.02 * ticks > 0, pst
    assert int(pst["injected_drop"]) >= 0.05 * ticks, pst
    status = [r.frame for r in tr.of(MsgType.CONTROLLER_STATUS)]
    assert status[-1].state.name == "STOPPED"
    assert all(f.state.name == "ACTIVE" for f in status[-20:-1])  # ACTIVE to the stop
    x_end = tr.of(MsgType.ENCODER)[-1].frame.position
    figures("crc5_drop10_final_x_rejected_lost", (x_end, cst["rejected"], cst["lost_frames"]))
    assert abs(x_end) < 1e-2, x_end  # it settled: from |x1| = 1


def test_the_emulator_refuses_stale_commands_after_a_controller_stall(tmp_path, figures):
    """A controller that answers FIFO (as before issue 12) stalls 100 ms, then answers its
    backlog oldest first: the answers to old frames never reach the plant."""
    scn = scenario("friction", "plant.stale_command_periods=3",
                   "plant.command_timeout_periods=3")
    STALE_U, FRESH_U = -0.75, 0.25
    with Bench(tmp_path, scn) as b:
        for c in (b.recorder,):
            c.start()
        b._ready([b.recorder])
        with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
            b.plant.start()
            b._ready([b.plant])
            ctr = codec.AliveCounter()
            enc_id = codec.frame_id(NODE, MsgType.ENCODER)

            def answer(frame, u):
                bus.send(codec.encode(codec.ForceCommand(u, frame.counter, counter=ctr.next()),
                                      NODE))

            def serve(seconds):
                t_end = time.monotonic() + seconds
                while time.monotonic() < t_end:
                    m = bus.recv(0.05)
                    if m is not None and m.arbitration_id == enc_id:
                        answer(codec.decode(m), FRESH_U)

            serve(0.5)
            time.sleep(0.1)  # the stall: frames queue in our socket, the drive times out
            backlog = []
            while (m := bus.recv(0)) is not None:
                if m.arbitration_id == enc_id:
                    backlog.append(codec.decode(m))
            assert len(backlog) >= 20, len(backlog)
            # oldest first; the frames 6..9 behind the newest get a force the plant must never
            # apply (the 4-bit Answers counter names them unambiguously for 16 periods)
            for k, f in enumerate(backlog):
                behind = len(backlog) - 1 - k
                answer(f, STALE_U if 6 <= behind <= 9 else FRESH_U)
            serve(0.5)
        assert b.stop(b.plant) == 0
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        pst = stats(b.plant)
    applied = [r.frame.applied_force for r in tr.of(MsgType.EMULATOR_DEBUG)]
    assert any(abs(u - FRESH_U) < 1e-3 for u in applied)
    assert not any(abs(u - STALE_U) < 1e-3 for u in applied), "a stale answer reached the plant"
    assert int(pst["stale_commands"]) >= 4 and int(pst["timeouts"]) >= 1, pst
    figures("stall_stale_commands_refused_rearms", (pst["stale_commands"], pst["rearms"]))

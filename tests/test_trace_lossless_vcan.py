"""The recorder on vcan0 with the real loops running: a stalled recorder loses nothing it saw,
and a SIGKILLed one leaves a file ``otsm-trace recover`` makes readable by any MCAP reader.

The controller and the plant run as shipped (SCHED_FIFO 80, the guest's widened watchdogs so a
stall of the guest does not latch a fault -- faults would not change what is on the bus). The
reference capture is can-utils' ``candump -L`` at SCHED_FIFO 90: on the guest's one CPU a
normal-priority process starves behind the FIFO loops, so only that priority sees every frame.
Frames are matched by the kernel's receive stamp (the same sk_buff reaches every socket, so
candump's microseconds are the recorder's nanoseconds truncated), id and data.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from integration_helpers import CHANNEL, READY_TIMEOUT_S, scenario

from otsm_tools.bench.cli import write_configs
from otsm_tools.bench.procs import Child, wait_ready
from otsm_tools.trace.mcap_io import TraceReader

pytestmark = pytest.mark.vcan

STALL_S = 1.5  # the recorder is SIGSTOPped this long while the loops run
AFTER_CONT_S = 0.05  # then SIGCONT, and SIGTERM this much later
REPEATS = 3
Key = tuple[int, int, str]  # (receive time in us, arbitration id, data as hex)


def _candump_keys(path: Path) -> list[Key]:
    """``(1700000000.123456) vcan0 002#00112233`` lines -> keys (remote/error frames skipped)."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if len(parts) != 3 or not parts[0].startswith("("):
            continue
        sec, _, usec = parts[0].strip("()").partition(".")
        ident, sep, data = parts[2].partition("#")
        if not sep or data.startswith(("R", "#")):
            continue
        out.append((int(sec) * 1_000_000 + int(usec), int(ident, 16), data.upper()))
    return out


def _trace_keys(path: Path) -> list[Key]:
    reader = TraceReader(path, progress=False, warn=lambda _t: None)
    out = []
    for m in reader.messages(("/can/raw",)):
        d = json.loads(m.data)
        out.append((m.log_time // 1000, d["id"], base64.b64decode(d["data"]).hex().upper()))
    return out


class Loops:
    """candump (FIFO 90), then the recorder, then the controller and the plant (FIFO 80) on
    vcan0 -- the bench's order: a process started next to the running FIFO loops on the
    guest's one CPU would take a minute to import Python. ``candump`` is the reference
    capture, ``recorder`` the recorder under test."""

    def __init__(self, out: Path) -> None:
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        scn = scenario("friction")
        self.cpath, self.ppath = write_configs(scn, out, CHANNEL, "socketcan")
        py = sys.executable
        self.mcap = out / "run.mcap"
        self.recorder = Child("recorder", [
            py, "-m", "otsm_tools.trace", "record", "--interface", "socketcan",
            "--channel", CHANNEL, "--out", str(self.mcap), "--config", str(self.cpath),
            "--config", str(self.ppath), "--chunk-kib", "32"], out)
        self.controller = Child("controller", [
            py, "-m", "otsm_rt.cli", "--config", str(self.cpath), "--interface",
            "socketcan", "--channel", CHANNEL, "--auto-enable"], out)
        self.plant = Child("plant", [
            py, "-m", "plant_emulator", "--config", str(self.ppath), "--interface", "socketcan",
            "--channel", CHANNEL], out)
        self.candump = out / "candump.log"
        self.dump: subprocess.Popen | None = None
        self.t_ready_ns = 0

    def start(self) -> None:
        chrt, candump = shutil.which("chrt"), shutil.which("candump")
        assert chrt and candump, "needs chrt (util-linux) and candump (can-utils)"
        with open(self.candump, "wb") as fh:
            self.dump = subprocess.Popen([chrt, "-f", "90", candump, "-L", CHANNEL],
                                         stdout=fh, stderr=subprocess.STDOUT)
        for c in (self.recorder, self.controller, self.plant):
            c.start()
            bad = wait_ready([c], READY_TIMEOUT_S)
            assert bad is None, f"{bad.name} not ready:\n{bad.log_tail(30)}"
            if c is self.recorder:
                self.t_ready_ns = time.time_ns()  # its socket is open: it sees all from here
        deadline = time.monotonic() + READY_TIMEOUT_S
        while self.candump.stat().st_size == 0:  # candump's socket is bound and capturing
            assert self.dump.poll() is None, self.candump.read_text()
            assert time.monotonic() < deadline, "candump captured nothing"
            time.sleep(0.05)

    def stop(self) -> None:
        for c in (self.controller, self.plant, self.recorder):
            if c.proc is not None and c.returncode is None:
                c.terminate()
        if self.dump is not None and self.dump.poll() is None:
            self.dump.send_signal(signal.SIGINT)  # candump writes out its buffer on SIGINT
            try:
                self.dump.wait(10)
            except subprocess.TimeoutExpired:
                self.dump.kill()
                self.dump.wait()


#: The test process (and so every child's start-up) runs at SCHED_FIFO below the recorder, so
#: the loops do not starve the test's own timing (SIGSTOP for exactly the stall, then SIGTERM).
TEST_PRIORITY = 60


@pytest.fixture
def fifo() -> Iterator[None]:
    old = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(TEST_PRIORITY))
    except OSError as exc:
        pytest.fail(f"needs SCHED_FIFO for the test process (root in the guest): {exc}")
    try:
        yield
    finally:
        os.sched_setscheduler(0, *old)


@contextlib.contextmanager
def running(out: Path) -> Iterator[Loops]:
    lp = Loops(out)
    try:
        lp.start()
        yield lp
    finally:
        lp.stop()


def test_a_stalled_recorder_keeps_every_frame_seen_before_its_sigterm(fifo: None,
                                                                    tmp_path: Path) -> None:
    """The issue's case, REPEATS times: SIGSTOP 1.5 s, SIGCONT, SIGTERM 50 ms later, with the
    loops running. Every frame candump saw between the recorder's READY and the SIGTERM is in
    the MCAP, and the recorder's own verdict (metadata) agrees that nothing was lost."""
    for i in range(REPEATS):
        with running(tmp_path / f"run{i}") as lp:
            rec = lp.recorder
            time.sleep(0.3)
            os.kill(rec.proc.pid, signal.SIGSTOP)
            time.sleep(STALL_S)
            os.kill(rec.proc.pid, signal.SIGCONT)
            time.sleep(AFTER_CONT_S)
            t_term = time.time_ns()
            assert rec.terminate(timeout=30) == 0, rec.log_tail(30)
            lo, hi = lp.t_ready_ns // 1000, t_term // 1000
        want = Counter(k for k in _candump_keys(lp.candump) if lo < k[0] < hi)
        have = Counter(_trace_keys(lp.mcap))
        missing = want - have
        assert sum(want.values()) > 1000, (i, sum(want.values()))  # the loops were busy
        assert not missing, (f"run {i}: {sum(missing.values())} of {sum(want.values())} "
                             "frames candump saw before the SIGTERM are not in the trace")
        reader = TraceReader(lp.mcap, progress=False)
        reader.scan()
        end = reader.metadata["recording_end"]
        assert reader.status.complete
        assert end["complete"] == "true" and end["lost"] == "0", end
        assert end["stop_reason"] == "SIGTERM" and end["drain_end"] in (
            "empty", "frame after the stop"), end
        assert int(end["drained"]) > 0  # the stall left frames in the socket: the drain took them


def test_recover_makes_a_sigkilled_recording_readable_by_the_mcap_library(fifo: None,
                                                                           tmp_path: Path
                                                                           ) -> None:
    from mcap.reader import make_reader

    with running(tmp_path / "killed") as lp:
        rec, mcap = lp.recorder, lp.mcap
        deadline = time.monotonic() + 60
        while mcap.stat().st_size < 150_000:  # several complete 32 KiB chunks
            assert rec.alive() and time.monotonic() < deadline, rec.log_tail(30)
            time.sleep(0.05)
        rec.proc.send_signal(signal.SIGKILL)
        rec.proc.wait(10)
        rec.returncode = rec.proc.returncode
    reader = TraceReader(mcap, progress=False, warn=lambda _t: None)
    kept = [(m.topic, m.log_time, m.data) for m in reader.messages()]
    assert reader.status.truncated and not reader.status.complete and kept
    out = tmp_path / "recovered.mcap"
    r = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "recover", str(mcap),
                        str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    with open(out, "rb") as f:
        got = [(ch.topic, m.log_time, m.data)
               for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]
    assert got == kept  # every message up to the last complete chunk, in file order
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count == len(kept)
    info = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "info", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert "recording: incomplete: recovered" in info.stdout, info.stdout


def test_kernel_drops_are_counted_exactly_at_the_stop(fifo: None, tmp_path: Path) -> None:
    """A tiny receive buffer, a stopped recorder and a burst: the socket overflows after the
    last frame it queued, so no later frame carries the count (SO_RXQ_OVFL); the recorder
    reads it at the stop. Kept + counted as lost = sent, exactly, and the trace says where."""
    import can

    from otsm_rt import codec
    from otsm_rt.codec import AliveCounter
    from otsm_tools.trace.integrity import TOPIC_LOSS
    from otsm_tools.trace.report import report_dict

    mcap = tmp_path / "tiny.mcap"
    rec = Child("recorder", [
        sys.executable, "-m", "otsm_tools.trace", "record", "--interface", "socketcan",
        "--channel", CHANNEL, "--out", str(mcap), "--rcvbuf-mib", "0.02", "--json"], tmp_path)
    rec.start()
    try:
        assert wait_ready([rec], READY_TIMEOUT_S) is None, rec.log_tail(30)
        os.kill(rec.proc.pid, signal.SIGSTOP)
        enc = AliveCounter()
        sent = 2000
        with can.Bus(interface="socketcan", channel=CHANNEL) as tx:
            for k in range(sent):
                tx.send(codec.encode(codec.Encoder(1e-3 * k, 0.0, 0, enc.next()), 0))
        os.kill(rec.proc.pid, signal.SIGCONT)
        assert rec.terminate(timeout=30) == 0, rec.log_tail(30)
    finally:
        if rec.returncode is None and rec.proc is not None:
            rec.proc.kill()
    res = json.loads(next(ln for ln in rec.log_path.read_text().splitlines()
                          if ln.startswith("{")))
    assert res["kernel_drops_counted"] and res["dropped_kernel"] > 0
    assert res["frames"] + res["dropped_kernel"] == sent, res
    assert res["complete"] is False and "lost by the recorder" in res["incomplete_why"]
    reader = TraceReader(mcap, progress=False)
    marks = [m.json() for m in reader.messages((TOPIC_LOSS,))]
    assert sum(m["lost"] for m in marks) == res["dropped_kernel"]
    assert reader.metadata["recording_end"]["lost"] == str(res["dropped_kernel"])
    rep = report_dict(mcap)
    assert rep["recorder"]["complete"] is False
    assert rep["recorder"]["lost"] == res["dropped_kernel"]
    assert rep["rejected_frames"] == {}  # the recorder's hole is no sequence fault

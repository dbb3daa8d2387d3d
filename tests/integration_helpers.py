"""Shared machinery of the SocketCAN integration tests (tests/test_integration_vcan.py).

The processes are the shipped ones (``otsm-controller``, ``otsm-plant``, ``otsm-trace record``)
started the way ``otsm-bench`` starts them (:mod:`otsm_tools.bench`, :mod:`otsm_tools.bench.procs`:
own sd_notify socket each, READY=1 awaited). Everything a test asserts comes from what was on the
bus -- the MCAP trace the recorder wrote (its ``/can/raw`` channel, decoded here again with
:func:`otsm_rt.codec.decode`) -- and from the processes' own final ``event=stats`` lines.

Guest timing. In the user-mode-Linux guest the three Python processes (and pytest) share one
slow CPU: vcan round trips of 0.5-1.2 ms, wake-ups 10-20 ms late routinely and up to ~55 ms
under host load (measured). The product's default 3-period watchdogs are meant for a real-time
target; without SCHED_FIFO they trip within the first second in the guest, so every run here
widens the controller's feedback timeout and feedback age bound and the emulator's command
timeout to :data:`GUEST_TIMEOUT_PERIODS` (200 ms at 1 kHz, ~4x the worst stall seen). The watchdogs
themselves are exercised by the kill tests, which check them in periods and frames counted on
the trace.

Controller and plant run with ``--no-rt`` (no SCHED_FIFO). ``OTSM_IT_RT=1`` drops that flag, so
they request SCHED_FIFO/mlockall as in production (permitted in the guest; measured there: the
controller's reaction p99 ~0.6-1.8 ms instead of 2-48 ms, but ksoftirqd, a normal task, is then
starved at times, so frames reach the sockets ms after their kernel stamp).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from support.transport import VCAN_CHANNEL as CHANNEL

from otsm_rt import codec
from otsm_rt.codec import DecodeError, MsgType
from otsm_rt.config import Scenario, load_scenario
from otsm_tools.bench.cli import build_parser as bench_parser
from otsm_tools.bench.cli import last_event, run_processes, write_configs
from otsm_tools.bench.procs import Child, wait_ready
from otsm_tools.trace.frames import iter_raw
from otsm_tools.trace.mcap_io import ReadStatus, TraceReader

NODE = 0
#: READY=1 guard per process (Python start in the guest is 1-2 s; 30 s is a liveness guard).
READY_TIMEOUT_S = 30.0
#: Liveness guard for an awaited bus event (a frame that must come); never a performance limit.
EVENT_TIMEOUT_S = 20.0
#: Watchdog width (periods) for runs in the guest, see the module docstring.
GUEST_TIMEOUT_PERIODS = 200
GUEST_OVERRIDES = (
    f"controller.watchdog.feedback_timeout_periods={GUEST_TIMEOUT_PERIODS}",
    # the feedback age bound likewise: a guest wake-up tens of ms late makes frames that old
    f"controller.watchdog.max_feedback_age_periods={GUEST_TIMEOUT_PERIODS}",
    f"plant.command_timeout_periods={GUEST_TIMEOUT_PERIODS}",
    # and the drive's stale-answer bound (16 = off: a 4-bit counter names no older sample)
    "plant.stale_command_periods=16",
)
RT_FLAGS: tuple[str, ...] = () if os.environ.get("OTSM_IT_RT") == "1" else ("--no-rt",)
#: Final-error bound factor: |x1| <= CHATTER_K * (U + |xi|max)/m * tau^2, see chatter_bound().
CHATTER_K = 16.0


def scenario(name: str, *overrides: str) -> Scenario:
    """A shipped scenario with the guest watchdog widths (and *overrides*) applied."""
    return load_scenario(name, [*GUEST_OVERRIDES, *overrides])


# ----------------------------------------------------------------------------------- trace


@dataclass(slots=True)
class Rec:
    """One frame as the recorder saw it: kernel receive time, the message, the codec's verdict."""

    t_ns: int
    msg: can.Message
    mtype: MsgType | None
    frame: Any  # the decoded frame, None when the codec refused it
    error: DecodeError | None

    @property
    def t(self) -> float:
        return self.t_ns * 1e-9


class Trace:
    """Every ``/can/raw`` frame of an MCAP file, decoded with the codec, in receive order."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        reader = TraceReader(self.path, progress=False, warn=lambda _t: None)
        self.records: list[Rec] = []
        for t_ns, msg in iter_raw(reader):
            mtype = None
            if not msg.is_extended_id and not msg.is_error_frame:
                _node, mtype = codec.split_id(msg.arbitration_id)
            try:
                frame, err = codec.decode(msg), None
            except DecodeError as exc:
                frame, err = None, exc
            self.records.append(Rec(t_ns, msg, mtype, frame, err))
        self.status: ReadStatus = reader.status
        self.metadata: dict[str, dict[str, str]] = dict(reader.metadata)
        self.channels = {c.topic: c.count for c in reader.channels.values()}

    def of(self, mtype: MsgType) -> list[Rec]:
        """Decoded frames of one type."""
        return [r for r in self.records if r.mtype == mtype and r.frame is not None]

    def undecodable(self) -> list[Rec]:
        return [r for r in self.records if r.frame is None]

    def index_of(self, rec: Rec) -> int:
        return next(i for i, r in enumerate(self.records) if r is rec)


def last(recs: Sequence[Rec], pred: Callable[[Rec], bool] = lambda r: True) -> Rec | None:
    return next((r for r in reversed(recs) if pred(r)), None)


def first(recs: Iterable[Rec], pred: Callable[[Rec], bool] = lambda r: True) -> Rec | None:
    return next((r for r in recs if pred(r)), None)


# ------------------------------------------------------------------- encoder/command pairing


@dataclass
class Pairing:
    """Encoder frames matched with the ForceCommand answering them (FIFO, by alive counter).

    ``pairs``: (encoder, command) in order. ``repeats``: safe commands that re-state the last
    answered counter (the controller's timed safe commands and its shutdown command).
    ``orphans``: commands naming no encoder that is waiting for an answer. ``skipped``: encoder
    frames that got no answer although a later one did. ``tail``: encoder frames after the last
    answer (in flight or after the controller stopped). ``max_depth``: the most encoder frames
    waiting when a command answered one of them: the controller's worst lag behind the plant
    (> 15 would make a lone 4-bit counter ambiguous; the in-order match is not).
    """

    pairs: list[tuple[Rec, Rec]] = field(default_factory=list)
    repeats: list[Rec] = field(default_factory=list)
    orphans: list[Rec] = field(default_factory=list)
    skipped: list[Rec] = field(default_factory=list)
    tail: list[Rec] = field(default_factory=list)
    max_depth: int = 0

    def answer_of(self) -> dict[int, Rec]:
        """id(command rec) -> the encoder rec it answers."""
        return {id(c): e for e, c in self.pairs}


def pair_commands(trace: Trace, accept: Callable[[Rec], bool] = lambda r: True) -> Pairing:
    """Match each ForceCommand with the Encoder frame it answers.

    *accept* says which decoded encoder frames a controller would answer (all of them in a
    clean run; the fault test passes those its validator would accept).
    """
    out = Pairing()
    waiting: deque[Rec] = deque()
    last_answer: int | None = None
    for r in trace.records:
        if r.frame is None:
            continue
        if r.mtype == MsgType.ENCODER:
            if accept(r):
                waiting.append(r)
            continue
        if r.mtype != MsgType.FORCE_COMMAND:
            continue
        c = r.frame.answers
        if waiting and waiting[0].frame.counter == c:
            out.max_depth = max(out.max_depth, len(waiting))
            out.pairs.append((waiting.popleft(), r))
            last_answer = c
            continue
        if r.frame.safe and c == last_answer:
            out.repeats.append(r)
            continue
        idx = next((i for i, e in enumerate(waiting) if e.frame.counter == c), None)
        if idx is None:
            out.orphans.append(r)
            continue
        out.max_depth = max(out.max_depth, len(waiting))
        for _ in range(idx):
            out.skipped.append(waiting.popleft())
        out.pairs.append((waiting.popleft(), r))
        last_answer = c
    out.tail = list(waiting)
    return out


def plant_ticks(trace: Trace) -> list[tuple[Rec | None, Rec]]:
    """The emulator's ticks, as (Encoder or None, EmulatorDebug) in order.

    A tick sends its Encoder frame (unless dropped or silent), then its EmulatorDebug frame, in
    that order from one socket, so each EmulatorDebug closes one tick. (Delay injection would
    break this pairing; the tests do not use it.)
    """
    ticks: list[tuple[Rec | None, Rec]] = []
    pending: Rec | None = None
    for r in trace.records:
        if r.mtype == MsgType.ENCODER:
            assert pending is None, f"two Encoder frames in one tick at {r.t_ns}"
            pending = r
        elif r.mtype == MsgType.EMULATOR_DEBUG:
            ticks.append((pending, r))
            pending = None
    assert pending is None, "an Encoder frame after the plant's last EmulatorDebug frame"
    return ticks


# ----------------------------------------------------------------------- closed-loop timing


def hold_ages(trace: Trace, pairing: Pairing, t_from_ns: int, t_to_ns: int) -> list[float]:
    """For every plant tick in [t_from, t_to]: how old the sample is whose command acted on it.

    The emulator integrates (t_(k-1), t_k] with the newest command received before tick k; that
    command was computed from the encoder sample at t_i, so the plant ran on information
    t_k - t_i old. Tick k is stamped by its Encoder frame (sent right after the drain); a command
    stamped between the drain and that frame is attributed one tick early, hence "+ one nominal
    period" by the caller. In the ideal 1 kHz loop every age is one period.
    """
    sample_of = pairing.answer_of()
    current: int | None = None
    ages: list[float] = []
    for r in trace.records:
        if r.frame is None:
            continue
        if r.mtype == MsgType.FORCE_COMMAND:
            e = sample_of.get(id(r))
            if e is not None:
                current = e.t_ns
        elif r.mtype == MsgType.ENCODER and current is not None and t_from_ns <= r.t_ns <= t_to_ns:
            ages.append((r.t_ns - current) * 1e-9)
    return ages


def chatter_bound(mass: float, force_bound: float, xi_bound: float, tau_s: float) -> float:
    """Bound on |x1| in the converged loop when each command acts for at most *tau_s*.

    With u = -U sign(s) held for tau, the state can run the wrong way for at most tau at the
    largest acceleration (U + |xi|max)/m, so the limit cycle scales as a_max * tau^2. Offline
    runs of the emulator's exact tick semantics (reference scenarios, ticks missing with
    probability up to 0.5 and up to 30 periods long, answers up to 10 ticks late; script in the
    report of issue #7) gave max |x1| <= 8.6 * a_max * tau^2 over the last 0.3 s with tau the
    longest hold over the last 0.6 s; CHATTER_K = 16 leaves a factor ~2.
    At the nominal 1 kHz (tau = 1-2 ms) the bound is 2.4e-4 .. 1e-3.
    """
    a_max = (force_bound + xi_bound) / mass
    return CHATTER_K * a_max * tau_s * tau_s


# ------------------------------------------------------------------------------- processes


def stats(child: Child) -> dict[str, str]:
    """Fields of the child's final ``event=stats`` line (empty when it printed none)."""
    return last_event(child.log_path, "stats")


def log_events(child: Child, name: str) -> list[str]:
    """Every log line of *child* with ``event=<name>``."""
    try:
        lines = child.log_path.read_text(errors="replace").splitlines()
    except OSError:
        return []
    return [ln for ln in lines if f"event={name} " in ln + " "]


def by_reason(controller_stats: dict[str, str]) -> dict[str, int]:
    """``rejected_by_reason=BAD_CRC:3,REPEATED:2`` -> {"BAD_CRC": 3, "REPEATED": 2}."""
    text = controller_stats.get("rejected_by_reason", "none")
    if text in ("", "none"):
        return {}
    out = {}
    for item in text.split(","):
        k, _, v = item.partition(":")
        out[k] = int(v)
    return out


@dataclass
class CleanRun:
    """The result of one ``otsm_tools.bench.run_processes`` run (controller stopped first)."""

    name: str
    scenario: Scenario
    out: Path
    errors: list[str]
    children: dict[str, Child]
    trace: Trace
    wall_s: float

    def stats(self, name: str) -> dict[str, str]:
        return stats(self.children[name])


def clean_run(name: str, out: Path, duration_s: float) -> CleanRun:
    """A fault-free closed-loop run of scenario *name* via the bench's own orchestration."""
    scn = scenario(name)
    args = bench_parser().parse_args([
        "--channel", CHANNEL, "--duration", str(duration_s), "--json", *RT_FLAGS,
        "--ready-timeout", str(READY_TIMEOUT_S)])
    t0 = time.monotonic()
    res = run_processes(args, scn, out)
    wall = time.monotonic() - t0
    children = {c.name: c for c in res["children"]}
    mcap = Path(res["mcap"])
    assert mcap.exists(), f"{name}: no trace at {mcap}; errors: {res['errors']}"
    return CleanRun(name, scn, out, list(res["errors"]), children, Trace(mcap), wall)


class Bench:
    """Recorder + controller + plant as processes, driven step by step by a test.

    The same command lines as ``otsm-bench`` (:func:`otsm_tools.bench.run_processes`), but the
    test decides when to kill or stop which process. Everything still alive is stopped on exit.
    """

    def __init__(self, out: Path, scn: Scenario, *, plant_args: Sequence[str] = (),
                 controller_args: Sequence[str] = ()) -> None:
        self.out = out
        self.scenario = scn
        out.mkdir(parents=True, exist_ok=True)
        cpath, ppath = write_configs(scn, out, CHANNEL, "socketcan")
        self.mcap = out / "run.mcap"
        py = sys.executable
        self.recorder = Child("recorder", [
            py, "-m", "otsm_tools.trace", "record", "--interface", "socketcan", "--channel",
            CHANNEL, "--out", str(self.mcap), "--config", str(cpath), "--config", str(ppath),
            "--meta", f"scenario={scn.name}", *RT_FLAGS], out)  # FIFO below the loops, or not
        self.controller = Child("controller", [
            py, "-m", "otsm_rt.cli", "--config", str(cpath), "--interface", "socketcan",
            "--channel", CHANNEL, "--auto-enable", *RT_FLAGS, *controller_args], out)
        self.plant = Child("plant", [
            py, "-m", "plant_emulator", "--config", str(ppath), "--interface", "socketcan",
            "--channel", CHANNEL, *RT_FLAGS, *plant_args], out)
        self.children = [self.recorder, self.controller, self.plant]

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        for c in (self.controller, self.plant, self.recorder):
            if c.alive():  # also a child the test killed and started again
                c.terminate()

    def start(self) -> None:
        """Recorder and controller first (they must see the plant's first frame), then the plant."""
        for c in (self.recorder, self.controller):
            c.start()
        self._ready([self.recorder, self.controller])
        self.plant.start()
        self._ready([self.plant])

    def _ready(self, children: list[Child]) -> None:
        bad = wait_ready(children, READY_TIMEOUT_S)
        if bad is not None:
            raise AssertionError(f"{bad.name} did not send READY=1 within {READY_TIMEOUT_S} s "
                                 f"(exit {bad.proc.poll() if bad.proc else None}):\n"
                                 f"{bad.log_tail(30)}")

    def run_for(self, seconds: float, alive: Sequence[Child] | None = None) -> None:
        """Let the run go on; every child in *alive* (default: all started) must stay up."""
        watch = [c for c in (alive if alive is not None else self.children) if c.proc]
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            for c in watch:
                c.poll_notify()
                if not c.alive():
                    raise AssertionError(f"{c.name} died (exit {c.proc.poll()}):\n"
                                         f"{c.log_tail(30)}")
            time.sleep(0.05)

    def kill(self, child: Child, sig: int = signal.SIGKILL) -> None:
        assert child.alive(), f"{child.name} is not running:\n{child.log_tail()}"
        child.proc.send_signal(sig)
        child.proc.wait(timeout=10)
        child.returncode = child.proc.returncode
        if child.notify is not None:
            child.notify.close()
            child.notify = None

    def stop(self, child: Child) -> int:
        """SIGTERM (SIGKILL after 10 s) and the exit code."""
        return child.terminate()

    def trace(self) -> Trace:
        return Trace(self.mcap)


# ------------------------------------------------------------------------------ bus probe


class Probe:
    """The test's own node on the bus: kernel-filtered to the few ids it waits for.

    Opened before the event it waits for, so nothing is missed. Waiting is for *events* (a
    frame with a property); the timeout is a liveness guard only.
    """

    def __init__(self, types: Iterable[MsgType], node: int = NODE) -> None:
        self.ids = {codec.frame_id(node, t) for t in types}
        self.bus = can.Bus(interface="socketcan", channel=CHANNEL,
                           can_filters=[{"can_id": i, "can_mask": 0x7FF, "extended": False}
                                        for i in sorted(self.ids)])

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.bus.shutdown()

    def wait_for(self, pred: Callable[[Any], bool], what: str,
                 timeout: float = EVENT_TIMEOUT_S) -> Any:
        """The first decoded frame with ``pred(frame)``; AssertionError after *timeout*."""
        t_end = time.monotonic() + timeout
        while (left := t_end - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=min(left, 0.5))
            if msg is None or msg.arbitration_id not in self.ids:
                continue
            try:
                f = codec.decode(msg)
            except DecodeError:
                continue
            if pred(f):
                return f
        raise AssertionError(f"no {what} on {CHANNEL} within {timeout} s")

    def count(self, pred: Callable[[Any], bool], n: int, what: str,
              timeout: float = EVENT_TIMEOUT_S) -> None:
        """Wait until *n* frames with ``pred(frame)`` were seen."""
        for i in range(n):
            self.wait_for(pred, f"{what} ({i + 1} of {n})", timeout)


def send_frame(frame: Any, node: int = NODE) -> None:
    """Send one frame from the test (own short-lived socket)."""
    with can.Bus(interface="socketcan", channel=CHANNEL) as bus:
        bus.send(codec.encode(frame, node))


def fmt(x: float) -> str:
    return "nan" if not math.isfinite(x) else f"{x:.3g}"

#!/usr/bin/env python3
"""The controller's distance to the floor: its reaction latency beside the cheapest possible answers.

One 1 kHz plant (``otsm-plant --scenario none``, real-time setup as shipped: SCHED_FIFO 80) is
answered in turn, A/B/A/B for ``--rounds`` rounds of ``--seconds`` each, by

* ``controller``: ``otsm-controller --auto-enable``, the real daemon with its shipped config but
  for ``realtime.priority`` (the responder priority below) and a 1 s feedback watchdog (a guest
  stall under host load must not latch FEEDBACK_TIMEOUT and put it on its safe-command path);
* ``c``: ``benchmarks/floor_echo.c``, compiled here with ``cc``: a raw AF_CAN socket that answers
  each Encoder frame with a precomputed ForceCommand (one read, one write);
* ``cshaped``: the same C program with ``--shape controller``: the system calls the lean path
  makes per wake-up (``poll``, one ``recvmmsg`` drain with kernel stamps, a clock read, the
  ``write``, a clock read after it) and no computation. ``controller/cshaped`` is what the
  Python work itself costs; ``cshaped/c`` is what the controller's obligations (freshness from a
  clock read, answering only the newest frame) cost in system calls on this kernel;
* ``python``: the same in Python (``socket.AF_CAN``, ``recv_into`` a preallocated buffer, the same
  precomputed frames);
* ``cangw``: the kernel's CAN gateway (can-utils ``cangw``) rewriting each Encoder frame on vcan0
  into a ForceCommand on vcan0 itself (``-i``: route to the incoming interface; ``-e``: loop it
  back to local sockets, without which a vcan drops it). No process runs at all.

The echo frames are ``otsm_rt.codec.encode(ForceCommand(force=0.0, answers=a, counter=c))``
packed by python-can's ``build_can_frame`` (the bytes the daemon writes), 256 of them indexed
``counter << 4 | answers``: valid for the plant (CRC, alive counter in sequence), so it keeps
applying them. The gateway's frames are valid too: it keeps the Encoder's alive counter (AND
mask), zeroes the rest (force 0.0) and computes the CRC with its own AUTOSAR profile-2 CRC8 and
our 16 data ids (``-c``/``-p``). Its ``answers`` field stays 0 (a gateway cannot move a nibble),
so its answers are paired by their alive counter, which is the Encoder's.

Reaction latency = kernel receive timestamp of the Encoder frame -> kernel timestamp of the
ForceCommand answering it, both from an independent capture socket (SO_TIMESTAMPNS, with
SO_RXQ_OVFL counting what the kernel dropped: ``otsm-trace record``'s socket reader), paired by
the ``answers`` field in arrival order. Each turn also counts the plant's Encoder frames against
those due: a turn below 95 % is flagged LOST TICKS (whole periods lost -- host stalls, or a
responder busy longer than a period on one CPU) and still pooled.

Priorities (``--responder-priority``, ``--capture-priority``), highest first:

* responder, SCHED_FIFO 82: above the plant. On a real axis the drive and the controller do not
  share a CPU, so the controller never waits for the drive's tick; in the one-CPU UML guest the
  responder must likewise preempt the plant as soon as the Encoder frame arrives, not wait until
  the plant has sent the rest of its tick.
* capture (this script), FIFO 81: *below* the responder, because it is woken by the same frame
  and on one CPU a capture above the responder would put its own per-frame work between the
  frame and the answer; it may read late without harm, the kernel stamped every frame on
  arrival. *Above* the plant, so that a guest starved by host load (the plant's loop then takes
  all the CPU the guest gets) cannot starve the bench itself; the price is that the plant's tick
  waits for the capture's read, which no figure here measures. The children start at this
  priority (inherited) and then take their own, so a Python start-up does not crawl behind the
  plant as SCHED_OTHER would.
* plant, FIFO 80 as shipped (config/plant.yaml).
* the UML guest runs ksoftirqd at FIFO 90 (tools/testbed/uml.py), and this script turns the
  guest kernel's RT throttling off (see ``_rt_throttling``; a native host's is left alone).

Where it runs: natively when ``--channel`` (vcan0) is usable here (``otsm-vcan``), else the
script re-runs itself inside one user-mode-Linux guest session (``tools/uml_run.py``), so every
responder is measured on the same kernel, CPU and load (run under ``tools/uml_run.py`` by hand,
it finds vcan0 and runs natively in that guest). Guest figures are several times native
ones (every system call is a ptrace round trip through the host); compare responders within one
run -- the ratios -- not with native figures.

    python benchmarks/bench_floor.py [--rounds 3] [--seconds 5] [--json] [--where auto|native|uml]

Prints figures, asserts nothing. Needs root (or CAP_SYS_NICE/CAP_NET_ADMIN) for the priorities
and the gateway rule, ``cc`` for the C echo and can-utils for ``cangw`` (``tools/install``); a
responder that cannot run is skipped with the reason.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from otsm_rt import codec  # noqa: E402
from otsm_rt.codec import ForceCommand, MsgType  # noqa: E402
from otsm_rt.stats import percentile_sorted  # noqa: E402

C_SOURCE = ROOT / "benchmarks" / "floor_echo.c"
CONTROLLER_YAML = ROOT / "config" / "controller.yaml"
PLANT_YAML = ROOT / "config" / "plant.yaml"

RESPONDERS = ("controller", "c", "cshaped", "python", "cangw")
LABELS = {"controller": "otsm-controller", "c": "C echo", "cshaped": "C, controller's syscalls",
          "python": "Python echo", "cangw": "kernel cangw"}
RESPONDER_PRIORITY = 82
CAPTURE_PRIORITY = 81
#: The controller's feedback watchdog for the run (periods, 1 s at 1 kHz): a stall of the guest
#: under host load (tens of ms, measured) must not latch FEEDBACK_TIMEOUT and turn the measured
#: path into the safe-command path. The watchdog is not what this bench measures.
FEEDBACK_TIMEOUT_PERIODS = 1000
QUANTILES = (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))
#: A turn in which the plant sent fewer than this share of its due Encoder frames lost whole
#: periods: host stalls (other guests, other jobs) or, on one CPU, a responder busy for longer
#: than a period. Such turns are flagged, never left out (that would hide the second cause).
STEADY_TICKS = 0.95

CAN_MTU = 16  # sizeof(struct can_frame)
TABLE_LEN = 256  # 16 alive counters x 16 answered counters
#: Encoder frames kept waiting for an answer; older ones count as unanswered. Below 16, so a
#: stale answer can never be paired with a frame one counter wrap later.
PAIR_WINDOW = 8
FIRST_ANSWER_TIMEOUT_S = 60.0  # liveness guard (Python start in the guest is seconds)

GUEST_CAVEAT = (
    "UML guest: one guest CPU pinned to one host CPU; every system call and context switch is a "
    "ptrace round trip through the host kernel (a clock read costs ~8 us), so absolute figures "
    "are several times a native kernel's and move with host load. Compare the responders of one "
    "run (the ratios), not these figures with native ones.")


# ----------------------------------------------------------------------------------- frames


def table_index(counter: int, answers: int) -> int:
    """Where the echo finds its frame: own alive *counter* and the Encoder counter it answers
    (floor_echo.c computes the same ``counter << 4 | answers``)."""
    return (counter << 4) | answers


def echo_table(node_id: int) -> bytes:
    """The 256 ForceCommand frames of the echoes, as ``struct can_frame`` bytes, in
    :func:`table_index` order: the codec's frames (force 0.0, not safe, no fault), packed the way
    python-can writes them to the socket."""
    from can.interfaces.socketcan.socketcan import build_can_frame

    out = bytearray(TABLE_LEN * CAN_MTU)
    for c in range(16):
        for a in range(16):
            msg = codec.encode(ForceCommand(force=0.0, answers=a, safe=False, fault=False,
                                            counter=c), node_id)
            i = table_index(c, a) * CAN_MTU
            out[i:i + CAN_MTU] = build_can_frame(msg)
    return bytes(out)


def py_echo(sock: socket.socket, table: bytes) -> None:
    """Answer every frame read from *sock* with its precomputed frame until end of input.

    The Python floor: one ``recv_into`` a preallocated buffer, one ``send`` of a prebuilt
    ``bytes``, the alive counter as a small int. Byte 9 of a ``struct can_frame`` is data[1],
    whose low nibble is the Encoder's alive counter.
    """
    frames = [table[i * CAN_MTU:(i + 1) * CAN_MTU] for i in range(TABLE_LEN)]
    buf = bytearray(CAN_MTU)
    recv_into = sock.recv_into
    send = sock.send
    c = 0
    while True:
        n = recv_into(buf)
        if n == CAN_MTU:
            try:
                send(frames[(c << 4) | (buf[9] & 0x0F)])
            except OSError:  # ENOBUFS: drop this answer, keep the counter (still in sequence)
                continue
            c = (c + 1) & 0x0F
        elif n == 0:
            return


def _raw_socket(channel: str, can_id: int) -> socket.socket:
    """A CAN_RAW socket on *channel* passing exactly the standard data frame *can_id*."""
    import struct

    s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    mask = socket.CAN_SFF_MASK | socket.CAN_EFF_FLAG | socket.CAN_RTR_FLAG
    s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, struct.pack("=II", can_id, mask))
    s.bind((channel,))
    return s


def gateway_rule(channel: str, node_id: int) -> list[str]:
    """cangw arguments (after -A/-D): Encoder -> a valid ForceCommand of *node_id*, on *channel*.

    AND keeps data[1]'s low nibble (the alive counter) and clears the rest (force 0.0, answers 0,
    no flags); SET puts the ForceCommand id; the CRC8 over data[1..7] (init 0xFF, xor-out 0xFF,
    the CRC-8-H2F table) with profile 2 (the data id indexed by the counter) is the codec's CRC.
    """
    from otsm_rt import e2e

    enc = codec.frame_id(node_id, MsgType.ENCODER)
    cmd = codec.frame_id(node_id, MsgType.FORCE_COMMAND)
    crctab = "".join(f"{b:02X}" for b in e2e.CRC8_TABLE)
    dids = "".join(f"{d:02X}" for d in e2e.data_ids(cmd))
    return ["-s", channel, "-d", channel, "-e", "-i", "-f", f"{enc:03X}:C00007FF",
            "-m", "AND:D:0.0.000F000000000000", "-m", f"SET:I:{cmd:03X}.0.0000000000000000",
            "-c", f"1:7:0:{e2e.CRC8_H2F_INIT:02X}:{e2e.CRC8_H2F_XOROUT:02X}:{crctab}",
            "-p", f"2:{dids}"]


# ---------------------------------------------------------------------------------- figures

#: One captured frame: (kernel timestamp ns, arbitration id, the 8 data bytes).
Frame = tuple[int, int, bytes]


@dataclass
class Paired:
    """Encoder frames matched with their answers: latencies (us) and what did not match."""

    latency_us: list[float] = field(default_factory=list)
    unanswered: int = 0  # Encoder frames a later answer skipped, or that left the window
    orphans: int = 0  # answers naming no waiting Encoder frame (repeats, stale answers)
    encoders: int = 0
    answers: int = 0


def pair(frames: Iterable[Frame], enc_id: int, cmd_id: int, by: str = "answers") -> Paired:
    """Pair each answer (``cmd_id``) with the Encoder frame (``enc_id``) it answers.

    *by* = ``answers``: the answer names the Encoder counter in data[1] bits 4-7 (the daemon and
    the echoes); ``counter``: in bits 0-3 (the gateway keeps the Encoder's own counter). The
    oldest waiting Encoder frame with that counter is the one answered; waiting frames before it
    were skipped. Frames must be in capture (= kernel timestamp) order.
    """
    if by not in ("answers", "counter"):
        raise ValueError(f"by must be 'answers' or 'counter', got {by!r}")
    shift = 4 if by == "answers" else 0
    out = Paired()
    waiting: deque[tuple[int, int]] = deque()
    for t_ns, can_id, data in frames:
        if can_id == enc_id:
            out.encoders += 1
            if len(waiting) == PAIR_WINDOW:
                waiting.popleft()
                out.unanswered += 1
            waiting.append((data[1] & 0x0F, t_ns))
        elif can_id == cmd_id:
            out.answers += 1
            key = (data[1] >> shift) & 0x0F
            idx = next((i for i, (c, _) in enumerate(waiting) if c == key), None)
            if idx is None:
                out.orphans += 1
                continue
            for _ in range(idx):
                waiting.popleft()
                out.unanswered += 1
            out.latency_us.append((t_ns - waiting.popleft()[1]) / 1e3)
    return out


def summary(values: Sequence[float]) -> dict[str, float | int | None]:
    """``{p50, p99, p999, max, n}`` of *values* (us, rounded to 0.1); None for each when empty."""
    ordered = sorted(values)
    if not ordered:
        return {k: None for k, _ in QUANTILES} | {"max": None, "n": 0}
    out: dict[str, float | int | None] = {
        k: round(percentile_sorted(ordered, q), 1) for k, q in QUANTILES}
    return out | {"max": round(ordered[-1], 1), "n": len(ordered)}


def ratio(a: dict[str, Any], b: dict[str, Any], key: str) -> float | None:
    """a[key] / b[key] rounded to 0.01, None when either is missing or b is 0."""
    x, y = a.get(key), b.get(key)
    if x is None or not y:
        return None
    return round(x / y, 2)


def pool(phases: Sequence[dict[str, Any]], samples: Sequence[Sequence[float]]) -> dict[str, Any]:
    """Figures per responder pooled over its turns that ran, and their ratios to the C echo:
    ``{turns, pooled: {name: summary}, ratios: {"name/c": {p50, p99}}}``."""
    by_name: dict[str, list[float]] = {}
    turns = 0
    for ph, lat in zip(phases, samples, strict=True):
        if "error" not in ph:
            turns += 1
            by_name.setdefault(ph["responder"], []).extend(lat)
    pooled = {name: summary(v) for name, v in by_name.items()}
    ratios = {f"{name}/c": {k: ratio(pooled[name], pooled["c"], k) for k in ("p50", "p99")}
              for name in ("controller", "cshaped", "python", "cangw")
              if name in pooled and "c" in pooled}
    if "controller" in pooled and "cshaped" in pooled:
        ratios["controller/cshaped"] = {k: ratio(pooled["controller"], pooled["cshaped"], k)
                                        for k in ("p50", "p99")}
    return {"turns": turns, "pooled": pooled, "ratios": ratios}


def would_reject(frames: Iterable[Frame], node_id: int, cmd_id: int) -> dict[str, int]:
    """What the plant's own receive gate (RxValidator) makes of the captured answers, by reason:
    shows that an echo's frames are valid commands, not just fast ones."""
    import can

    from otsm_rt.validate import RxValidator

    v = RxValidator(node_id, [MsgType.FORCE_COMMAND])
    for _, can_id, data in frames:
        if can_id == cmd_id:
            v.check(can.Message(arbitration_id=can_id, is_extended_id=False, dlc=len(data),
                                data=data))
    return v.counts_by_reason()


# ---------------------------------------------------------------------------------- the run


class Capture:
    """The independent observer: a SocketCAN socket passing Encoder and ForceCommand frames,
    read with their kernel timestamps (the recorder's reader, so one parser of ancillary data)."""

    def __init__(self, channel: str, node_id: int) -> None:
        import can

        from otsm_tools.trace.record import SocketcanSource

        self.bus = can.Bus(interface="socketcan", channel=channel, can_filters=codec.can_filters(
            node_id, [MsgType.ENCODER, MsgType.FORCE_COMMAND]))
        self.src = SocketcanSource(self.bus)

    def drain(self) -> list[Frame]:
        out: list[Frame] = []
        while batch := self.src.recv_batch(0.0, 4096):
            out += [(t, m.arbitration_id, bytes(m.data)) for t, m in batch]
        return out

    def collect(self, seconds: float) -> list[Frame]:
        """Every frame that arrives during the next *seconds*: wait for one, then take all that
        are queued (the Encoder frame and its answer, which ran first at a higher priority)."""
        out: list[Frame] = []
        end = time.monotonic() + seconds
        recv_batch = self.src.recv_batch
        while (left := end - time.monotonic()) > 0:
            out += [(t, m.arbitration_id, bytes(m.data)) for t, m in recv_batch(min(left, 0.1))]
        return out

    def close(self) -> None:
        self.bus.shutdown()


def _sched_of(pid: int) -> str:
    """``FIFO 82`` / ``OTHER``: what the process really runs at."""
    try:
        pol = os.sched_getscheduler(pid)
        prio = os.sched_getparam(pid).sched_priority
    except OSError as exc:
        return f"? ({exc.strerror})"
    pol &= ~os.SCHED_RESET_ON_FORK  # a flag, not a policy
    name = {os.SCHED_FIFO: "FIFO", os.SCHED_RR: "RR", os.SCHED_OTHER: "OTHER"}.get(pol, str(pol))
    return f"{name} {prio}" if prio else name


RT_RUNTIME = "/proc/sys/kernel/sched_rt_runtime_us"


def _rt_throttling(guest: bool) -> str:
    """Turn the kernel's RT throttling off in the UML guest (never natively); say what it is.

    Why: in a guest on a loaded host the real-time tasks' accounted run time reaches the default
    950 ms per 1 s, and the kernel then freezes every FIFO task for the rest of the second:
    a ~58 ms gap once per second (measured), which a responder is caught in with a probability
    that grows with its own run time per frame -- a guest artifact that would land on the
    slowest responder. The guest is this run's own kernel; a host's setting is left alone.
    """
    try:
        with open(RT_RUNTIME) as fh:
            runtime = fh.read().strip()
    except OSError as exc:
        return f"unknown ({exc.strerror})"
    if not guest or runtime == "-1":
        return "off" if runtime == "-1" else f"on ({runtime} us per second)"
    try:
        with open(RT_RUNTIME, "w") as fh:
            fh.write("-1\n")
    except OSError as exc:
        return f"on ({runtime} us per second; cannot turn it off: {exc.strerror})"
    return f"off for this guest (was {runtime} us per second)"


def _load_can_gw() -> str | None:
    """None when the kernel's can-gw module is loaded (loading it if needed), else why not."""
    if os.path.isdir("/sys/module/can_gw"):
        return None
    if shutil.which("modprobe"):
        subprocess.run(["modprobe", "can-gw"], capture_output=True, check=False)
    if not os.path.isdir("/sys/module/can_gw"):
        # the UML guest has no /lib/modules for its kernel: load from the UML package by path
        from otsm_tools.testbed.uml import UML_MODULES, UmlError, module_paths

        moddir = os.path.join(UML_MODULES, os.uname().release)
        if os.path.isdir(moddir):
            try:
                paths = module_paths(moddir, ["can-gw"])
            except UmlError as exc:
                return str(exc)
            for path in paths:
                name = os.path.basename(path).split(".ko")[0].replace("-", "_")
                if not os.path.isdir(f"/sys/module/{name}"):
                    subprocess.run(["insmod", path], capture_output=True, check=False)
    if os.path.isdir("/sys/module/can_gw"):
        return None
    return "the kernel's can-gw module does not load (modprobe can-gw)"


def _compile_echo(workdir: Path) -> Path:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (apt-get install gcc libc6-dev)")
    exe = workdir / "floor_echo"
    proc = subprocess.run([cc, "-O2", "-Wall", "-o", str(exe), str(C_SOURCE)],
                          capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"cc {C_SOURCE.name} failed:\n{proc.stderr}")
    return exe


@dataclass
class Run:
    """Everything one run shares: bus, node, the capture and where the children's files go."""

    args: argparse.Namespace
    workdir: Path
    node_id: int
    capture: Capture
    table_path: Path
    echo_exe: Path | None
    skipped: dict[str, str]
    period_s: float

    @property
    def enc_id(self) -> int:
        return codec.frame_id(self.node_id, MsgType.ENCODER)

    @property
    def cmd_id(self) -> int:
        return codec.frame_id(self.node_id, MsgType.FORCE_COMMAND)


def _responder_argv(run: Run, name: str) -> list[str]:
    a = run.args
    prio = str(a.responder_priority)
    if name == "controller":
        return [sys.executable, "-m", "otsm_rt.cli", "--config", str(CONTROLLER_YAML),
                "--interface", "socketcan", "--channel", a.channel, "--auto-enable",
                "--set", f"realtime.priority={prio}",
                "--set", f"watchdog.feedback_timeout_periods={FEEDBACK_TIMEOUT_PERIODS}"]
    if name in ("c", "cshaped"):
        assert run.echo_exe is not None
        return [str(run.echo_exe), "--table", str(run.table_path), "--iface", a.channel,
                "--id", hex(run.enc_id), "--prio", prio,
                "--shape", "controller" if name == "cshaped" else "echo"]
    if name == "python":
        return [sys.executable, str(Path(__file__).resolve()), "--py-echo", "--table",
                str(run.table_path), "--channel", a.channel, "--node", str(run.node_id),
                "--responder-priority", prio]
    raise ValueError(name)


def run_phase(run: Run, name: str, rnd: int) -> tuple[dict[str, Any], list[float]]:
    """One turn of one responder: start it, wait for its first answer, warm up, capture
    ``--seconds``, stop it; return its figures and its latencies (us)."""
    from otsm_tools.bench.cli import last_event
    from otsm_tools.bench.procs import Child

    a = run.args
    cap = run.capture
    cap.drain()
    child: Child | None = None
    rule = gateway_rule(a.channel, run.node_id)
    info: dict[str, Any] = {"responder": name, "round": rnd}
    if name == "cangw":
        proc = subprocess.run(["cangw", "-A", *rule], capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            info["error"] = f"cangw -A failed ({proc.returncode}): {proc.stdout}{proc.stderr}"
            return info, []
        info["sched"] = "kernel (softirq)"
    else:
        child = Child(f"{name}-{rnd}", _responder_argv(run, name), run.workdir)
        child.start()
    try:
        deadline = time.monotonic() + FIRST_ANSWER_TIMEOUT_S
        while not any(f[1] == run.cmd_id for f in cap.collect(0.05)):
            if (child is not None and not child.alive()) or time.monotonic() > deadline:
                info["error"] = "no answer on the bus" + (
                    f"; {child.name} exited {child.proc.poll() if child.proc else None}:\n"
                    f"{child.log_tail()}" if child is not None else "")
                return info, []
        if child is not None and child.proc is not None:
            info["sched"] = _sched_of(child.proc.pid)
        cap.collect(a.warmup)
        drops0 = cap.src.kernel_drops
        t0 = time.monotonic()
        frames = cap.collect(a.seconds)
        info["seconds"] = round(time.monotonic() - t0, 2)
        info["expected_encoders"] = round(info["seconds"] / run.period_s)
        if child is not None and not child.alive():
            info["error"] = f"{child.name} died during the capture:\n{child.log_tail()}"
    finally:
        if child is not None:
            child.terminate()
        else:
            subprocess.run(["cangw", "-D", *rule], capture_output=True, check=False)
    p = pair(frames, run.enc_id, run.cmd_id, "counter" if name == "cangw" else "answers")
    info |= {"latency_us": summary(p.latency_us), "encoders": p.encoders, "answers": p.answers,
             "unanswered": p.unanswered, "orphans": p.orphans,
             "plant_would_reject": would_reject(frames, run.node_id, run.cmd_id),
             "capture_kernel_drops": cap.src.kernel_drops - drops0,
             "lost_ticks": p.encoders < STEADY_TICKS * info["expected_encoders"]}
    if name == "controller" and child is not None:
        st = last_event(child.log_path, "stats")
        info["daemon"] = {k: st.get(k) for k in (
            "cycles", "safe_commands", "faults", "rejected", "latency_p50_us", "latency_p99_us",
            "cpu_percent")}
    return info, p.latency_us


def _machine() -> dict[str, Any]:
    guest = bool(os.environ.get("OTSM_UML_GUEST"))
    out: dict[str, Any] = {
        "machine": "UML guest" if guest else "native", "node": platform.node(),
        "kernel": platform.release(), "cpus": os.cpu_count(), "python": platform.python_version(),
        "loadavg_start": " ".join(f"{x:.2f}" for x in os.getloadavg())}
    host = os.environ.get("OTSM_FLOOR_HOST")
    if host:
        out["host"] = json.loads(host)
    return out


def bench(args: argparse.Namespace) -> dict[str, Any]:
    """The whole run on this kernel (native or already inside the guest)."""
    import signal

    from otsm_rt.config import load_plant_config
    from otsm_tools.bench.cli import last_event
    from otsm_tools.bench.procs import Child, wait_ready

    # SIGTERM (a timeout, kill) must stop the children too: they run in their own sessions.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    t_start = time.monotonic()
    info = _machine()
    pcfg = load_plant_config(PLANT_YAML)
    if args.logs:
        workdir = Path(args.logs).resolve()
        workdir.mkdir(parents=True, exist_ok=True)
    else:
        workdir = Path(tempfile.mkdtemp(prefix="otsm-floor-"))
    table_path = workdir / "echo_frames.bin"
    table_path.write_bytes(echo_table(pcfg.node_id))
    skipped: dict[str, str] = {}
    echo_exe = None
    if "c" in args.responders or "cshaped" in args.responders:
        try:
            echo_exe = _compile_echo(workdir)
        except RuntimeError as exc:
            for name in ("c", "cshaped"):
                skipped[name] = str(exc)
    if "cangw" in args.responders:
        if shutil.which("cangw") is None:
            skipped["cangw"] = "cangw not found (apt-get install can-utils)"
        elif (why := _load_can_gw()) is not None:
            skipped["cangw"] = why
    order = [r for r in args.responders if r not in skipped]
    # Capture at FIFO capture_priority. The children inherit it until they take their own: a
    # Python start-up as SCHED_OTHER would crawl in the guest behind the plant's FIFO loop.
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.capture_priority))
    except OSError as exc:
        info["capture_sched_error"] = exc.strerror
    info["rt_throttling"] = _rt_throttling(info["machine"] == "UML guest")
    capture = Capture(args.channel, pcfg.node_id)
    run = Run(args, workdir, pcfg.node_id, capture, table_path, echo_exe, skipped, pcfg.period_s)
    plant = Child("plant", [sys.executable, "-m", "plant_emulator", "--config", str(PLANT_YAML),
                            "--scenario", args.scenario, "--interface", "socketcan",
                            "--channel", args.channel], workdir)
    phases: list[dict[str, Any]] = []
    samples: list[list[float]] = []  # per phase
    result: dict[str, Any] = {"info": info, "skipped": skipped}
    try:
        plant.start()
        bad = wait_ready([plant], 60.0)
        if bad is not None:
            raise RuntimeError(f"the plant did not become ready:\n{plant.log_tail()}")
        result["priorities"] = {
            "responder": f"FIFO {args.responder_priority}", "plant": _sched_of(plant.proc.pid),
            "capture": _sched_of(0),
            "ksoftirqd": "FIFO 90 (the guest's init)" if info["machine"] == "UML guest"
            else "as the host runs it"}
        if not args.json:
            print(PHASE_HEADER, flush=True)
        for rnd in range(1, args.rounds + 1):
            for name in order:
                if not args.json:
                    print(f"  [{time.monotonic() - t_start:6.1f} s] round {rnd}/{args.rounds}: "
                          f"{LABELS[name]} ...", file=sys.stderr, flush=True)
                ph, lat = run_phase(run, name, rnd)
                phases.append(ph)
                samples.append(lat)
                if not args.json:
                    print(format_phase(ph), flush=True)
    finally:
        plant.terminate()
        capture.close()
        result["plant"] = {k: v for k, v in last_event(plant.log_path, "stats").items()
                           if k in ("ticks", "missed_periods", "lateness_p99_us",
                                    "lateness_max_us", "commands_applied", "timeouts",
                                    "rejected") or k.startswith("rejected_")}
        info["loadavg_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
        if args.logs:
            result["logs"] = str(workdir)
        else:
            shutil.rmtree(workdir, ignore_errors=True)
    every = pool(phases, samples)
    pooled, ratios = every["pooled"], every["ratios"]
    per_round = []
    for rnd in range(1, args.rounds + 1):
        by = {p["responder"]: p.get("latency_us", {}) for p in phases if p["round"] == rnd}
        if "controller" in by and "c" in by:
            per_round.append({k: ratio(by["controller"], by["c"], k) for k in ("p50", "p99")})
    ratios["controller/c_per_round"] = per_round
    result |= {"rounds": args.rounds, "seconds": args.seconds, "scenario": args.scenario,
               "phases": phases, "pooled": pooled, "ratios": ratios}
    if info["machine"] == "UML guest":
        result["caveat"] = GUEST_CAVEAT
    return result


# ---------------------------------------------------------------------------------- output


def _fmt(v: Any) -> str:
    return "n/a" if v is None else f"{v:g}" if isinstance(v, float) else str(v)


PHASE_HEADER = (f"  {'rnd':>3}  {'responder':<16} {'n':>6} {'p50':>8} {'p99':>8} {'p99.9':>8} "
                f"{'max':>8}  {'unans':>5} {'orph':>5} {'ticks':>11}  {'plant-rej':<10} sched"
                f"  (us; ticks: Encoder frames seen / due)")


def format_phase(ph: dict[str, Any]) -> str:
    if "error" in ph:
        return f"  {ph['round']:>3}  {LABELS[ph['responder']]:<16} ERROR: {ph['error']}"
    s = ph["latency_us"]
    rej = ",".join(f"{k}:{v}" for k, v in ph["plant_would_reject"].items()) or "0"
    line = (f"  {ph['round']:>3}  {LABELS[ph['responder']]:<16} {s['n']:>6} "
            + " ".join(f"{_fmt(s[k]):>8}" for k in ("p50", "p99", "p999", "max"))
            + f"  {ph['unanswered']:>5} {ph['orphans']:>5} "
            + f"{str(ph['encoders']) + '/' + str(ph['expected_encoders']):>11}  {rej:<10} "
            + ph.get("sched", "") + ("  LOST TICKS" if ph.get("lost_ticks") else ""))
    if ph.get("capture_kernel_drops"):
        line += f"\n        capture socket overflowed: {ph['capture_kernel_drops']} frames lost"
    d = ph.get("daemon")
    if d:
        line += (f"\n        daemon's own figures over its whole run (start-up included): "
                 f"rx->socket p50 {d['latency_p50_us']} us p99 {d['latency_p99_us']} us, CPU "
                 f"{d['cpu_percent']} %, faults {d['faults']}, safe commands "
                 f"{d['safe_commands']}")
    return line


def _format_pool(title: str, pooled: dict[str, Any], ratios: dict[str, Any]) -> list[str]:
    lines = [f"  {title:<28} {'n':>6} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}"]
    for name, s in pooled.items():
        lines.append(f"    {LABELS[name]:<26} {s['n']:>6} "
                     + " ".join(f"{_fmt(s[k]):>8}" for k in ("p50", "p99", "p999", "max")))
    for key in ("controller/c", "cshaped/c", "controller/cshaped", "python/c", "cangw/c"):
        if key in ratios:
            a, b = key.split("/")
            lines.append(f"    ratio {LABELS[a]} / {LABELS[b]}: p50 {_fmt(ratios[key]['p50'])}x,"
                         f" p99 {_fmt(ratios[key]['p99'])}x")
    return lines


def format_report(r: dict[str, Any]) -> str:
    i = r["info"]
    host = i.get("host") or {}
    lines = [
        "",
        f"floor benchmark: Encoder kernel stamp -> the ForceCommand answering it (us), "
        f"scenario {r['scenario']}, {r['rounds']} rounds x {r['seconds']:g} s",
        f"  machine {i['machine']} ({i['node']}, {i['cpus']} CPU, Linux {i['kernel']}, "
        f"Python {i['python']}); load average {i['loadavg_start']} -> {i['loadavg_end']}"
        + (f"; host {host.get('node')} ({host.get('cpus')} CPUs) load average "
           f"{host.get('loadavg')}" if host else ""),
    ]
    pr = r.get("priorities")
    if pr:
        lines.append(f"  priorities: responder {pr['responder']} > capture {pr['capture']} > "
                     f"plant {pr['plant']}; ksoftirqd {pr['ksoftirqd']}; RT throttling "
                     f"{i.get('rt_throttling')}")
    for name, why in r["skipped"].items():
        lines.append(f"  skipped {LABELS[name]}: {why}")
    ran = [ph for ph in r["phases"] if "error" not in ph]
    lines += _format_pool(f"pooled, {len(ran)} turns", r["pooled"], r["ratios"])
    lossy = [ph for ph in ran if ph.get("lost_ticks")]
    if lossy:
        lines.append(f"  LOST TICKS: {len(lossy)} of {len(ran)} turns saw fewer than "
                     f"{STEADY_TICKS:.0%} of the plant's Encoder frames (whole periods lost: host "
                     "stalls, or a responder busy longer than a period on one CPU); their tails "
                     "show it")
    ra = r["ratios"]
    if ra.get("controller/c_per_round"):
        lines.append("  controller / C per round: " + "; ".join(
            f"p50 {_fmt(x['p50'])}x p99 {_fmt(x['p99'])}x" for x in ra["controller/c_per_round"]))
    pl = r.get("plant") or {}
    lines.append(f"  plant: ticks {pl.get('ticks')}, missed periods {pl.get('missed_periods')}, "
                 f"lateness p99 {pl.get('lateness_p99_us')} us max {pl.get('lateness_max_us')} "
                 f"us, commands applied {pl.get('commands_applied')}, rejected "
                 f"{pl.get('rejected')}, command timeouts {pl.get('timeouts')} (between turns)")
    if r.get("caveat"):
        lines.append(f"  caveat: {r['caveat']}")
    if r.get("logs"):
        lines.append(f"  logs: {r['logs']}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- entry


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="turns of every responder [3]")
    p.add_argument("--seconds", type=float, default=5.0, help="capture per turn [5]")
    p.add_argument("--warmup", type=float, default=0.5,
                   help="seconds after a responder's first answer before capturing [0.5]")
    p.add_argument("--responders", default=",".join(RESPONDERS),
                   help=f"comma-separated subset, in turn order [{','.join(RESPONDERS)}]")
    p.add_argument("--scenario", default="none", help="the plant's scenario [none]")
    p.add_argument("--channel", default="vcan0", help="SocketCAN channel [vcan0]")
    p.add_argument("--where", choices=("auto", "native", "uml"), default="auto",
                   help="native SocketCAN, the UML guest, or native when usable [auto]")
    p.add_argument("--responder-priority", type=int, default=RESPONDER_PRIORITY,
                   help=f"SCHED_FIFO of each responder [{RESPONDER_PRIORITY}]")
    p.add_argument("--capture-priority", type=int, default=CAPTURE_PRIORITY,
                   help="SCHED_FIFO of the capture, below the responders and above the plant "
                        f"[{CAPTURE_PRIORITY}]")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--logs", metavar="DIR",
                   help="keep the children's logs in DIR (default: a temp dir, removed)")
    p.add_argument("--uml-timeout", type=float, default=None, help=argparse.SUPPRESS)
    # the Python echo as a process of its own (started by the bench)
    p.add_argument("--py-echo", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--table", help=argparse.SUPPRESS)
    p.add_argument("--node", type=int, default=0, help=argparse.SUPPRESS)
    return p


def _py_echo_main(args: argparse.Namespace) -> int:
    """The ``python`` responder: real-time setup as the controller's, then :func:`py_echo`."""
    import gc

    from otsm_rt.config import RealtimeConfig
    from otsm_rt.rt import setup_realtime

    table = Path(args.table).read_bytes()
    if len(table) != TABLE_LEN * CAN_MTU:
        print(f"--table {args.table}: {len(table)} bytes, expected {TABLE_LEN * CAN_MTU}",
              file=sys.stderr)
        return 2
    sock = _raw_socket(args.channel, codec.frame_id(args.node, MsgType.ENCODER))
    report = setup_realtime(RealtimeConfig(priority=args.responder_priority))
    gc.freeze()
    gc.disable()
    print(f"ready; realtime {report}", flush=True)
    py_echo(sock, table)
    return 0


def _check(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.rounds < 1:
        p.error("--rounds must be >= 1")
    for flag in ("seconds", "warmup"):
        v = getattr(args, flag)
        if not (math.isfinite(v) and v >= 0) or (flag == "seconds" and v == 0):
            p.error(f"--{flag} must be a positive number")
    names = [n.strip() for n in args.responders.split(",") if n.strip()]
    bad = [n for n in names if n not in RESPONDERS]
    if bad or not names:
        p.error(f"--responders: unknown {bad}; choose from {', '.join(RESPONDERS)}")
    args.responders = list(dict.fromkeys(names))
    for flag in ("responder_priority", "capture_priority"):
        if not 1 <= getattr(args, flag) <= 99:
            p.error(f"--{flag.replace('_', '-')} must be in 1..99")
    if args.capture_priority >= args.responder_priority:
        p.error("--capture-priority must be below --responder-priority (see --help)")
    from otsm_rt.config import ConfigError, load_scenario

    try:  # on the host, before a guest boots
        load_scenario(args.scenario)
    except ConfigError as exc:
        p.error(f"--scenario: {exc}")


def _in_guest(args: argparse.Namespace, argv: list[str], why: str) -> int:
    """Re-run this script inside one UML guest session; its output streams back."""
    from otsm_tools.testbed.uml import UmlError, run_in_guest

    print(f"bench_floor: {why}", file=sys.stderr, flush=True)
    host = {"node": platform.node(), "cpus": os.cpu_count(),
            "loadavg": " ".join(f"{x:.2f}" for x in os.getloadavg())}
    env = dict(os.environ, OTSM_FLOOR_HOST=json.dumps(host))
    per_turn = args.seconds + args.warmup + 60.0  # + a Python start in a loaded guest
    timeout = args.uml_timeout or 300.0 + args.rounds * len(args.responders) * per_turn
    inner = [sys.executable, str(Path(__file__).resolve()), *argv, "--where", "native"]
    shares = []
    if args.logs:  # a host dir, so the logs outlive the guest
        Path(args.logs).mkdir(parents=True, exist_ok=True)
        shares.append(str(Path(args.logs).resolve()))
    try:
        rc = run_in_guest(inner, cwd=os.getcwd(), env=env, timeout=timeout,
                          channels=[args.channel], shares=shares)
    except (UmlError, ValueError) as exc:
        print(f"bench_floor: the UML guest could not run: {exc}", file=sys.stderr)
        return 1
    print("bench_floor: host load average after the guest: "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()), file=sys.stderr)
    return rc


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = _parser()
    args = p.parse_args(argv)
    if args.py_echo:
        return _py_echo_main(args)
    _check(p, args)
    from otsm_tools.bench.cli import decide_bus

    try:
        mode, why = decide_bus(argparse.Namespace(
            bus={"native": "socketcan"}.get(args.where, args.where), channel=args.channel))
    except SystemExit as exc:
        print(exc, file=sys.stderr)
        return 2
    if mode == "uml":
        if os.environ.get("OTSM_UML_GUEST"):
            print(f"bench_floor: {args.channel} unusable inside the guest", file=sys.stderr)
            return 1
        return _in_guest(args, argv, why)
    result = bench(args)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_report(result))
    return 0 if result["pooled"] and not any("error" in ph for ph in result["phases"]) else 1


if __name__ == "__main__":
    sys.exit(main())

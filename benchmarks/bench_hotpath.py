#!/usr/bin/env python3
"""The controller's hot path on this host's kernel, beside a C echo on the same socket API.

Where the kernel has no CAN (errno 97 here) the lean SocketCAN path still runs unchanged over a
``SOCK_SEQPACKET`` socketpair carrying ``struct can_frame`` (python-can's registry:
``--interface socketpair --channel fd:N``, :class:`otsm_rt.lean.FrameSocketBus`): ``poll``, one
``recvmmsg`` with kernel stamps, the core, one ``send`` of the prebuilt frame. This script is a
1 kHz plant (absolute deadlines, SCHED_FIFO 80) answered in turn, A/B/A/B for ``--rounds``, by

* ``controller``: the real daemon, ``otsm-controller --auto-enable`` with the shipped
  config but for ``realtime.priority`` (81, above the plant, as in bench_floor.py);
* ``generic``: the same daemon with ``--no-lean`` (python-can's ``recv``/``send``);
* ``c``: ``benchmarks/floor_echo.c --fd N``: one ``read``, one ``write`` of a precomputed frame;
* ``cshaped``: the same with ``--shape controller``: the lean path's system calls (``poll``,
  ``recvmmsg``, two clock reads, ``write``) and no computation -- controller/cshaped is what
  the Python work costs.

Figures per responder (µs; never asserted):

* ``latency``: the answer's kernel stamp (SO_TIMESTAMPNS on the plant's end: AF_UNIX stamps a
  datagram when it is queued, i.e. at the responder's ``send``) minus the wall clock read just
  before the plant's ``send`` of the Encoder frame: wake-up + the responder's path.
* ``daemon``: the controller's own figure (kernel receive stamp -> answer handed to the
  socket) and its CPU from its final ``event=stats`` line.
* ``cpu``: the responder's CPU over the measured window, user + system, from
  ``/proc/PID/schedstat`` (ns on CPU), in % of one core.

PM QoS (``--pm-qos``): ``bench`` (default) holds ``/dev/cpu_dma_latency`` at 0 for the whole
run, so every responder sees the same idle policy (what cyclictest does); ``off`` holds nothing
and the controller runs with ``realtime.cpu_dma_latency_us=null``: an idle vCPU then halts
between frames and every answer starts from cold caches.

    python benchmarks/bench_hotpath.py [--rounds 3] [--seconds 5] [--pm-qos bench|off] [--json]

Needs root (or CAP_SYS_NICE) for the priorities and ``cc`` for the C echo. Host figures are
software figures: no CAN controller, no CAN stack -- the kernel path is AF_UNIX's.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_floor import _compile_echo, _sched_of, echo_table, ratio, summary  # noqa: E402
from can.interfaces.socketcan.socketcan import build_can_frame  # noqa: E402

from otsm_rt import codec  # noqa: E402
from otsm_rt.clock import MonotonicClock, PeriodicScheduler  # noqa: E402
from otsm_rt.codec import MsgType  # noqa: E402
from otsm_rt.rt import System  # noqa: E402

RESPONDERS = ("controller", "generic", "c", "cshaped")
LABELS = {"controller": "otsm-controller (lean)", "generic": "otsm-controller --no-lean",
          "c": "C echo", "cshaped": "C, controller's syscalls"}
ECHOES = ("c", "cshaped")
CONTROLLER_YAML = ROOT / "config" / "controller.yaml"
PLANT_PRIORITY = 80
RESPONDER_PRIORITY = 81
NODE = 0
M, U, DT = 0.1, 1.0, 1e-3
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TS = struct.Struct("@ll")
_HEAD = struct.Struct("=IB3x")
FIRST_ANSWER_TIMEOUT_S = 20.0


def _cpu_ns(pid: int) -> int | None:
    """Nanoseconds *pid* has run on a CPU (user + system), or None where unreadable."""
    try:
        return int(Path(f"/proc/{pid}/schedstat").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _argv(name: str, fd: int, exe: Path | None, table: Path, pm_qos: str) -> list[str]:
    prio = str(RESPONDER_PRIORITY)
    if name in ("controller", "generic"):
        argv = [sys.executable, "-m", "otsm_rt.cli", "--config", str(CONTROLLER_YAML),
                "--interface", "socketpair", "--channel", f"fd:{fd}", "--auto-enable",
                "--set", f"realtime.priority={prio}"]
        if pm_qos == "off":
            argv += ["--set", "realtime.cpu_dma_latency_us=null"]
        return argv + (["--no-lean"] if name == "generic" else [])
    assert exe is not None
    return [str(exe), "--table", str(table), "--fd", str(fd), "--prio", prio,
            "--shape", "controller" if name == "cshaped" else "echo"]


class Plant:
    """The 1 kHz double integrator on the plant's end of the pair."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self.ctr = codec.AliveCounter()
        self.x, self.v, self.u = -1.0, 0.0, 0.0
        self.enc_id = codec.frame_id(NODE, MsgType.ENCODER)
        self.cmd_id = codec.frame_id(NODE, MsgType.FORCE_COMMAND)
        self.buf = bytearray(72)
        self.gone = False

    def _frame(self, counter: int) -> bytes:
        return build_can_frame(codec.encode(
            codec.Encoder(position=self.x, velocity=self.v, counter=counter), NODE))

    def run(self, seconds: float, record: bool) -> dict[str, Any]:
        """*seconds* of ticks; latencies (µs) of the answers when *record*."""
        sched = PeriodicScheduler.from_period_s(DT, MonotonicClock())
        sock, buf = self.sock, self.buf
        lat: list[float] = []
        unanswered = other = 0
        n = round(seconds / DT)
        for _ in range(n):
            tick = sched.wait_next()
            a = self.u / M
            self.x, self.v = self.x + (self.v + 0.5 * a * DT) * DT, self.v + a * DT
            c = self.ctr.next()
            frame = self._frame(c)
            give_up = (tick.deadline_ns + sched.period_ns) * 1e-9 - 100e-6
            t_send = time.time()
            try:
                sock.send(frame, socket.MSG_DONTWAIT)
            except (BlockingIOError, TimeoutError):  # nobody reads yet (start-up): a lost tick
                unanswered += 1
                continue
            except OSError:  # the responder has gone (its end is closed): the turn is over
                self.gone = True
                break
            while True:
                left = give_up - time.monotonic()
                if left <= 0:
                    unanswered += 1
                    break
                sock.settimeout(left)
                try:
                    nbytes, anc, _f, _a = sock.recvmsg_into([buf], 64)
                except TimeoutError:
                    unanswered += 1
                    break
                if not nbytes:
                    self.gone = True
                    break
                if nbytes != 16 or _HEAD.unpack_from(buf)[0] != self.cmd_id:
                    other += 1
                    continue
                cmd = codec.decode(codec.message(self.cmd_id, int.from_bytes(buf[8:16],
                                                                               "little")))
                if cmd.answers != c:
                    other += 1
                    continue
                self.u = cmd.force
                if record:
                    for level, kind, data in anc:
                        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                            sec, ns = _TS.unpack_from(data)
                            lat.append((sec + ns * 1e-9 - t_send) * 1e6)
                break
        sock.settimeout(None)
        return {"latency_us": lat, "unanswered": unanswered, "other_frames": other,
                "ticks": n, "missed_periods": sched.missed_total}


def turn(name: str, rnd: int, args: argparse.Namespace, exe: Path | None, table: Path,
         work: Path) -> dict[str, Any]:
    """One responder, one round: start it on a fresh pair, warm up, measure, stop."""
    from otsm_tools.bench.cli import last_event

    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    log_path = work / f"{name}-{rnd}.log"
    info: dict[str, Any] = {"responder": name, "round": rnd}
    with open(log_path, "wb") as log:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("NOTIFY_SOCKET", None)
        proc = subprocess.Popen(_argv(name, theirs.fileno(), exe, table, args.pm_qos),
                                stdout=log, stderr=subprocess.STDOUT, env=env,
                                pass_fds=(theirs.fileno(),), start_new_session=True)
    theirs.close()
    plant = Plant(ours)
    try:
        t_end = time.monotonic() + FIRST_ANSWER_TIMEOUT_S
        while True:  # until it answers (Python start-up, READY)
            r = plant.run(0.05, False)
            if r["unanswered"] < r["ticks"]:
                break
            if proc.poll() is not None or time.monotonic() > t_end:
                info["error"] = (f"no answer; exit {proc.poll()}: "
                                 f"{log_path.read_text(errors='replace')[-800:]}")
                return info
        plant.run(args.warmup, False)
        info["sched"] = _sched_of(proc.pid)
        cpu0, t0 = _cpu_ns(proc.pid), time.monotonic()
        r = plant.run(args.seconds, True)
        cpu1, t1 = _cpu_ns(proc.pid), time.monotonic()
    finally:
        if name in ECHOES:
            ours.close()  # end of input: the echo exits 0
        else:
            # Stop the daemon while the plant still ticks: a plant that went quiet first would
            # (rightly) latch FEEDBACK_TIMEOUT before the SIGTERM and the run would end faulted.
            proc.send_signal(signal.SIGTERM)
            t_stop = time.monotonic() + 10.0
            while proc.poll() is None and not plant.gone and time.monotonic() < t_stop:
                plant.run(0.01, False)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if name not in ECHOES:
            ours.close()
    info["rc"] = proc.returncode
    info |= {k: r[k] for k in ("unanswered", "other_frames", "ticks", "missed_periods")}
    info["latency_us"] = summary(r["latency_us"])
    info["samples"] = r["latency_us"]
    if cpu0 is not None and cpu1 is not None:
        info["cpu_percent"] = round(100 * (cpu1 - cpu0) / 1e9 / (t1 - t0), 2)
    if name not in ECHOES:
        st = last_event(log_path, "stats")
        run_ev = last_event(log_path, "running")
        rt_ev = last_event(log_path, "realtime")
        info["daemon"] = {k: st.get(k) for k in ("latency_p50_us", "latency_p99_us",
                                                 "cpu_percent", "faults", "cycles")}
        info["daemon"]["path"] = run_ev.get("path")
        info["daemon"]["cpu_dma_latency"] = rt_ev.get("cpu_dma_latency")
    return info


def _hold_pm_qos() -> tuple[int | None, str]:
    try:
        fd = System().hold_cpu_dma_latency(0)
    except OSError as exc:
        return None, f"not held ({exc.strerror})"
    return fd, "held at 0 us by the bench"


def bench(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="otsm-hotpath-"))
    table = work / "echo.table"
    table.write_bytes(echo_table(NODE))
    skipped: dict[str, str] = {}
    exe: Path | None = None
    names = [n for n in args.responders.split(",") if n]
    for n in names:
        if n not in RESPONDERS:
            raise SystemExit(f"bench_hotpath: unknown responder {n!r} (have {', '.join(RESPONDERS)})")
    if set(names) & set(ECHOES):
        try:
            exe = _compile_echo(work)
        except RuntimeError as exc:
            for n in ECHOES:
                if n in names:
                    skipped[n] = str(exc)
                    names.remove(n)
    qos_fd, qos = (None, "off (nobody holds it)")
    if args.pm_qos == "bench":
        qos_fd, qos = _hold_pm_qos()
    old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PLANT_PRIORITY))
        plant_sched = f"FIFO {PLANT_PRIORITY}"
    except OSError as exc:
        plant_sched = f"OTHER ({exc.strerror})"
    turns: list[dict[str, Any]] = []
    try:
        for rnd in range(1, args.rounds + 1):
            for n in names:
                print(f"  round {rnd}/{args.rounds}: {LABELS[n]} ...", file=sys.stderr, flush=True)
                turns.append(turn(n, rnd, args, exe, table, work))
    finally:
        if qos_fd is not None:
            os.close(qos_fd)
        os.sched_setscheduler(0, old_policy, old_param)
    pooled: dict[str, Any] = {}
    for n in names:
        mine = [t for t in turns if t["responder"] == n and "error" not in t]
        samples = [x for t in mine for x in t["samples"]]
        cpus = [t["cpu_percent"] for t in mine if "cpu_percent" in t]
        pooled[n] = {"latency_us": summary(samples),
                     "cpu_percent": [min(cpus), max(cpus)] if cpus else None,
                     "unanswered": sum(t["unanswered"] for t in mine)}
    ratios: dict[str, Any] = {}
    for n in names:
        for base in ECHOES:
            if n != base and n != "c" and base in pooled:
                a, b = pooled[n]["latency_us"], pooled[base]["latency_us"]
                ratios[f"{n}/{base}"] = {k: ratio(a, b, k) for k in ("p50", "p99")}
    for t in turns:
        t.pop("samples", None)
    return {"machine": {"machine": "host (no CAN: AF_UNIX socketpair)", "node": platform.node(),
                        "kernel": platform.release(), "cpus": os.cpu_count(),
                        "python": platform.python_version()},
            "pm_qos": qos, "plant": plant_sched, "responder_priority": RESPONDER_PRIORITY,
            "rounds": args.rounds, "seconds": args.seconds, "turns": turns, "pooled": pooled,
            "ratios": ratios, "skipped": skipped}


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v)


def format_report(r: dict[str, Any]) -> str:
    m = r["machine"]
    out = [f"hot path over a socketpair, 1 kHz, {r['rounds']} rounds x {r['seconds']} s "
           f"({m['machine']}, {m['cpus']} CPUs, Linux {m['kernel']}, Python {m['python']})",
           f"  plant {r['plant']}, responders FIFO {r['responder_priority']}; "
           f"PM QoS /dev/cpu_dma_latency: {r['pm_qos']}",
           "  rnd  responder                      n     p50     p99   p99.9     max  unans  "
           "cpu%   daemon rx->socket p50/p99, dma"]
    for t in r["turns"]:
        if "error" in t:
            out.append(f"  {t['round']:>3}  {LABELS[t['responder']]:<28} ERROR {t['error']}")
            continue
        lat = t["latency_us"]
        d = t.get("daemon") or {}
        dtxt = (f"{d.get('latency_p50_us')}/{d.get('latency_p99_us')} {d.get('cpu_dma_latency')}"
                if d else "")
        out.append(f"  {t['round']:>3}  {LABELS[t['responder']]:<28} {lat['n']:>5} "
                   f"{_f(lat['p50']):>7} {_f(lat['p99']):>7} {_f(lat['p999']):>7} "
                   f"{_f(lat['max']):>7} {t['unanswered']:>6} {_f(t.get('cpu_percent')):>5}   "
                   f"{dtxt}")
    out.append("  pooled:")
    for n, p in r["pooled"].items():
        lat = p["latency_us"]
        cpu = p["cpu_percent"]
        out.append(f"    {LABELS[n]:<28} p50 {_f(lat['p50'])}  p99 {_f(lat['p99'])}  "
                   f"p99.9 {_f(lat['p999'])}  max {_f(lat['max'])}  CPU "
                   f"{'-' if cpu is None else f'{cpu[0]}-{cpu[1]} %'}")
    for key, q in r["ratios"].items():
        a, b = key.split("/")
        out.append(f"    ratio {LABELS[a]} / {LABELS[b]}: p50 {q['p50']}x, p99 {q['p99']}x")
    for n, why in r["skipped"].items():
        out.append(f"  skipped {n}: {why}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3, help="turns of every responder [3]")
    p.add_argument("--seconds", type=float, default=5.0, help="measured per turn [5]")
    p.add_argument("--warmup", type=float, default=0.5, help="unmeasured lead-in per turn [0.5]")
    p.add_argument("--responders", default=",".join(RESPONDERS),
                   help=f"comma list of {', '.join(RESPONDERS)} [all]")
    p.add_argument("--pm-qos", choices=("bench", "off"), default="bench",
                   help="hold /dev/cpu_dma_latency at 0 for the run (bench) or not (off)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.seconds <= 0:
        p.error("--rounds must be >= 1 and --seconds > 0")
    r = bench(args)
    print(json.dumps(r) if args.json else format_report(r))
    return 1 if any("error" in t for t in r["turns"]) else 0


if __name__ == "__main__":
    sys.exit(main())

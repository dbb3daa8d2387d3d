"""Controller reaction latency and CPU per cycle at 1 kHz, in-process on python-can's virtual bus.

Two figures, both printed (never asserted):

1. ``core``: the software path alone, in one thread, paced at 1 kHz -- Encoder frame decoded and
   validated, law on the shifted state, ForceCommand encoded, handed to ``bus.send`` (virtual).
   Timed with ``perf_counter_ns`` around ``core.on_message`` + ``send``.
2. ``loop``: the real :func:`otsm_rt.controller.run` loop in its own thread, fed by a 1 kHz plant
   thread (absolute-deadline scheduler) over the virtual bus; reaction latency as the daemon
   measures it (frame receive timestamp -> command handed to the socket), which adds the
   queue hand-off and the thread wake-up (GIL switch) to (1). CPU per cycle is the controller
   thread's CPU clock over the run divided by the cycles answered.

3. ``--channel vcan0``: instead of (1) and (2), ``otsm-controller`` as a separate process on
   SocketCAN and a 1 kHz plant in this process: the daemon's own figures (its final
   ``event=stats`` line: kernel receive timestamp -> command handed to the socket, process CPU)
   plus the plant's round trip. Where the kernel has no CAN, run it in the UML guest:
   ``python3 tools/uml_run.py -- .venv/bin/python benchmarks/bench_controller.py --channel vcan0``.

(1) and (2) are *software* figures: no kernel CAN stack is involved.

    python benchmarks/bench_controller.py [--duration 10] [--json] [--rt] [--channel vcan0]
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import sys
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from otsm_rt import codec  # noqa: E402
from otsm_rt.bus import open_bus  # noqa: E402
from otsm_rt.clock import MonotonicClock, PeriodicScheduler  # noqa: E402
from otsm_rt.codec import MsgType  # noqa: E402
from otsm_rt.config import ControllerConfig  # noqa: E402
from otsm_rt.controller import ControllerCore, run  # noqa: E402
from otsm_rt.log import parse_fields  # noqa: E402
from otsm_rt.stats import Ring  # noqa: E402

M, U, DT = 0.1, 1.0, 1e-3


def _plant_step(x: float, v: float, u: float) -> tuple[float, float]:
    a = u / M
    return x + (v + 0.5 * a * DT) * DT, v + a * DT


def _summary(ring: Ring) -> dict[str, float | None]:
    s = ring.summary()
    return {k: (None if s[k] is None else round(float(s[k]), 2))
            for k in ("p50", "p99", "p999", "max")} | {"count": s["count"]}


def bench_core(duration: float) -> dict:
    """Decode -> law -> encode -> send, one thread, one frame per 1 ms tick."""
    ch = f"bench-core-{uuid.uuid4().hex[:6]}"
    cfg = ControllerConfig(mass=M, force_bound=U, period_s=DT)
    core = ControllerCore(cfg, auto_enable=True, now=time.monotonic())
    bus = open_bus(None, interface="virtual", channel=ch, node_id=0)
    sink = can.Bus(interface="virtual", channel=ch)  # one listener: send copies to it
    ctr = codec.AliveCounter()
    ring = Ring(int(duration / DT) + 16)
    ring_core = Ring(int(duration / DT) + 16)
    sched = PeriodicScheduler.from_period_s(DT, MonotonicClock())
    x, v = -1.0, 0.0
    perf = time.perf_counter_ns
    send = bus.send
    on_message = core.on_message
    n = int(duration / DT)
    cpu0 = time.thread_time()
    t0 = time.monotonic()
    for _ in range(n):
        sched.wait_next()
        msg = codec.encode(codec.Encoder(position=x, velocity=v, counter=ctr.next()), 0)
        now = time.monotonic()
        a = perf()
        out = on_message(msg, now)
        a2 = perf()
        for m in out:
            send(m)
        b = perf()
        ring.push((b - a) / 1e3)
        ring_core.push((a2 - a) / 1e3)
        u = codec.decode(out[0]).force
        x, v = _plant_step(x, v, u)
        while sink.recv(0.0) is not None:  # drain outside the timed region
            pass
        if now >= core.next_deadline():
            for m in core.on_timer(now):
                send(m)
    wall = time.monotonic() - t0
    cpu = time.thread_time() - cpu0
    bus.shutdown()
    sink.shutdown()
    return {"latency_us": _summary(ring), "on_message_us": _summary(ring_core), "frames": n, "missed_ticks": sched.missed_total,
            "thread_cpu_percent_incl_plant": round(100 * cpu / wall, 2), "final_x": x}


_COMMAND_FILTER = [{"can_id": codec.frame_id(0, MsgType.FORCE_COMMAND), "can_mask": 0x7FF,
                    "extended": False}]


@dataclass
class PlantRun:
    x: float
    late: int
    missed: int
    round_trip: Ring


def _scripted_plant(pbus: can.BusABC, n: int) -> PlantRun:
    """A 1 kHz double integrator on *pbus*: send Encoder, wait for the ForceCommand answering
    it until shortly before the next tick (the plant's own deadline), apply it (ZOH)."""
    ctr = codec.AliveCounter()
    sched = PeriodicScheduler.from_period_s(DT, MonotonicClock())
    x, v, u = -1.0, 0.0, 0.0
    late = 0
    round_trip = Ring(n + 16)
    perf = time.perf_counter_ns
    for _ in range(n):
        tick = sched.wait_next()
        x, v = _plant_step(x, v, u)
        c = ctr.next()
        a = perf()
        pbus.send(codec.encode(codec.Encoder(position=x, velocity=v, counter=c), 0))
        give_up = (tick.deadline_ns + sched.period_ns) * 1e-9 - 100e-6
        while True:
            m = pbus.recv(max(0.0, give_up - time.monotonic()))
            if m is None:
                late += 1
                break
            f = codec.decode(m)
            if f.answers == c:
                round_trip.push((perf() - a) / 1e3)
                u = f.force
                break
    return PlantRun(x, late, sched.missed_total, round_trip)


def bench_loop(duration: float, rt: bool) -> dict:
    """run() in its own thread, a 1 kHz plant thread on the other side of the virtual bus."""
    ch = f"bench-loop-{uuid.uuid4().hex[:6]}"
    cfg = ControllerConfig(mass=M, force_bound=U, period_s=DT)
    bus = open_bus(cfg.bus, "virtual", ch, node_id=0)
    core = ControllerCore(cfg, auto_enable=True, latency_capacity=int(duration / DT) + 1024)
    stop = threading.Event()
    box: dict = {}

    def controller() -> None:
        if rt:
            from otsm_rt.config import RealtimeConfig
            from otsm_rt.rt import setup_realtime

            box["rt"] = str(setup_realtime(RealtimeConfig(priority=80, mlockall=False)))
        box["rc"] = run(bus, core, stop=stop)

    th = threading.Thread(target=controller, name="controller", daemon=True)
    th.start()
    time.sleep(0.05)
    clockid = time.pthread_getcpuclockid(th.ident)
    pbus = can.Bus(interface="virtual", channel=ch, can_filters=_COMMAND_FILTER)
    cpu0 = time.clock_gettime(clockid)
    t0 = time.monotonic()
    plant = _scripted_plant(pbus, int(duration / DT))
    wall = time.monotonic() - t0
    cpu = time.clock_gettime(clockid) - cpu0
    stop.set()
    th.join(5)
    pbus.shutdown()
    cycles = core.cycles
    return {"latency_us": _summary(core.latency_us), "cycles": cycles,
            "cpu_percent_of_one_core": round(100 * cpu / wall, 2),
            "cpu_us_per_cycle": round(1e6 * cpu / max(cycles, 1), 2),
            "plant_missed_ticks": plant.missed, "answers_missing_by_next_tick": plant.late,
            "plant_round_trip_us": _summary(plant.round_trip),
            "final_x": plant.x, "state": core.state.name, "realtime": box.get("rt", "off")}


def bench_socketcan(channel: str, duration: float, rt: bool, lean: bool = True) -> dict:
    """otsm-controller as a subprocess on SocketCAN *channel*, the plant here, 1 kHz."""
    import signal
    import socket
    import subprocess
    import tempfile

    repo = Path(__file__).resolve().parent.parent
    name = f"otsm-bench-{uuid.uuid4().hex}"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind("\0" + name)
    ns.settimeout(30.0)
    err = tempfile.TemporaryFile(mode="w+")
    args = [sys.executable, "-m", "otsm_rt.cli", "--config",
            str(repo / "config" / "controller.yaml"), "--interface", "socketcan", "--channel",
            channel, "--auto-enable", "--set", "watchdog.feedback_timeout_periods=50"]
    if not rt:
        args.append("--no-rt")
    if not lean:
        args.append("--no-lean")  # A/B: python-can's generic recv/send path
    for o in os.environ.get("OTSM_BENCH_SET", "").split():
        args += ["--set", o]  # e.g. OTSM_BENCH_SET="realtime.mlockall=false"
    proc = subprocess.Popen(args, cwd=repo, stderr=err, stdout=subprocess.DEVNULL,
                            env=dict(os.environ, NOTIFY_SOCKET="@" + name,
                                     PYTHONPATH=str(repo)))
    try:
        while b"READY=1" not in ns.recv(4096):
            pass
        pbus = can.Bus(interface="socketcan", channel=channel, can_filters=_COMMAND_FILTER)
        plant = _scripted_plant(pbus, int(duration / DT))
        pbus.shutdown()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        rc = proc.wait(30)
        ns.close()
    err.seek(0)
    text = err.read()
    stats = next((parse_fields(ln) for ln in text.splitlines() if "event=stats" in ln), {})
    rtline = next((ln.split(": ", 1)[-1] for ln in text.splitlines() if "event=realtime" in ln),
                  "off")

    def num(k: str) -> float | None:
        try:
            return float(stats[k])
        except (KeyError, ValueError):
            return None

    return {"rc": rc, "latency_us": {"p50": num("latency_p50_us"), "p99": num("latency_p99_us"),
                                     "p999": num("latency_p999_us"),
                                     "max": num("latency_max_us"),
                                     "count": int(num("cycles") or 0)},
            "cpu_percent_of_one_core": num("cpu_percent"),
            "plant_round_trip_us": _summary(plant.round_trip),
            "answers_missing_by_next_tick": plant.late,
            "plant_missed_ticks": plant.missed, "final_x": plant.x,
            "rejected": stats.get("rejected"), "realtime": rtline}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per figure")
    ap.add_argument("--json", action="store_true", help="one JSON object")
    ap.add_argument("--rt", action="store_true",
                    help="SCHED_FIFO for the controller thread (needs privileges)")
    ap.add_argument("--channel", help="SocketCAN channel: measure the daemon process over it")
    ap.add_argument("--no-lean", action="store_true",
                    help="with --channel: the daemon's generic python-can path, not the lean one")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.duration) and args.duration > 0):
        ap.error("--duration must be > 0")
    info = {"machine": platform.node() or "host", "python": platform.python_version(),
            "python_can": can.__version__, "cpus": os.cpu_count(),
            "transport": "python-can virtual (in-process; no kernel CAN)",
            "loadavg": " ".join(f"{x:.2f}" for x in os.getloadavg())}
    logging.getLogger().setLevel(logging.WARNING)
    logging.getLogger("otsm").setLevel(logging.ERROR)  # the final feedback timeout is expected
    if args.channel:
        in_guest = bool(os.environ.get("OTSM_UML_GUEST"))
        info["transport"] = (f"SocketCAN {args.channel}, controller and plant in two processes"
                             + (" (inside the user-mode-Linux guest)" if in_guest else ""))
        info["path"] = "generic" if args.no_lean else "lean"
        sc = bench_socketcan(args.channel, args.duration, args.rt, lean=not args.no_lean)
        if args.json:
            print(json.dumps({"info": info, "socketcan": sc}))
            return 0 if sc["rc"] == 0 else 1
        ls, rt_ = sc["latency_us"], sc["plant_round_trip_us"]
        print(f"otsm-controller reaction latency, {info['transport']}, 1 kHz, "
              f"{args.duration:g} s")
        print(f"  daemon  rx kernel timestamp->socket  p50 {ls['p50']} us  p99 {ls['p99']} us  "
              f"p99.9 {ls['p999']} us  max {ls['max']} us  (cycles {ls['count']})")
        print(f"  daemon  CPU {sc['cpu_percent_of_one_core']} % of one core; exit {sc['rc']}; "
              f"rejected {sc['rejected']}")
        print(f"  plant   round trip p50 {rt_['p50']} us  p99 {rt_['p99']} us  p99.9 "
              f"{rt_['p999']} us  max {rt_['max']} us; missing by next tick "
              f"{sc['answers_missing_by_next_tick']}; missed ticks {sc['plant_missed_ticks']}; "
              f"final |x| {abs(sc['final_x']):.2e}")
        print(f"  realtime {sc['realtime']}")
        return 0 if sc["rc"] == 0 else 1
    core = bench_core(args.duration)
    loop = bench_loop(args.duration, args.rt)
    result = {"info": info, "core": core, "loop": loop}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"otsm-controller software latency, {info['transport']}, 1 kHz, {args.duration:g} s")
    print(f"  machine {info['machine']}, {info['cpus']} CPUs, Python {info['python']}, "
          f"python-can {info['python_can']}")
    lc = core["latency_us"]
    print(f"  core  decode->law->encode->send   p50 {lc['p50']} us  p99 {lc['p99']} us  "
          f"p99.9 {lc['p999']} us  max {lc['max']} us  (n={lc['count']}, "
          f"missed ticks {core['missed_ticks']})")
    lo = core["on_message_us"]
    print(f"        of which on_message (no send) p50 {lo['p50']} us  p99 {lo['p99']} us  "
          f"p99.9 {lo['p999']} us  max {lo['max']} us")
    ll = loop["latency_us"]
    print(f"  loop  rx timestamp->socket        p50 {ll['p50']} us  p99 {ll['p99']} us  "
          f"p99.9 {ll['p999']} us  max {ll['max']} us  (n={ll['count']})")
    rt_ = loop["plant_round_trip_us"]
    print(f"  plant round trip (send -> answer, 2 thread wake-ups)  p50 {rt_['p50']} us  "
          f"p99 {rt_['p99']} us  p99.9 {rt_['p999']} us  max {rt_['max']} us")
    print(f"  loop  CPU {loop['cpu_percent_of_one_core']} % of one core, "
          f"{loop['cpu_us_per_cycle']} us per cycle (controller thread CPU clock)")
    print(f"  plant missed ticks {loop['plant_missed_ticks']}, answers missing by the next tick "
          f"{loop['answers_missing_by_next_tick']}, final |x| {abs(loop['final_x']):.2e}, "
          f"state {loop['state']}, rt {loop['realtime']}")
    print(f"  load average at start {info['loadavg']} (a noisy host inflates the tails)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

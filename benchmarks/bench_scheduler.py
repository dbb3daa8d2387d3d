#!/usr/bin/env python3
"""Wake-up lateness of :class:`otsm_rt.clock.PeriodicScheduler` at 1 kHz (prints figures).

Runs the scheduler for ``--seconds`` on the real CLOCK_MONOTONIC, after
:func:`otsm_rt.rt.setup_realtime` (SCHED_FIFO, mlockall, affinity, gc freeze, timer slack --
each only if permitted; the report line says what was obtained), and prints lateness
p50/p90/p99/p99.9/max and the number of missed periods. ``--work-us`` busy-waits inside each
tick to emulate the loop body. No pass/fail: timing depends on the machine and its load.

    .venv/bin/python benchmarks/bench_scheduler.py --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from otsm_rt import log as olog  # noqa: E402
from otsm_rt.clock import MonotonicClock, PeriodicScheduler  # noqa: E402
from otsm_rt.rt import GcGuard, setup_realtime  # noqa: E402
from otsm_rt.stats import Ring  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="run time (default 10)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="tick rate (default 1000)")
    p.add_argument("--priority", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    p.add_argument("--cpu", type=int, action="append", default=None,
                   help="pin to this CPU (repeatable; default: no pinning)")
    p.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO/mlockall/affinity")
    p.add_argument("--gc", choices=("freeze", "disable", "off"), default="freeze")
    p.add_argument("--work-us", type=float, default=0.0,
                   help="busy-wait this long in every tick (emulated loop body)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not (args.seconds > 0 and args.rate_hz > 0):
        print("error: --seconds and --rate-hz must be > 0", file=sys.stderr)
        return 2
    olog.configure("warning" if args.json else "info")
    log = olog.get_logger("bench.scheduler")
    cfg = SimpleNamespace(enabled=not args.no_rt, priority=args.priority,
                          cpus=tuple(args.cpu) if args.cpu else None, mlockall=True,
                          gc=args.gc, timer_slack_ns=1)
    report = setup_realtime(cfg, log)

    period_ns = round(1e9 / args.rate_hz)
    n_ticks = max(1, round(args.seconds * args.rate_hz))
    ring = Ring(n_ticks)
    work_ns = round(args.work_us * 1e3)
    clock = MonotonicClock()
    now = clock.now_ns
    sched = PeriodicScheduler(period_ns, clock)
    push = ring.push
    wait_next = sched.wait_next
    end_index = n_ticks  # run until the grid reaches n_ticks periods (missed ones included)
    cpu0 = time.process_time()
    t0 = now()
    with GcGuard(args.gc):
        while sched.next_index < end_index:
            tick = wait_next()
            push(tick.lateness_ns * 1e-3)  # microseconds
            if work_ns:
                until = tick.woke_ns + work_ns
                while now() < until:
                    pass
    wall_s = (now() - t0) * 1e-9
    cpu_s = time.process_time() - cpu0

    s = ring.summary()
    result = {
        "machine": platform.node(),
        "kernel": platform.release(),
        "cpus": os.cpu_count(),
        "rate_hz": args.rate_hz,
        "seconds": round(wall_s, 3),
        "ticks": sched.ticks,
        "missed_periods": sched.missed_total,
        "work_us": args.work_us,
        "realtime": str(report),
        "rt_warnings": report.warnings,
        "clock_nanosleep": clock.uses_clock_nanosleep,
        "lateness_us": {k: (round(v, 2) if isinstance(v, float) else v)
                        for k, v in s.items()},
        "cpu_percent": round(100 * cpu_s / wall_s, 1) if wall_s > 0 else None,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    lat = result["lateness_us"]
    print(f"machine     {result['machine']} ({result['kernel']}, {result['cpus']} CPUs)")
    print(f"realtime    {result['realtime']}")
    for w in report.warnings:
        print(f"  warning   {w}")
    print(f"run         {result['ticks']} ticks at {args.rate_hz:g} Hz in {wall_s:.3f} s, "
          f"work {args.work_us:g} us/tick, cpu {result['cpu_percent']}%")
    print(f"lateness us p50 {lat['p50']}  p90 {lat['p90']}  p99 {lat['p99']}  "
          f"p99.9 {lat['p999']}  max {lat['max']}")
    print(f"missed      {sched.missed_total} periods "
          f"({100 * sched.missed_total / max(1, sched.ticks + sched.missed_total):.3f}% of the grid)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

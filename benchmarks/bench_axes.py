#!/usr/bin/env python3
"""Benchmark of several axes on one bus: ``otsm-bench --axes N`` for N = 1, 2, 4, 8.

Per axis: reaction latency p50/p99 (from the trace), the plant's missed periods and whether it
settled; per run: the bus load against a real classic-CAN wire at ``--bitrate`` (stuffed bits
from the real frames), the largest N that wire would carry, and the CPU the bench's processes
used -- what limits the bench on this machine, apart from the wire. Every figure is labelled by
the machine the bench ran on (``UML guest`` figures are for correctness, not timing).

Needs SocketCAN (vcan0); where the kernel has none, run it in the UML guest:
``python3 tools/uml_run.py -- .venv/bin/python benchmarks/bench_axes.py``.
Prints figures; never asserts timing. ``--json`` for machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]


def run_axes(n: int, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One ``otsm-bench --axes n --json`` run; its report (or the failure, said)."""
    argv = [sys.executable, "-m", "otsm_tools.bench", "--bus", args.bus, "--axes", str(n),
            "--scenario", args.scenario, "--duration", str(args.duration), "--json",
            "--no-plot", "--tol", str(args.tol), "--bitrate", str(args.bitrate),
            "--ready-timeout", str(args.ready_timeout), "--out", str(out / f"axes{n}"), *(f"--set={s}" for s in args.set)]
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=args.timeout)
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    try:
        report = json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        return {"axes_count": n, "failed": f"exit {proc.returncode}: {proc.stderr[-2000:]}"}
    report["exit"] = proc.returncode
    return report


def axes_of(r: dict[str, Any]) -> list[dict[str, Any]]:
    return r.get("axes") or []


def _f(v: Any, fmt: str = ".0f") -> str:
    return format(v, fmt) if isinstance(v, int | float) else "n/a"


def print_run(r: dict[str, Any]) -> None:
    n = r.get("axes_count", len(axes_of(r)))
    if "failed" in r:
        print(f"\n{n} axes: FAILED to run: {r['failed']}")
        return
    b, c = r.get("bus_load") or {}, r.get("bench_load") or {}
    print(f"\n{n} axes  (machine: {r.get('machine')}, {c.get('cpus')} CPU(s))  "
          f"result: {'ok' if r.get('ok') else 'FAILED'}")
    print("  node  latency p50 us  p99 us  missed  settled  faults")
    for a in axes_of(r):
        lat = a.get("reaction_latency_us") or {}
        print(f"  {a['node_id']:>4}  {_f(lat.get('p50')):>14}  {_f(lat.get('p99')):>6}  "
              f"{str(a.get('missed_periods')):>6}  {'yes' if a.get('settled') else 'NO':>7}  "
              f"{a.get('controller_faults')}")
    if b:
        print(f"  bus load {b['percent']:.1f} % of {b['bitrate'] / 1e6:g} Mbit/s (peak "
              f"{_f(b.get('peak_percent'), '.1f')} %), {b['frames_per_s']:.0f} frames/s, "
              f"{b['per_axis_percent']:.2f} % per axis -> wire limit {b['max_axes']} axes "
              f"({b['max_axes_below_warning']} below {b['warn_percent']:g} %)"
              + (f"  WARNING: {b['warning']}" if b.get("warning") else ""))
    if c and c.get("cpu_percent_total") is not None:
        print(f"  bench CPU {c['cpu_percent_total']:.0f} % over {c['processes']} processes "
              f"({c['cpu_share_percent']:.0f} % of the machine), "
              f"{c['missed_periods_total']} missed periods")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--axes", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--scenario", default="none")
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--bus", default="socketcan")
    p.add_argument("--tol", type=float, default=0.05)
    p.add_argument("--bitrate", type=float, default=1e6)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to otsm-bench, e.g. controller.period_us=5000")
    p.add_argument("--timeout", type=float, default=900.0, help="per run, seconds")
    p.add_argument("--ready-timeout", type=float, default=120.0,
                   help="otsm-bench --ready-timeout (8 axes start slowly on one CPU)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    info = {"host": platform.node(), "kernel": platform.release(), "cpus": os.cpu_count(),
            "python": platform.python_version(), "sets": args.set}
    with tempfile.TemporaryDirectory(prefix="bench-axes-") as tmp:
        runs = [run_axes(n, args, Path(tmp)) for n in args.axes]
    if args.json:
        print(json.dumps({"info": info, "runs": runs}))
        return 0
    print(f"bench_axes: scenario {args.scenario}, {args.duration:g} s per run, "
          f"host {info['host']} (kernel {info['kernel']}, {info['cpus']} CPUs), "
          f"--set {' '.join(args.set) or 'none'}")
    for r in runs:
        print_run(r)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Benchmark: the plant emulator's wake-up lateness beside cyclictest, then its highest rate.

1. ``otsm-plant`` alone on a bus (python-can ``virtual`` by default, or ``--interface/--channel``)
   for ``--duration`` seconds at 1 kHz, and *in the same run* ``cyclictest -m -p80 -i1000 -D<D>``
   (Debian ``rt-tests``). Both lateness distributions (p50/p99/p99.9/max), the emulator's missed
   periods and the p99.9 ratio emulator/cyclictest are printed. Goal from the issue: ratio <= 1.5
   and 0 missed periods on an idle machine.
2. The emulator alone at 1, 2, 4 and 8 kHz for ``--rate-duration`` seconds each: the highest
   rate with 0 missed periods.

The emulator is started exactly as a user would (``python -m plant_emulator --config ...``,
real-time setup on), and its figures are the ones of its final stats line. cyclictest holds
``/dev/cpu_dma_latency`` at 0 while it runs (CPU idle states off), which changes wake-up latency
for every process; so that phase 2 is measured under the same condition, this script holds it
at 0 too for the whole run (``--no-pm-qos`` to leave it alone) and says whether it could.

No thresholds: this prints figures (``--json`` for one JSON object). Timing tests do not belong
in the test suite on a noisy shared machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
QUANTILES = (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))


def percentile_from_histogram(hist: dict[int, int], q: float) -> float:
    """Percentile *q* of integer samples given as {value: count}; linear interpolation between
    ranks (rank = q/100*(n-1)), the definition otsm_rt.stats.Ring uses."""
    n = sum(hist.values())
    if n == 0:
        return math.nan
    values = sorted(hist)

    def value_at(i: int) -> int:  # the i-th smallest sample, 0-based
        cum = 0
        for v in values:
            cum += hist[v]
            if cum > i:
                return v
        return values[-1]

    rank = q / 100.0 * (n - 1)
    lo = math.floor(rank)
    a, b = value_at(lo), value_at(min(lo + 1, n - 1))
    return a + (b - a) * (rank - lo)


def machine_info() -> dict[str, object]:
    model = "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"host": platform.node(), "kernel": platform.release(), "cpus": os.cpu_count(),
            "cpu_model": model, "python": platform.python_version()}


class PmQos:
    """Hold /dev/cpu_dma_latency at 0 us while open (what cyclictest does)."""

    def __init__(self) -> None:
        self.fd: int | None = None
        self.why = ""

    def __enter__(self) -> PmQos:
        try:
            self.fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
            os.write(self.fd, struct.pack("i", 0))
        except OSError as exc:
            self.fd = None
            self.why = str(exc)
        return self

    def __exit__(self, *exc: object) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None

    @property
    def held(self) -> bool:
        return self.fd is not None


def emulator_cmd(args: argparse.Namespace, period_us: float, duration_s: float) -> list[str]:
    cmd = [sys.executable, "-m", "plant_emulator", "--config", str(args.config),
           "--scenario", args.scenario, "--period-us", f"{period_us:g}",
           "--duration", f"{duration_s:g}", "--log-level", "info",
           "--interface", args.interface, "--channel", args.channel]
    if args.no_rt:
        cmd.append("--no-rt")
    return cmd


def parse_stats(stdout: str) -> dict[str, str]:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("event=stats ")]
    if not lines:
        raise RuntimeError(f"no stats line from the emulator:\n{stdout}")
    return dict(kv.split("=", 1) for kv in lines[-1].split()[1:])


def parse_realtime(stderr: str) -> str:
    m = re.search(r"event=realtime (.*)", stderr)
    if not m:
        return "unknown"
    fields = dict(kv.split("=", 1) for kv in m.group(1).split() if "=" in kv)
    if fields.get("skipped") or fields.get("disabled"):
        return "no RT setup"
    return f"{fields.get('sched', '?')} prio {fields.get('priority', '?')}, " \
           f"mlockall={fields.get('mlockall', '?')}"


def emulator_figures(st: dict[str, str]) -> dict[str, object]:
    def f(k: str) -> float | None:
        v = st.get(k)
        return None if v in (None, "null", "nan") else float(v)

    return {"p50": f("lateness_p50_us"), "p99": f("lateness_p99_us"),
            "p999": f("lateness_p999_us"), "max": f("lateness_max_us"),
            "ticks": int(st["ticks"]), "missed_periods": int(st["missed_periods"]),
            "late_ticks": int(st.get("late_ticks", 0)),
            "cpu_percent": f("cpu_percent"), "tx_errors": int(st.get("tx_errors", 0))}


def run_emulator(args: argparse.Namespace, period_us: float, duration_s: float,
                 on_ready=None) -> tuple[dict[str, object], str]:
    """Run otsm-plant to completion; *on_ready()* is called when it signals READY=1 (sd_notify
    over a private socket), i.e. when its loop starts, so a companion measurement overlaps the
    loop and not Python's start-up."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.1)
        env = dict(os.environ, NOTIFY_SOCKET=path)
        proc = subprocess.Popen(emulator_cmd(args, period_us, duration_s), cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 60
            while on_ready is not None and time.monotonic() < deadline and proc.poll() is None:
                try:
                    if b"READY=1" in sock.recv(4096):
                        on_ready()
                        break
                except TimeoutError:
                    continue
            out, err = proc.communicate(timeout=duration_s + 60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            sock.close()
    if proc.returncode != 0:
        raise RuntimeError(f"otsm-plant exited {proc.returncode}:\n{err}")
    return emulator_figures(parse_stats(out)), parse_realtime(err)


def cyclictest_figures(path: Path) -> dict[str, object]:
    d = json.loads(path.read_text())
    t = d["thread"]["0"]
    hist = {int(k): int(v) for k, v in t.get("histogram", {}).items()}
    cycles = int(t["cycles"])
    over = cycles - sum(hist.values())  # beyond the histogram range: at least its top
    if over > 0:
        hist[int(t["max"])] = hist.get(int(t["max"]), 0) + over
    out: dict[str, object] = {k: percentile_from_histogram(hist, q) for k, q in QUANTILES}
    out.update(max=float(t["max"]), avg=float(t["avg"]), cycles=cycles,
               over_one_period=sum(c for v, c in hist.items() if v >= 1000))
    return out


def phase1(args: argparse.Namespace) -> dict[str, object]:
    """Emulator at 1 kHz and cyclictest, started together, each for D seconds."""
    d = args.duration
    result: dict[str, object] = {"duration_s": d}
    ct = shutil.which("cyclictest")
    with tempfile.TemporaryDirectory() as tmp:
        ct_json = Path(tmp) / "cyclictest.json"
        ct_procs: list[subprocess.Popen] = []

        def start_cyclictest() -> None:
            ct_procs.append(subprocess.Popen(
                [ct, "-m", "-p80", "-i1000", f"-D{d:g}", "-q", "-h", "100000",
                 f"--json={ct_json}"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                text=True))

        use_ct = bool(ct) and not args.no_cyclictest
        emu, rt = run_emulator(args, 1000.0, d, on_ready=start_cyclictest if use_ct else None)
        ct_proc = ct_procs[0] if ct_procs else None
        result["emulator"] = emu
        result["emulator_rt"] = rt
        if ct_proc is not None:
            _, err = ct_proc.communicate(timeout=d + 30)
            if ct_proc.returncode == 0 and ct_json.exists():
                result["cyclictest"] = cyclictest_figures(ct_json)
            else:
                result["cyclictest_error"] = (err or "").strip() or f"rc {ct_proc.returncode}"
        elif not ct:
            result["cyclictest_error"] = "cyclictest not found (Debian package rt-tests)"
        elif use_ct:
            result["cyclictest_error"] = "the emulator never signalled READY"
    c = result.get("cyclictest")
    if isinstance(c, dict) and c.get("p999") and emu.get("p999") is not None:
        result["p999_ratio"] = emu["p999"] / c["p999"]
    return result


def phase2(args: argparse.Namespace) -> dict[str, object]:
    """Each rate alone; the highest *sustained* rate is the top of the run of 0-missed rates
    from the lowest up (a lucky 8 kHz after a failed 4 kHz does not count)."""
    rows = []
    best = None
    sustained = True
    for rate in sorted(args.rates):
        emu, rt = run_emulator(args, 1e6 / rate, args.rate_duration)
        emu["rate_hz"] = rate
        emu["rt"] = rt
        rows.append(emu)
        if sustained and emu["missed_periods"] == 0:
            best = rate
        else:
            sustained = False
    return {"duration_s": args.rate_duration, "rates": rows, "highest_rate_hz_0_missed": best}


def fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.1f}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="phase 1 seconds (default 60)")
    p.add_argument("--rate-duration", type=float, default=10.0,
                   help="seconds per rate in phase 2 (default 10)")
    p.add_argument("--rates", type=lambda s: [int(x) for x in s.split(",")],
                   default=[1000, 2000, 4000, 8000], help="Hz, comma separated")
    p.add_argument("--config", type=Path, default=ROOT / "config" / "plant.yaml")
    p.add_argument("--scenario", default="friction")
    p.add_argument("--interface", default="virtual")
    p.add_argument("--channel", default="bench-emulator")
    p.add_argument("--no-rt", action="store_true", help="run the emulator without RT setup")
    p.add_argument("--no-cyclictest", action="store_true")
    p.add_argument("--no-pm-qos", action="store_true",
                   help="do not hold /dev/cpu_dma_latency at 0 during the run")
    p.add_argument("--skip-rates", action="store_true", help="phase 1 only")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)

    report: dict[str, object] = {"machine": machine_info(),
                                 "bus": f"{args.interface}:{args.channel}"}
    t0 = time.monotonic()
    with PmQos() if not args.no_pm_qos else _Null() as qos:
        report["pm_qos_cpu_dma_latency_0"] = qos.held if not args.no_pm_qos else "not asked"
        report["phase1"] = phase1(args)
        if not args.skip_rates:
            report["phase2"] = phase2(args)
    report["wall_s"] = round(time.monotonic() - t0, 1)

    if args.json:
        print(json.dumps(report, indent=None, default=str))
        return 0
    m = report["machine"]
    print(f"machine: {m['host']} ({m['cpus']} CPUs, {m['cpu_model']}), kernel {m['kernel']}, "
          f"Python {m['python']}; bus {report['bus']}; "
          f"/dev/cpu_dma_latency=0 held: {report['pm_qos_cpu_dma_latency_0']}")
    p1 = report["phase1"]
    print(f"\nphase 1: {p1['duration_s']:g} s at 1 kHz, emulator and cyclictest in the same run")
    print(f"  emulator real-time: {p1['emulator_rt']}")
    print(f"  {'lateness (us)':<22}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>9}  missed periods")
    e = p1["emulator"]
    print(f"  {'otsm-plant':<22}{fmt(e['p50']):>9}{fmt(e['p99']):>9}{fmt(e['p999']):>9}"
          f"{fmt(e['max']):>9}  {e['missed_periods']} of {e['ticks'] + e['missed_periods']}"
          f" in {e['late_ticks']} wake-ups >= 1 period late (cpu {fmt(e['cpu_percent'])} %)")
    c = p1.get("cyclictest")
    if isinstance(c, dict):
        print(f"  {'cyclictest -p80':<22}{fmt(c['p50']):>9}{fmt(c['p99']):>9}"
              f"{fmt(c['p999']):>9}{fmt(c['max']):>9}  ({c['over_one_period']} of "
              f"{c['cycles']} wake-ups >= 1 period late)")
        ratio = p1.get("p999_ratio")
        print(f"  p99.9 ratio emulator/cyclictest: {ratio:.2f} (goal <= 1.5)" if ratio else
              "  p99.9 ratio: -")
    else:
        print(f"  cyclictest: {p1.get('cyclictest_error')}")
    if "phase2" in report:
        p2 = report["phase2"]
        print(f"\nphase 2: emulator alone, {p2['duration_s']:g} s per rate")
        print(f"  {'rate':>6}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>9}{'missed':>8}"
              f"{'late':>6}{'cpu %':>8}")
        for r in p2["rates"]:
            print(f"  {r['rate_hz']:>6}{fmt(r['p50']):>9}{fmt(r['p99']):>9}{fmt(r['p999']):>9}"
                  f"{fmt(r['max']):>9}{r['missed_periods']:>8}{r['late_ticks']:>6}"
                  f"{fmt(r['cpu_percent']):>8}")
        print("  (missed: grid points skipped; late: wake-ups >= 1 period late)")
        best = p2["highest_rate_hz_0_missed"]
        print(f"  highest rate sustained with 0 missed periods: "
              f"{f'{best} Hz' if best else 'none of these'}")
    return 0


class _Null:
    held = False

    def __enter__(self) -> _Null:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


if __name__ == "__main__":
    sys.exit(main())

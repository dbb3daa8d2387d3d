#!/usr/bin/env python3
"""Benchmark of the MCAP recorder: sustained frames/s with 0 drops, CPU per 1,000 frames.

Modes (default: all that can run here):

* ``writepath``  the write path alone (decode, derived fields, JSON, MCAP chunks, zstd) fed as
                 fast as one thread can: the ceiling, in frames/s, and CPU per 1,000 frames.
* ``selftest``   ``otsm-trace record --self-test-rate R`` as a separate process: synthetic
                 frames enter through the receive thread and the bounded queue, exactly like
                 bus frames; drops and CPU (whole process, writer thread, receive thread) come
                 from the recorder's own accounting.
* ``virtual``    recorder and a paced sender in one process on python-can's ``virtual`` bus
                 (the sender shares the GIL, so this is pessimistic).
* ``vcan``       a recorder process on SocketCAN vcan0 and a separate paced sender process
                 (only where the kernel has vcan; run it in the UML guest with
                 ``python tools/uml_run.py -- .venv/bin/python benchmarks/bench_recorder.py --mode vcan``).

Prints figures; never asserts timing. ``--json`` for machines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from otsm_rt import codec
from otsm_rt.codec import AliveCounter

NS = 1_000_000_000


def _frames(n: int, node: int = 0) -> list[can.Message]:
    """A realistic mix: Encoder + ForceCommand per period, status frames every 50 periods."""
    enc, cmd, st = AliveCounter(), AliveCounter(), AliveCounter()
    out: list[can.Message] = []
    k = 0
    while len(out) < n:
        c = enc.next()
        out.append(codec.encode(codec.Encoder(-1.0 + 1e-6 * k, 0.5 - 1e-5 * k, 0, c), node))
        out.append(codec.encode(codec.ForceCommand(1.0 if k % 7 else -1.0, c, False, False,
                                                   cmd.next()), node))
        if k % 50 == 0:
            out.append(codec.encode(codec.EmulatorStatus(codec.EmuState.RUNNING, 0, 0, 40,
                                                         st.next()), node))
        k += 1
    return out[:n]


def bench_writepath(n: int, tmp: Path) -> dict:
    from otsm_tools.trace.mcap_io import TraceWriter
    from otsm_tools.trace.record import FrameRecorder

    msgs = _frames(n)
    w = TraceWriter(tmp / "writepath.mcap")
    rec = FrameRecorder(w)
    t_ns = time.time_ns()
    c0, w0 = time.process_time(), time.perf_counter()
    for i, m in enumerate(msgs):
        rec.record(m, t_ns + i * 100_000)
    w.close()
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    size = (tmp / "writepath.mcap").stat().st_size
    return {"mode": "writepath", "frames": n, "wall_s": wall, "frames_per_s": n / wall,
            "cpu_ms_per_1000": cpu / n * 1e6, "drops": 0, "bytes_per_frame": size / n}


def bench_selftest(rate: float, duration: float, tmp: Path) -> dict:
    out = tmp / "selftest.mcap"
    r = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "record", "--out", str(out),
                        "--self-test-rate", str(rate), "--duration", str(duration), "--json"],
                       capture_output=True, text=True, timeout=duration + 60)
    if r.returncode != 0:
        raise RuntimeError(f"recorder failed: {r.stderr}")
    res = json.loads(r.stdout)
    return _figures("selftest", rate, res)


def _figures(mode: str, rate: float, res: dict) -> dict:
    n = max(res["frames"], 1)
    return {"mode": mode, "target_rate": rate, "frames": res["frames"],
            "achieved_rate": res["frames"] / res["duration_s"], "drops": res["drops"],
            "dropped_queue": res["dropped_queue"], "dropped_kernel": res["dropped_kernel"],
            "kernel_drops_counted": res["kernel_drops_counted"], "max_queue": res["max_queue"],
            "cpu_ms_per_1000": res["cpu_s"] / n * 1e6,
            "writer_cpu_ms_per_1000": res["writer_cpu_s"] / n * 1e6,
            "rx_cpu_ms_per_1000": res["rx_cpu_s"] / n * 1e6,
            "cpu_percent_of_one_core": res["cpu_s"] / res["duration_s"] * 100}


def _paced_send(bus: can.BusABC, msgs: list[can.Message], rate: float,
                stop: threading.Event | None = None) -> float:
    """Send at ``rate`` frames/s on absolute 1 ms slots; returns the achieved send rate."""
    from otsm_rt.clock import MonotonicClock

    clk = MonotonicClock()
    per_ms = rate / 1000.0
    t0 = clk.now_ns()
    i = 0
    slot = 0
    acc = 0.0
    while i < len(msgs):
        if stop is not None and stop.is_set():
            break
        acc += per_ms
        k = int(acc)
        acc -= k
        for _ in range(k):
            if i >= len(msgs):
                break
            while True:
                try:
                    bus.send(msgs[i])
                    break
                except can.CanOperationError:  # ENOBUFS on vcan: the sender is the bottleneck
                    time.sleep(0.0001)
            i += 1
        slot += 1
        clk.sleep_until_ns(t0 + slot * 1_000_000)
    return i / ((clk.now_ns() - t0) / NS)


def bench_virtual(rate: float, duration: float, tmp: Path) -> dict:
    from otsm_tools.trace.record import BusSource, Recorder

    ch = f"bench-{os.getpid()}"
    rx = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    rec = Recorder(tmp / "virtual.mcap", source=BusSource(rx), interface="virtual", channel=ch)
    box: list = []
    th = threading.Thread(target=lambda: box.append(rec.run()))
    th.start()
    rec.ready.wait(5)
    msgs = _frames(int(rate * duration))
    with can.Bus(interface="virtual", channel=ch, receive_own_messages=False) as tx:
        sent_rate = _paced_send(tx, msgs, rate)
    deadline = time.monotonic() + 30
    while rec.recorder.frames + rec.dropped < len(msgs) and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.stop("bench")
    th.join(30)
    rx.shutdown()
    res = box[0]
    d = {"frames": res.frames, "duration_s": res.duration_s, "drops": res.drops,
         "dropped_queue": res.dropped_queue, "dropped_kernel": res.dropped_kernel,
         "kernel_drops_counted": res.kernel_drops_counted, "max_queue": res.max_queue,
         "cpu_s": res.cpu_s, "writer_cpu_s": res.writer_cpu_s, "rx_cpu_s": res.rx_cpu_s}
    out = _figures("virtual (sender in-process)", rate, d)
    out["sent_rate"] = sent_rate
    out["note"] = "process CPU includes the in-process sender"
    return out


def _vcan_ok(channel: str) -> bool:
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


_SENDER = r"""
import sys, time, can
sys.path.insert(0, {bench_dir!r})
from bench_recorder import _frames, _paced_send
rate, n, ch = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
msgs = _frames(n)
with can.Bus(interface="socketcan", channel=ch) as bus:
    print(_paced_send(bus, msgs, rate))
"""


def bench_vcan(rate: float, duration: float, tmp: Path, channel: str) -> dict:
    out = tmp / "vcan.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "otsm_tools.trace", "record", "--interface",
                            "socketcan", "--channel", channel, "--out", str(out), "--json"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 20
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.5)
    n = int(rate * duration)
    code = _SENDER.format(bench_dir=str(Path(__file__).resolve().parent))
    snd = subprocess.run([sys.executable, "-c", code, str(rate), str(n), channel],
                         capture_output=True, text=True, timeout=duration + 60)
    time.sleep(1.0)
    rec.terminate()
    stdout, stderr = rec.communicate(timeout=30)
    if rec.returncode != 0 or snd.returncode != 0:
        raise RuntimeError(f"vcan bench failed: {stderr} {snd.stderr}")
    res = json.loads(stdout)
    d = _figures("vcan (separate sender process)", rate, res)
    d["sent"] = n
    d["sent_rate"] = float(snd.stdout.strip() or 0)
    d["missing"] = n - res["frames"]
    return d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mode", choices=("all", "writepath", "selftest", "virtual", "vcan"),
                    default="all")
    ap.add_argument("--rate", type=float, action="append",
                    help="frames/s to sustain (repeatable; default 10000 and 20000)")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rates = args.rate or [10_000.0, 20_000.0]
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as td:
        tmp = Path(td)
        if args.mode in ("all", "writepath"):
            results.append(bench_writepath(100_000, tmp))
        for rate in rates:
            if args.mode in ("all", "selftest"):
                results.append(bench_selftest(rate, args.duration, tmp))
            if args.mode in ("all", "virtual"):
                results.append(bench_virtual(rate, args.duration, tmp))
            if args.mode in ("all", "vcan"):
                if _vcan_ok(args.channel):
                    results.append(bench_vcan(rate, args.duration, tmp, args.channel))
                elif args.mode == "vcan":
                    print(f"no {args.channel} here (kernel without CAN?)", file=sys.stderr)
                    return 2
    host = f"{platform.node()} ({os.cpu_count()} CPUs, {platform.release()})"
    if args.json:
        print(json.dumps({"host": host, "results": results}, indent=2))
        return 0
    print(f"recorder benchmark on {host}, duration {args.duration:g} s per run")
    for r in results:
        if r["mode"] == "writepath":
            print(f"  write path alone: {r['frames_per_s']:,.0f} frames/s max, "
                  f"{r['cpu_ms_per_1000']:.1f} ms CPU per 1000 frames, "
                  f"{r['bytes_per_frame']:.1f} bytes/frame on disk")
            continue
        if "sent" in r:  # separate sender: the recorder's lifetime is longer than the send
            extra = f" of {r['sent']:,} sent at {r['sent_rate']:,.0f}/s, {r['missing']} missing"
        elif "sent_rate" in r:
            extra = f", sent at {r['sent_rate']:,.0f}/s"
        else:
            extra = ""
        kd = r["dropped_kernel"] if r["kernel_drops_counted"] else "n/a"
        rate = "" if "sent" in r else f" ({r['achieved_rate']:,.0f}/s)"
        print(f"  {r['mode']}: target {r['target_rate']:,.0f}/s, recorded {r['frames']:,}"
              f"{rate}{extra}, drops {r['drops']} (queue "
              f"{r['dropped_queue']}, kernel {kd}), max queue {r['max_queue']}; CPU per 1000 "
              f"frames {r['cpu_ms_per_1000']:.1f} ms (writer {r['writer_cpu_ms_per_1000']:.1f}, "
              f"rx {r['rx_cpu_ms_per_1000']:.1f}), {r['cpu_percent_of_one_core']:.0f} % of a core"
              + (f"; {r['note']}" if "note" in r else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

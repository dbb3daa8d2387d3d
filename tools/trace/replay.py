"""``otsm-trace replay``: recorded frames back onto a bus with their original relative timing.

Like can-utils' ``canplayer``, but with absolute deadlines: frame k is sent at
``start + (t_k - t_0) / speed`` on CLOCK_MONOTONIC (``clock_nanosleep(TIMER_ABSTIME)`` via
:class:`otsm_rt.clock.MonotonicClock`), so a late frame never shifts the ones after it. The trace
is loaded into compact arrays first (about 30 bytes a frame) so no file parsing competes with
the send loop; ``can.Message`` objects are built just in time.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from otsm_tools.trace.frames import iter_raw
from otsm_tools.trace.report import summarize
from otsm_tools.trace.source import open_trace

NS = 1_000_000_000


def parse_ids(text: str | None) -> set[int] | None:
    """``"0x002,0x003,35"`` -> {2, 3, 35}; None/empty = all ids."""
    if not text:
        return None
    out = set()
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        try:
            out.add(int(part, 0))
        except ValueError:
            raise ValueError(f"--ids: {part!r} is not an id (use 0x123 or 291)") from None
    return out


@dataclass
class Frames:
    """A trace's frames as columns (receive time relative to the first frame, ns)."""

    t_ns: np.ndarray
    ids: np.ndarray
    ext: np.ndarray
    rtr: np.ndarray
    fd: np.ndarray
    dlc: np.ndarray
    data: list[bytes]
    skipped_error: int = 0
    skipped_ids: int = 0
    channel: str | None = None

    def __len__(self) -> int:
        return len(self.data)

    def message(self, i: int) -> can.Message:
        return can.Message(arbitration_id=int(self.ids[i]), is_extended_id=bool(self.ext[i]),
                           is_remote_frame=bool(self.rtr[i]), is_fd=bool(self.fd[i]),
                           dlc=int(self.dlc[i]), data=self.data[i], check=False)


def load_frames(path: str | Path, ids: Iterable[int] | None = None,
                progress: bool | None = None, warn: Any = None) -> Frames:
    wanted = set(ids) if ids is not None else None
    reader = open_trace(path, progress=progress, warn=warn)
    t, ii, ee, rr, ff, dd, data = [], [], [], [], [], [], []
    err = skipped = 0
    for t_ns, msg in iter_raw(reader):
        if msg.is_error_frame:
            err += 1  # error frames are made by controllers, not sendable
            continue
        if wanted is not None and msg.arbitration_id not in wanted:
            skipped += 1
            continue
        t.append(t_ns)
        ii.append(msg.arbitration_id)
        ee.append(msg.is_extended_id)
        rr.append(msg.is_remote_frame)
        ff.append(msg.is_fd)
        dd.append(msg.dlc)
        data.append(bytes(msg.data))
    t_arr = np.asarray(t, dtype=np.int64)
    if t_arr.size:
        t_arr = t_arr - t_arr[0]
    chan = (reader.metadata.get("recording") or {}).get("channel")
    return Frames(t_arr, np.asarray(ii, dtype=np.int64), np.asarray(ee, dtype=bool),
                  np.asarray(rr, dtype=bool), np.asarray(ff, dtype=bool),
                  np.asarray(dd, dtype=np.int64), data, err, skipped, chan)


@dataclass
class ReplayResult:
    sent: int = 0
    failed: int = 0
    retried: int = 0
    skipped_error: int = 0
    skipped_ids: int = 0
    duration_s: float = 0.0
    trace_duration_s: float = 0.0
    lateness_us: dict[str, Any] = field(default_factory=dict)
    stopped: str = ""
    start_unix_s: float = 0.0

    def summary(self) -> str:
        lt = self.lateness_us
        late = (f"lateness p50 {lt['p50']:.0f} us, p99 {lt['p99']:.0f} us, max {lt['max']:.0f} us"
                if lt.get("count") else "no frames")
        return (f"otsm-trace replay: sent {self.sent} frames in {self.duration_s:.3f} s "
                f"(trace {self.trace_duration_s:.3f} s), {self.failed} failed, {self.retried} "
                f"retried, skipped {self.skipped_error} error frames and {self.skipped_ids} by "
                f"--ids; {late}; {self.stopped or 'end of trace'}")


def replay(frames: Frames, bus: can.BusABC, *, speed: float = 1.0, lead_s: float = 0.05,
           stop: threading.Event | None = None, send_timeout_s: float = 0.01,
           clock: Any = None) -> ReplayResult:
    """Send ``frames`` on ``bus`` at ``start + t / speed`` (absolute deadlines)."""
    from otsm_rt.clock import MonotonicClock

    if not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    clock = clock or MonotonicClock()
    res = ReplayResult(skipped_error=frames.skipped_error, skipped_ids=frames.skipped_ids)
    n = len(frames)
    res.trace_duration_s = float(frames.t_ns[-1]) / NS if n else 0.0
    late = np.zeros(n, dtype=np.float64)
    deadlines = (frames.t_ns / speed).astype(np.int64)
    now0, wall0 = clock.now_ns(), time.time()
    start = now0 + int(lead_s * NS)
    res.start_unix_s = wall0 + lead_s  # wall-clock time of the first deadline
    send = bus.send
    now_ns = clock.now_ns
    sleep_until = clock.sleep_until_ns
    for i in range(n):
        if stop is not None and stop.is_set():
            res.stopped = "stopped"
            break
        d = start + int(deadlines[i])
        sleep_until(d)
        msg = frames.message(i)
        late[i] = (now_ns() - d) / 1000.0
        try:
            send(msg)
            res.sent += 1
        except (can.CanError, OSError):
            # a full TX queue (ENOBUFS): retry briefly, then count the frame as failed
            t_end = time.monotonic() + send_timeout_s
            ok = False
            while time.monotonic() < t_end:
                time.sleep(0.0002)
                res.retried += 1
                try:
                    send(msg)
                    ok = True
                    break
                except (can.CanError, OSError):
                    continue
            if ok:
                res.sent += 1
            else:
                res.failed += 1
    res.duration_s = (now_ns() - start) / NS
    done = late[: res.sent + res.failed]
    res.lateness_us = summarize(done)
    return res


def run_replay(path: str, interface: str | None, channel: Any, speed: float,
               ids: str | None, progress: bool | None, loop: int = 1) -> ReplayResult:
    from otsm_rt.bus import open_bus

    frames = load_frames(path, parse_ids(ids), progress=progress)
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = open_bus(None, interface, channel)
    try:
        res = ReplayResult()
        for _ in range(max(1, loop)):
            res = replay(frames, bus, speed=speed, stop=stop)
            if stop.is_set():
                res.stopped = "stopped by signal"
                break
        return res
    finally:
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)

"""Shared helpers of the trace tests (no tests here): synthetic traces via the real write path."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import can

from otsm_rt import codec
from otsm_rt.codec import AliveCounter
from otsm_tools.trace.mcap_io import TraceWriter
from otsm_tools.trace.record import (
    FrameRecorder,
    LoadedConfig,
    models_from_configs,
    write_config_metadata,
)

NS = 1_000_000_000
T0_NS = 1_700_000_000 * NS  # a plausible epoch time for synthetic receive stamps


def write_trace(path: Path, frames: Iterable[tuple[int, can.Message]],
                configs: Sequence[LoadedConfig] = (), chunk_size: int = 4096,
                close: bool = True) -> FrameRecorder:
    """Write ``(t_ns, msg)`` pairs in order through :class:`FrameRecorder` (the recorder's path)."""
    w = TraceWriter(path, chunk_size=chunk_size)
    write_config_metadata(w, configs)
    rec = FrameRecorder(w, models_from_configs(configs))
    for t_ns, msg in frames:
        rec.record(msg, t_ns)
    if close:
        w.close()
    return rec


def closed_loop(seconds: float = 1.0, *, node: int = 0, alpha: float = 0.6, mass: float = 0.1,
                U: float = 1.0, x0: float = -1.0, period_s: float = 0.001,
                latency_s: float = 0.0003, harmonic: float = 0.5,
                t0_ns: int = T0_NS) -> list[tuple[int, can.Message]]:
    """A closed OTSM loop as it appears on the bus: Encoder, the ForceCommand answering it
    ``latency_s`` later, and the emulator's EmulatorDebug (xi, applied u) each period.
    Forward Euler, xi = harmonic * sin(20 t)."""
    enc, cmd, dbg = AliveCounter(), AliveCounter(), AliveCounter()
    x, v, u = x0, 0.0, 0.0
    out: list[tuple[int, can.Message]] = []
    n = int(round(seconds / period_s))
    c_ = alpha * mass / U
    for k in range(n):
        t = k * period_s
        tk = t0_ns + int(round(t * NS))
        xi = harmonic * math.sin(20.0 * t)
        ec = enc.next()
        out.append((tk, codec.encode(codec.Encoder(x, v, 0, ec), node)))
        out.append((tk + 20_000, codec.encode(codec.EmulatorDebug(xi, u, dbg.next()), node)))
        s = x + c_ * v * abs(v)
        u = -U if s > 0 else (U if s < 0 else 0.0)
        out.append((tk + int(latency_s * NS), codec.encode(
            codec.ForceCommand(u, ec, False, False, cmd.next()), node)))
        a = (u + xi) / mass
        x, v = x + v * period_s, v + a * period_s
    out.sort(key=lambda p: p[0])
    return out


def make_reference_fixtures(out_dir: Path) -> None:
    """(Re)generate tests/files/traces/: ``python -c "import sys; sys.path.insert(0, 'tests');
    import test_trace_helpers as h; h.make_reference_fixtures(h.Path('tests/files/traces'))"``
    (from the checkout). Only when the trace format changes on purpose."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from otsm_tools.trace.record import load_config_file

    frames = closed_loop(0.15, harmonic=0.5)
    t_end = frames[-1][0]
    cst = AliveCounter()
    frames.insert(0, (T0_NS - 1000, codec.encode(
        codec.ControllerStatus(codec.State.ACTIVE, 0, 1, False, 0, 300, cst.next()), 0)))
    bad = codec.encode(codec.Encoder(0.0, 0.0, 0, 5), 0)
    bad.data[0] ^= 0x10
    frames.append((t_end + 1000, bad))
    frames.append((t_end + 2000, codec.encode(
        codec.ControllerStatus(codec.State.FAULT, 1, 0, True, 1, 300, cst.next()), 0)))
    lc = load_config_file(Path("config/scenarios/harmonic.yaml"))
    out = out_dir / "reference_run.mcap"
    write_trace(out, frames, configs=[lc], chunk_size=8192)
    ends = []
    with open(out, "rb") as f:
        for r in StreamReader(f, emit_chunks=True).records:
            if isinstance(r, Chunk):
                ends.append(f.tell())
    data = out.read_bytes()
    (out_dir / "reference_run_truncated.mcap").write_bytes(data[: (ends[1] + ends[2]) // 2])
    (out_dir / "not_mcap.mcap").write_text(
        "candump-style text, not MCAP\n(1699999999.123456) vcan0 123#DEADBEEF\n")

"""Shared helpers of the trace tests (no tests here): synthetic traces via the real write path."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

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
    import support.traces as h; h.make_reference_fixtures(h.Path('tests/files/traces'))"``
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


def controller_run(scn: Any, seconds: float, events: Iterable[tuple[float, Any]] = (), *,
                   latency_s: float = 0.0002, t0_ns: int = T0_NS
                   ) -> tuple[list[tuple[int, can.Message]], list[float]]:
    """The shipped :class:`ControllerCore` (auto-enable) closing the loop on the scenario's
    plant, as the bus carries it: each period the Encoder frame at ``t_k``, handled by the
    controller ``latency_s`` later (its clock: seconds since the first frame), its answer 10 us
    after that; *events* are host frames ``(t_s, Setpoint | Control)`` sent at ``t_s``.

    Returns the frames ``(t_ns, msg)`` in time order and, per Encoder frame, the controller's
    own ``x_ref`` when it handled it (what it used, when ACTIVE).
    """
    from otsm_rt.controller import ControllerCore
    from plant_emulator.plant import Plant

    core = ControllerCore(scn.controller, auto_enable=True, now=0.0)
    plant = Plant.from_config(scn.plant)
    node = scn.controller.node_id
    dt = scn.plant.period_s
    enc_ctr = AliveCounter()
    host_ctr = {codec.Setpoint: AliveCounter(), codec.Control: AliveCounter()}
    pending = sorted(events, key=lambda e: e[0])
    out: list[tuple[int, can.Message]] = []
    x_ref: list[float] = []

    def handle(msg: can.Message, t_s: float) -> list[can.Message]:
        now = t_s + latency_s
        sent = core.on_message(msg, now)
        if now >= core.next_deadline():
            sent += core.on_timer(now)
        t_out = t0_ns + int(round((now + 10e-6) * NS))
        out.extend((t_out, m) for m in sent)
        return sent

    for k in range(int(round(seconds / dt))):
        t = k * dt
        while pending and pending[0][0] <= t:
            t_e, frame = pending.pop(0)
            frame.counter = host_ctr[type(frame)].next()
            host = codec.encode(frame, node)
            out.append((t0_ns + int(round(t_e * NS)), host))
            handle(host, t_e)
        enc = codec.encode(codec.Encoder(plant.x, plant.v, 0, enc_ctr.next()), node)
        out.append((t0_ns + int(round(t * NS)), enc))
        answers = [codec.decode(m) for m in handle(enc, t)]
        x_ref.append(core.reference.at(t + latency_s))
        u = next((f.force for f in answers if isinstance(f, codec.ForceCommand)), 0.0)
        plant.step(u, 0.0, dt)
    out.sort(key=lambda p: p[0])
    return out, x_ref


def scenario_config(scn: Any) -> LoadedConfig:
    """*scn* as the recorder stores a ``--config`` scenario file (for the trace's metadata)."""
    import yaml

    from otsm_rt.config import to_dict

    resolved = {"name": scn.name, "description": scn.description,
                "duration_s": scn.duration_s, "controller": to_dict(scn.controller),
                "plant": to_dict(scn.plant)}
    return LoadedConfig(f"{scn.name}.yaml", "scenario", yaml.safe_dump(resolved), resolved, scn)

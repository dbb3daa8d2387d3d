"""A simulated run written as the bench records it: one MCAP through the recorder's write path.

Per tick k of an :func:`otsm_tools.sim.engine.simulate` run: the Encoder frame (the measured
position and velocity, wire-quantised by the codec) at ``t_k``, the emulator's EmulatorDebug
(xi, applied force) 20 us later, and the ForceCommand answering it ``latency_s`` after the
Encoder frame -- before the next tick, so the plant applies it over ``[t_k, t_k+1)`` as the
simulator did.  The scenario goes into the metadata the way ``otsm-trace record --config``
stores it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from otsm_rt import codec, config
from otsm_rt.codec import AliveCounter
from otsm_tools.sim.engine import SimResult, simulate
from otsm_tools.trace.mcap_io import TraceWriter
from otsm_tools.trace.record import (
    FrameRecorder,
    LoadedConfig,
    models_from_configs,
    write_config_metadata,
)

NS = 1_000_000_000
T0_NS = 1_700_000_000 * NS


def loaded_scenario(scenario: Any) -> LoadedConfig:
    """The scenario as ``otsm-trace record --config`` loads it (text = its resolved YAML)."""
    import yaml

    resolved = {"name": scenario.name, "description": scenario.description,
                "duration_s": scenario.duration_s,
                "controller": config.to_dict(scenario.controller),
                "plant": config.to_dict(scenario.plant)}
    return LoadedConfig(f"{scenario.name}.yaml", "scenario", yaml.safe_dump(resolved),
                        json.loads(json.dumps(resolved)), scenario)


def write_sim_trace(path: Path, scenario: Any, *, latency_s: float = 0.0003,
                    node: int = 0) -> SimResult:
    """Simulate ``scenario`` and write it to ``path`` as a recorded run; return the run."""
    r = simulate(scenario)
    x_ref = r.x - r.x1
    enc, cmd, dbg = AliveCounter(), AliveCounter(), AliveCounter()
    frames = []
    for k in range(len(r.t)):
        tk = T0_NS + int(round(r.t[k] * NS))
        ec = enc.next()
        xm = float(r.x1_meas[k] + x_ref[k])
        vm = float(r.x2_meas[k] + (r.v[k] - r.x2[k]))
        frames.append((tk, codec.encode(codec.Encoder(xm, vm, 0, ec), node)))
        frames.append((tk + 20_000, codec.encode(
            codec.EmulatorDebug(float(r.xi[k]), float(r.u_applied[k]), dbg.next()), node)))
        frames.append((tk + int(latency_s * NS), codec.encode(
            codec.ForceCommand(float(r.u[k]), ec, False, False, cmd.next()), node)))
    frames.sort(key=lambda p: p[0])
    configs = [loaded_scenario(scenario)]
    w = TraceWriter(path, chunk_size=1 << 16)
    write_config_metadata(w, configs)
    rec = FrameRecorder(w, models_from_configs(configs))
    for t_ns, msg in frames:
        rec.record(msg, t_ns)
    w.close()
    return r

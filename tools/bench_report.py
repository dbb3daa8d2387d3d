"""Closed-loop figures of a bench run, computed from its MCAP trace.

The trace is the record of what really crossed the bus, so the bench judges the run from it —
not from what the processes say about themselves: settling time and final error from the
Encoder frames, |u| from the ForceCommand frames, the regime from (s, u) replayed through the
same :class:`otsm_rt.laws.RegimeTracker` the daemon uses, latency/jitter/rejections from
:func:`otsm_tools.trace_report.report_dict`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def closed_loop_metrics(run: dict[str, Any], scenario: Any, tol: float) -> dict[str, Any]:
    """Settling time, final |x1|, max |u|, switches and dominant regime of one recorded run."""
    from otsm_rt import laws, sim

    enc_t = run["enc_t"]
    if enc_t.size == 0:
        return {"settling_time_s": None, "final_abs_x1": None, "regime": "unknown",
                "max_abs_u": None, "switches": 0, "encoder_frames": 0}
    ctrl = scenario.controller
    sp_x = np.where(np.isnan(run["sp_position"]), ctrl.setpoint.position, run["sp_position"])
    sp_v = np.where(np.isnan(run["sp_velocity"]), ctrl.setpoint.velocity, run["sp_velocity"])
    t = (enc_t - enc_t[0]) * 1e-9
    x1 = run["position"] - sp_x
    x2 = run["velocity"] - sp_v
    # u in force at each encoder sample: the latest command sent at or after it (the answer).
    force = run["force"]
    cmd_t = run["cmd_t"]
    if cmd_t.size:
        idx = np.searchsorted(cmd_t, enc_t, side="left")
        idx = np.clip(idx, 0, cmd_t.size - 1)
        u = force[idx]
    else:
        u = np.zeros_like(x1)
    law = laws.make_law(ctrl.law, ctrl.mass, ctrl.force_bound)
    s = law.surface_array(x1, x2)
    tracker = laws.RegimeTracker()
    regime = np.fromiter((tracker.update(float(si), float(ui)) for si, ui in zip(s, u, strict=True)),
                         dtype=np.int64, count=s.size)
    settle = sim.settling_time(t, x1, tol)
    settle_index = None if settle is None else int(np.searchsorted(t, settle))
    return {
        "settling_time_s": settle,
        "final_abs_x1": float(abs(x1[-1])),
        "regime": sim.dominant_regime(regime, settle_index),
        "max_abs_u": float(np.max(np.abs(force))) if force.size else None,
        "switches": sim.count_switches(force) if force.size else 0,
        "encoder_frames": int(enc_t.size),
        "command_frames": int(cmd_t.size),
    }


def trace_metrics(mcap: Path, scenario: Any, tol: float, plot_dir: Path | None) -> dict[str, Any]:
    """Everything the bench reports that comes from the trace; writes plots when asked."""
    from otsm_tools import trace_plot, trace_report

    rep = trace_report.report_dict(mcap, keep_series=plot_dir is not None, progress=False)
    run = trace_plot.load_run(mcap, scenario.controller.node_id, progress=False)
    out = closed_loop_metrics(run, scenario, tol)
    lat = rep.get("reaction_latency_us") or {}
    out["reaction_latency_us"] = {k: lat.get(k) for k in ("p50", "p99", "p999", "max", "count")}
    per = rep.get("encoder_period_us") or {}
    out["encoder_period_us"] = {k: per.get(k) for k in ("p50", "p99", "p999", "max", "count")}
    out["rejected_frames"] = rep.get("rejected_frames", {})
    out["trace_missed_periods"] = rep.get("missed_periods")
    out["trace_truncated"] = bool(run.get("truncated"))
    if plot_dir is not None:
        plot_dir.mkdir(parents=True, exist_ok=True)
        paths = trace_plot.paper_plots(mcap, plot_dir, node=scenario.controller.node_id,
                                       progress=False)
        paths += trace_plot.report_plots(rep, plot_dir)
        out["plot_files"] = [str(p) for p in paths]
    return out

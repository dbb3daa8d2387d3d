"""Closed-loop figures of a bench run, computed from its MCAP trace.

The trace is the record of what really crossed the bus, so the bench judges the run from it —
not from what the processes say about themselves: settling time and final error from the
Encoder frames, |u| from the ForceCommand frames, the regime from (s, u) replayed through the
same :class:`otsm_rt.regime.RegimeTracker` the daemon uses, latency/jitter/rejections from
:func:`otsm_tools.trace.report.report_dict`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def closed_loop_metrics(run: dict[str, Any], scenario: Any, tol: float) -> dict[str, Any]:
    """Settling time, final |x1|, max |u|, switches and dominant regime of one recorded run
    (a :func:`otsm_tools.trace.plot.load_run` result: x1 from the reference it rebuilt).

    Only the closed-loop part counts: Encoder frames up to the last ForceCommand. The bench stops
    the controller first, so the plant's frames after the controller's final (safe) command show
    the axis coasting under u = 0 -- with a harmonic or binary perturbation it drifts off, which
    says nothing about the control loop (``open_loop_tail_frames`` counts them).
    """
    from otsm_rt import laws
    from otsm_rt.regime import RegimeTracker
    from otsm_tools.sim import engine as sim
    from otsm_tools.trace import plot as trace_plot

    enc_t = np.asarray(run["enc_t"])
    force = np.asarray(run["force"])
    cmd_t = np.asarray(run["cmd_t"])
    n = closed_loop_frames(run)
    tail = enc_t.size - n
    enc_t = enc_t[:n]
    if enc_t.size == 0:
        return {"settling_time_s": None, "final_abs_x1": None, "regime": "unknown",
                "max_abs_u": float(np.max(np.abs(force))) if force.size else None,
                "switches": sim.count_switches(force) if force.size else 0,
                "encoder_frames": 0, "command_frames": int(cmd_t.size),
                "open_loop_tail_frames": tail}
    ctrl = scenario.controller
    t = (enc_t - enc_t[0]) * 1e-9
    x1, x2 = trace_plot.axis_errors(run)  # from the reference the controller followed
    x1 = x1[:n]
    x2 = x2[:n]
    # u in force at each encoder sample: the latest command sent at or after it (the answer).
    if cmd_t.size:
        idx = np.searchsorted(cmd_t, enc_t, side="left")
        idx = np.clip(idx, 0, cmd_t.size - 1)
        u = force[idx]
    else:
        u = np.zeros_like(x1)
    law = laws.make_law(ctrl.law, ctrl.mass, ctrl.force_bound)
    s = law.surface_array(x1, x2)
    tracker = RegimeTracker()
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
        "open_loop_tail_frames": tail,
    }


def closed_loop_frames(run: dict[str, Any]) -> int:
    """How many leading Encoder frames belong to the closed loop (up to the last command)."""
    enc_t = np.asarray(run["enc_t"])
    cmd_t = np.asarray(run["cmd_t"])
    return int(np.searchsorted(enc_t, cmd_t[-1], side="right")) if cmd_t.size else enc_t.size


def bus_gaps(run: dict[str, Any], timeouts_s: dict[str, float]) -> dict[str, Any]:
    """Per stream (``encoder``: valid Encoder frames, ``command``: ForceCommand frames), how many
    gaps between consecutive frames on the bus were longer than the watchdog timeout given for
    it, and the longest gap: how often that watchdog trips (or would have) on this run.
    Encoder frames after the controller's last command are left out (it had stopped)."""
    out: dict[str, Any] = {}
    streams = (("encoder", np.asarray(run["enc_t"], dtype=np.int64)[:closed_loop_frames(run)]),
               ("command", np.asarray(run["cmd_t"], dtype=np.int64)))
    for what, t in streams:
        limit = timeouts_s.get(what)
        if limit is None:
            continue
        gap_s = np.diff(t) * 1e-9 if t.size > 1 else np.zeros(0)
        out[what] = {
            "timeout_ms": round(limit * 1e3, 6),
            "over_timeout": int(np.count_nonzero(gap_s > limit)),
            "max_gap_ms": round(float(gap_s.max()) * 1e3, 3) if gap_s.size else None,
        }
    return out


def trace_metrics(mcap: Path, scenario: Any, tol: float, plot_dir: Path | None,
                  timeouts_s: dict[str, float] | None = None) -> dict[str, Any]:
    """Everything the bench reports that comes from the trace; writes plots when asked.

    *timeouts_s* (``{"encoder": s, "command": s}``) adds ``bus_gaps`` (see :func:`bus_gaps`).
    """
    from otsm_tools.trace import plot as trace_plot
    from otsm_tools.trace import report as trace_report

    rep = trace_report.report_dict(mcap, keep_series=plot_dir is not None, progress=False)
    run = trace_plot.load_run(mcap, scenario.controller.node_id, progress=False,
                              config=scenario.controller)
    out = closed_loop_metrics(run, scenario, tol)
    if timeouts_s:
        out["bus_gaps"] = bus_gaps(run, timeouts_s)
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

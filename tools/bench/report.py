"""Closed-loop figures of a bench run, computed from its MCAP trace.

The trace is the record of what really crossed the bus, so the bench judges the run from it —
not from what the processes say about themselves: settling time and final error from the
Encoder frames, |u| from the ForceCommand frames, the regime from (s, u) replayed through the
same :class:`otsm_rt.regime.RegimeTracker` the daemon uses, latency/jitter/rejections from
:func:`otsm_tools.trace.report.report_dict`.
"""

from __future__ import annotations

import math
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
        return {"settling_time_s": None, **band_figures(np.zeros(0), np.zeros(0), 1.0),
                "stalls": stalls(enc_t, 1.0), "final_abs_x1": None, "regime": "unknown",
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
    period = float(getattr(scenario.plant, "period_s", ctrl.period_s))
    return {
        "settling_time_s": settle,
        **band_figures(t, x1, tol, approach_time(scenario, tol)),
        "stalls": stalls(enc_t, period),
        "final_abs_x1": float(abs(x1[-1])),
        "regime": sim.dominant_regime(regime, settle_index),
        "max_abs_u": float(np.max(np.abs(force))) if force.size else None,
        "switches": sim.count_switches(force) if force.size else 0,
        "encoder_frames": int(enc_t.size),
        "command_frames": int(cmd_t.size),
        "open_loop_tail_frames": tail,
    }


def approach_time(scenario: Any, tol: float) -> float:
    """How long the law needs from the band edge |x1| = tol to the origin: on OTSM's curve
    ``x1 = -alpha*m/U * x2|x2|`` it is ``2*sqrt(alpha*m*tol/U)``; for alpha < 1 (and other
    laws) the time-optimal ``2*sqrt(m*tol/U)`` bounds it. The residual band is measured after
    it, so it shows the band the loop holds, not the last of its approach."""
    c = scenario.controller
    alpha = getattr(c.law, "alpha", None)
    k = max(1.0, float(alpha)) if isinstance(alpha, int | float) else 1.0
    return 2.0 * math.sqrt(k * c.mass * tol / c.force_bound)


def band_figures(t: np.ndarray, x1: np.ndarray, tol: float, approach_s: float = 0.0
                 ) -> dict[str, Any]:
    """When |x1| first entered the ``tol`` band, when it first left it again (None: it stayed
    to the end -- the only case the bench calls settled), and the band it really held from
    that entry plus ``approach_s`` (:func:`approach_time`) to the end: ``residual_band`` =
    max |x1| and ``residual_band_p99`` (a single sample's final |x1| says little about a
    chattering loop). The simulator's figure goes through the same function, so the two
    compare like for like."""
    a = np.abs(np.asarray(x1, dtype=float))
    t = np.asarray(t, dtype=float)
    inside = a < tol  # NaN counts as outside
    hit = np.flatnonzero(inside)
    none = {"entered_band_at": None, "left_band_at": None, "residual_band": None,
            "residual_band_p99": None, "residual_band_from_s": None}
    if hit.size == 0:
        return none
    first = int(hit[0])
    out_after = np.flatnonzero(~inside[first:])
    left = None if out_after.size == 0 else float(t[first + int(out_after[0])])
    start = float(t[first]) + approach_s
    tail = a[np.searchsorted(t, start):]
    finite = tail[np.isfinite(tail)]
    return {
        "entered_band_at": float(t[first]),
        "left_band_at": left,
        "residual_band": float(finite.max()) if finite.size else None,
        "residual_band_p99": float(np.percentile(finite, 99.0)) if finite.size else None,
        "residual_band_from_s": round(start, 6) if tail.size else None,
    }


#: An encoder gap longer than this many nominal periods is a stall (the loop ran blind).
STALL_PERIODS = 2.0


def stalls(enc_t: np.ndarray, period_s: float) -> dict[str, Any]:
    """Encoder gaps longer than STALL_PERIODS periods: how many, the longest, their total time
    (ms). Why: each one holds the last command for several periods, which widens the band the
    loop can hold well beyond the offline figure."""
    t = np.asarray(enc_t, dtype=np.int64)
    gap_s = np.diff(t) * 1e-9 if t.size > 1 else np.zeros(0)
    big = gap_s[gap_s > STALL_PERIODS * period_s]
    return {"count": int(big.size),
            "max_ms": round(float(big.max()) * 1e3, 3) if big.size else 0.0,
            "total_ms": round(float(big.sum()) * 1e3, 3) if big.size else 0.0,
            "threshold_ms": round(STALL_PERIODS * period_s * 1e3, 6)}


def sim_band(scenario: Any, duration_s: float, tol: float) -> dict[str, Any]:
    """:func:`band_figures` of the offline simulator (``otsm-sim``'s engine) on the same
    scenario and duration, from what its controller measured (as the Encoder frames carry)."""
    from otsm_tools.sim import engine as sim

    res = sim.simulate(scenario, duration_s, regime=False)
    return band_figures(res.t, res.x1_meas, tol, approach_time(scenario, tol))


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
                  timeouts_s: dict[str, float] | None = None,
                  bitrate: float | None = None, until_ns: int | None = None) -> dict[str, Any]:
    """Everything the bench reports that comes from the trace; writes plots when asked.

    *timeouts_s* (``{"encoder": s, "command": s}``) adds ``bus_gaps`` (see :func:`bus_gaps`).
    *until_ns* (receive-clock ns: when the bench began to stop the axes) ends the closed loop
    there: while several controllers exit on one CPU an axis still running can be held for a
    while, which says nothing about its control loop.
    """
    from otsm_tools.trace import plot as trace_plot
    from otsm_tools.trace import report as trace_report

    kw = {} if bitrate is None else {"bitrate": bitrate}
    rep = trace_report.report_dict(mcap, keep_series=plot_dir is not None, progress=False, **kw)
    run = trace_plot.load_run(mcap, scenario.controller.node_id, progress=False,
                              config=scenario.controller)
    if until_ns is not None:
        keep = np.asarray(run["cmd_t"]) <= until_ns
        run = {**run, "cmd_t": np.asarray(run["cmd_t"])[keep],
               "force": np.asarray(run["force"])[keep]}
    out = closed_loop_metrics(run, scenario, tol)
    if timeouts_s:
        out["bus_gaps"] = bus_gaps(run, timeouts_s)
    # this axis's own figures: another node's stray frames must not set them
    # (none at all when it sent nothing: on a shared bus the others' are not its own)
    by_node = rep.get("axes") or {}
    axis = (by_node.get(str(run["node"])) or {}) if by_node else rep
    lat = axis.get("reaction_latency_us") or {}
    out["reaction_latency_us"] = {k: lat.get(k) for k in ("p50", "p99", "p999", "max", "count")}
    per = axis.get("encoder_period_us") or {}
    out["encoder_period_us"] = {k: per.get(k) for k in ("p50", "p99", "p999", "max", "count")}
    out["trace_recorder"] = rep.get("recorder")
    out["trace_frames_by_id"] = (rep.get("frames") or {}).get("by_id", {})
    out["rejected_frames"] = rep.get("rejected_frames", {})
    out["trace_missed_periods"] = rep.get("missed_periods")
    out["trace_truncated"] = bool(run.get("truncated"))
    out["trace_bus_load"] = rep.get("bus_load") or {}
    if plot_dir is not None:
        plot_dir.mkdir(parents=True, exist_ok=True)
        paths = trace_plot.paper_plots(mcap, plot_dir, node=scenario.controller.node_id,
                                       progress=False)
        paths += trace_plot.report_plots(rep, plot_dir)
        out["plot_files"] = [str(p) for p in paths]
    return out


# ------------------------------------------------------------------------ trace cross-check

#: The stats-line field each sender reports its frames in, and the field of its send failures
#: (frames it handed to the socket that may never have reached the bus).
SENDERS = {"plant": ("frames_out", "tx_errors"), "controller": ("frames_sent", None)}
TRACE_WINDOW = ("recorder READY -> recorder stop (after its drain): the bench starts the "
                "recorder first and stops it last, so every frame the plant and the controller "
                "sent lies inside it")


def trace_cross_check(recorded_by_id: dict[str, int], stats: dict[str, dict[str, str]],
                      recorder: dict[str, Any] | None) -> dict[str, Any]:
    """Compare, per arbitration id, the frames each sender says it sent (its final stats line)
    with the frames the trace holds. Returns ``trace_complete``, ``trace_missing_frames`` and
    ``trace_check`` (per id, the window, the reasons).

    Why: a trace that lost frames still yields a settling time, a final |x1| and a verdict --
    of part of the run. The recorder counts what it knows it lost; this also catches what it
    could not know (a recorder stalled past the end, a file cut short).
    """
    from otsm_rt.codec import MsgType
    from otsm_rt.stats import parse_id_counts

    reasons: list[str] = []
    notes: list[str] = []
    by_id: dict[str, Any] = {}
    missing_total = 0
    for name, (field, errors_field) in SENDERS.items():
        st = stats.get(name)
        if not st or field not in st:
            reasons.append(f"the {name} printed no {field} in its stats line: cannot check "
                           "the trace against it")
            continue
        try:
            sent = parse_id_counts(st[field])
        except ValueError as exc:
            reasons.append(f"the {name}'s {field} is malformed ({exc})")
            continue
        missing = 0
        gone_why: list[str] = []
        for aid, n in sent.items():
            key = f"0x{aid:03X}"
            have = int(recorded_by_id.get(key, 0))
            try:
                kind = MsgType(aid & 0x1F).name if aid <= 0x7FF else "other"
            except ValueError:
                kind = "other"
            gone = max(0, n - have)
            missing += gone
            by_id[key] = {"sender": name, "type": kind, "sent": n, "recorded": have,
                          "missing": gone}
            if gone:
                gone_why.append(f"{gone} of {n} {kind} frames ({key}) the {name} sent are "
                                "not in the trace")
        failed = int(st.get(errors_field, 0) or 0) if errors_field else 0
        if failed and missing:
            # a failed send never reached the bus: not the recorder's loss
            notes.append(f"{failed} of the {name}'s sends failed: up to that many frames "
                         "never reached the bus")
            missing = max(0, missing - failed)
        if missing:
            reasons.extend(gone_why)
        missing_total += missing
    rec = recorder or {}
    lost = rec.get("lost")
    if rec and not rec.get("complete"):
        reasons.append(f"recorder: {rec.get('state')}")
    if not rec:
        reasons.append("no recorder verdict in the trace")
    complete = (not reasons) and missing_total == 0
    if isinstance(lost, int):
        missing_total = max(missing_total, lost)
    return {"trace_complete": complete, "trace_missing_frames": missing_total,
            "trace_check": {"window": TRACE_WINDOW, "by_id": by_id, "reasons": reasons,
                            "notes": notes}}


# ------------------------------------------------------------------------------ bus load


def wire_load(raw: dict[str, Any], n_axes: int, bitrate: float, warn_percent: float
              ) -> dict[str, Any]:
    """The bus load of a run against a real classic-CAN wire at *bitrate*, from
    :func:`otsm_tools.trace.busload.bus_load` over the trace (every frame's stuffed length
    from its real contents), and what it means for scaling: the share one axis takes and the
    largest number of such axes the wire carries in full (``max_axes``) and below
    *warn_percent* (``max_axes_below_warning``). ``warning`` is set past *warn_percent*.

    Why per axis: the recorder only listens, so every bit on the bus belongs to an axis; the
    share per axis scales to N axes of the same configuration. It is taken from the busiest
    100 ms window (``peak_percent``), not the mean: the mean runs over the whole trace, start
    and stop included, and would understate the steady load.
    """
    duration = float(raw.get("duration_s") or 0.0)
    frames = int(raw.get("frames") or 0)
    bps = float(raw.get("bits_per_s") or 0.0)
    percent = bps / bitrate * 100.0
    peak = raw.get("peak_percent")
    worst = max(percent, peak if isinstance(peak, int | float) else 0.0)
    per_axis = worst / n_axes if n_axes else 0.0
    out: dict[str, Any] = {
        "bitrate": bitrate,
        "frames": frames,
        "frames_per_s": round(frames / duration, 3) if duration > 0 else 0.0,
        "bits_per_s": round(bps, 3),
        "mean_bits_per_frame": round(float(raw.get("mean_bits_per_frame") or 0.0), 3),
        "percent": round(percent, 4),
        "peak_percent": raw.get("peak_percent"),
        "per_axis_percent": round(per_axis, 4),
        "max_axes": math.floor(100.0 / per_axis) if per_axis > 0 else None,
        "max_axes_below_warning": math.floor(warn_percent / per_axis) if per_axis > 0 else None,
        "warn_percent": warn_percent,
        "warning": None,
    }
    if worst > warn_percent:
        out["warning"] = (f"bus load {worst:.1f} % of {bitrate / 1e6:g} Mbit/s is past "
                          f"{warn_percent:g} %: low-priority frames wait for the wire")
    return out


def bench_load(cpu_percent: dict[str, float | None], missed: list[int | None]) -> dict[str, Any]:
    """What limits the bench itself on this machine, apart from the wire: the CPU its
    processes used (each one's ``cpu_percent`` from its stats line, summed, and as a share of
    the machine's CPUs) and the periods the plants missed (the emulators could not keep up)."""
    import os

    known = [v for v in cpu_percent.values() if isinstance(v, int | float)]
    cpus = os.cpu_count() or 1
    total = float(sum(known))
    return {"cpus": cpus, "processes": len(cpu_percent),
            "cpu_percent_by_process": cpu_percent,
            # None: no process said (``--bus virtual`` runs them as threads of the bench)
            "cpu_percent_total": round(total, 2) if known else None,
            "cpu_share_percent": round(total / cpus, 2) if known else None,
            "missed_periods_total": sum(m for m in missed if isinstance(m, int)),
            "note": "the emulators and controllers each wake every period; past ~100 % of a "
                    "CPU (or missed periods) the machine, not the wire, limits the axes"}

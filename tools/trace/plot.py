"""Figures from a trace: report histograms, and the paper's phase portrait and time series.

matplotlib (Agg) is imported inside the functions only: the recorder and the report's text and
JSON paths never load it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from otsm_rt.codec import MsgType
from otsm_tools.trace.frames import Gate, iter_raw, recorded_config
from otsm_tools.trace.mcap_io import TraceReader

NS = 1_000_000_000


def _mpl() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ------------------------------------------------------------------------------- report plots


def _hist(plt: Any, values: np.ndarray, title: str, xlabel: str, path: Path,
          marks: dict[str, Any]) -> None:
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    if values.size:
        lo, hi = float(values.min()), float(values.max())
        if hi <= lo:
            hi = lo + 1.0
        ax.hist(values, bins=min(200, max(10, int(np.sqrt(values.size)))), range=(lo, hi),
                color="#3465a4", edgecolor="none", log=True)
        for name, color in (("p50", "#4e9a06"), ("p99", "#f57900"), ("p999", "#cc0000")):
            v = marks.get(name)
            if v is not None:
                ax.axvline(v, color=color, lw=1, ls="--",
                           label=f"{name.replace('p999', 'p99.9')} = {v:.1f}")
        ax.legend(loc="upper right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no samples", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(f"{title} (n = {values.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count (log)")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def report_plots(rep: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Latency and period histograms (log counts) and latency over time, from
    :func:`otsm_tools.trace.report.report_dict` called with ``keep_series=True``."""
    plt = _mpl()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    series = rep.get("_series") or {}
    lat = np.concatenate([s["lat_us"] for s in series.values()]) if series else np.zeros(0)
    per = np.concatenate([s["period_us"] for s in series.values()]) if series else np.zeros(0)
    paths = [out / "latency_hist.png", out / "period_hist.png", out / "latency_time.png"]
    _hist(plt, lat, "Reaction latency (ForceCommand after its Encoder frame)",
          "latency [us]", paths[0], rep["reaction_latency_us"])
    _hist(plt, per, "Encoder inter-arrival time", "period [us]", paths[1],
          rep["encoder_period_us"])
    fig, ax = plt.subplots(figsize=(9, 4), dpi=110)
    t0 = None
    for node, s in sorted(series.items()):
        if s["lat_t_ns"].size == 0:
            continue
        if t0 is None:
            t0 = int(min(x["enc_t_ns"][0] for x in series.values() if x["enc_t_ns"].size))
        ax.plot((s["lat_t_ns"] - t0) / NS, s["lat_us"], ".", ms=1.5, alpha=0.6,
                label=f"axis{node}")
    if t0 is None:
        ax.text(0.5, 0.5, "no paired commands", ha="center", va="center",
                transform=ax.transAxes)
    else:
        ax.legend(loc="upper right", fontsize=8, markerscale=6)
    ax.set_title("Reaction latency over time")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("latency [us]")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(paths[2])
    plt.close(fig)
    return paths


# ------------------------------------------------------------------------------- paper plots


def _controller_cfg(metadata: dict[str, dict[str, str]], node: int) -> Any:
    """The controller config recorded for ``node`` (scenario or controller file), else None."""
    return recorded_config(metadata, "controller", node)


def load_run(path: str | Path, node: int | None = None, progress: bool | None = None,
             warn: Any = None) -> dict[str, Any]:
    """Time series of one axis from a trace (also used by ``otsm-bench``).

    Keys: ``node``, ``config`` (the recorded ControllerConfig or None), ``metadata``,
    ``truncated``, ``enc_t``/``position``/``velocity``/``sp_position``/``sp_velocity`` (per
    Encoder frame; set-point NaN until a Setpoint frame), ``cmd_t``/``force``,
    ``dbg_t``/``xi``/``applied``. Times are receive times in ns since the epoch; frames a
    receiver would drop (decode or sequence rejects) are left out.
    """
    reader = TraceReader(path, progress=progress, warn=warn)
    gate = Gate()
    enc_t, pos, vel, spx, spv = [], [], [], [], []
    cmd_t, force = [], []
    dbg_t, xi, applied = [], [], []
    sp = None
    chosen = node
    for t_ns, msg in iter_raw(reader):
        frame, reason, _, _ = gate.judge(msg)
        if frame is None or reason is not None:
            continue
        n = msg.arbitration_id >> 5
        if chosen is None and frame.msg_type == MsgType.ENCODER:
            chosen = n
        if n != chosen:
            continue
        mt = frame.msg_type
        if mt == MsgType.ENCODER:
            enc_t.append(t_ns)
            pos.append(frame.position)
            vel.append(frame.velocity)
            spx.append(np.nan if sp is None else sp[0])
            spv.append(np.nan if sp is None else sp[1])
        elif mt == MsgType.SETPOINT:
            sp = (frame.position, frame.velocity)
        elif mt == MsgType.FORCE_COMMAND:
            cmd_t.append(t_ns)
            force.append(frame.force)
        elif mt == MsgType.EMULATOR_DEBUG:
            dbg_t.append(t_ns)
            xi.append(frame.xi)
            applied.append(frame.applied_force)
    if chosen is None:
        raise ValueError(f"{path}: no Encoder frames in the trace: nothing to plot")
    cfg = _controller_cfg(reader.metadata, chosen)
    return {
        "node": chosen,
        "config": cfg,
        "metadata": reader.metadata,
        "truncated": reader.status.truncated,
        "enc_t": np.asarray(enc_t, dtype=np.int64),
        "position": np.asarray(pos),
        "velocity": np.asarray(vel),
        "sp_position": np.asarray(spx),
        "sp_velocity": np.asarray(spv),
        "cmd_t": np.asarray(cmd_t, dtype=np.int64),
        "force": np.asarray(force),
        "dbg_t": np.asarray(dbg_t, dtype=np.int64),
        "xi": np.asarray(xi),
        "applied": np.asarray(applied),
    }


def paper_plots(
    path: str | Path,
    out_dir: str | Path,
    *,
    node: int | None = None,
    alpha: float | None = None,
    zoom: float | None = None,
    progress: bool | None = None,
    warn: Any = None,
) -> list[Path]:
    """Phase portrait (x1, x2) with the switching curve and a zoom near the origin, the
    time series x1, 0.1 x2, u, xi (the paper's Fig. 3-5 layout), the run over the
    time-optimal parabola (Fig. 1) and the zoomed steady-state x1(t) from a recorded run."""
    from otsm_rt import config, laws

    run = load_run(path, node, progress=progress, warn=warn)
    cfg = run["config"] or config.controller_config_from_dict({"axis": {"node_id": run["node"]}})
    law_cfg = cfg.law
    if alpha is not None:
        import dataclasses

        law_cfg = dataclasses.replace(cfg.law, kind="otsm", alpha=alpha)
    law = laws.make_law(law_cfg, cfg.mass, cfg.force_bound)
    sp_x = np.where(np.isnan(run["sp_position"]), cfg.setpoint.position, run["sp_position"])
    sp_v = np.where(np.isnan(run["sp_velocity"]), cfg.setpoint.velocity, run["sp_velocity"])
    x1 = run["position"] - sp_x
    x2 = run["velocity"] - sp_v
    t0 = int(run["enc_t"][0])
    t = (run["enc_t"] - t0) / NS

    plt = _mpl()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    label = law.describe()
    src = "config" if run["config"] is not None else "defaults"
    title_tail = f"axis{run['node']}, {label}, m = {cfg.mass:g}, U = {cfg.force_bound:g} ({src})"

    # --- phase portrait + zoom
    fig, (ax, az) = plt.subplots(1, 2, figsize=(11, 4.6), dpi=110)
    y_lo, y_hi = _lims(np.concatenate([x2, [0.0]]), 0.08)
    x2c = np.linspace(y_lo, y_hi, 801)
    curve = law.curve_x1(x2c)
    ax.plot(x1, x2, color="#204a87", lw=1.0, label="trajectory")
    ax.plot(curve, x2c, color="#cc0000", lw=1.0, ls="--", label="switching curve s = 0")
    ax.plot(x1[:1], x2[:1], "o", color="#204a87", ms=4)
    ax.set_xlim(*_lims(np.concatenate([x1, [0.0]]), 0.08))
    ax.set_ylim(y_lo, y_hi)
    ax.set_xlabel("x1 (position error)")
    ax.set_ylabel("x2 (velocity)")
    ax.set_title("(a) phase portrait")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if zoom is None:
        # where the run ends up (its last 20 %), but never more than a tenth of its extent:
        # a run that did not converge still gets a real zoom on the origin
        tail = slice(int(0.8 * x1.size), None)
        span = float(np.max(np.abs(x1))) if x1.size else 1.0
        zoom = min(float(np.max(np.abs(x1[tail]))) * 1.5 if x1.size else 1.0, 0.1 * span)
        zoom = max(zoom, 1e-6)
    zx = zoom
    near = (np.abs(x1) <= zx)
    zv = float(np.max(np.abs(x2[near]))) * 1.2 if np.any(near) else zx
    zv = max(zv, 1e-9)
    x2z = np.linspace(-zv, zv, 801)
    az.plot(x1, x2, color="#204a87", lw=0.8, marker=".", ms=1.5)
    az.plot(law.curve_x1(x2z), x2z, color="#cc0000", lw=1.0, ls="--")
    az.set_xlim(-zx, zx)
    az.set_ylim(-zv, zv)
    az.set_xlabel("x1")
    az.set_ylabel("x2")
    az.set_title("(b) zoom near the origin")
    az.grid(True, alpha=0.3)
    az.ticklabel_format(style="sci", scilimits=(-3, 3))
    fig.suptitle(title_tail, fontsize=9)
    fig.tight_layout()
    p1 = out / "phase_portrait.png"
    fig.savefig(p1)
    plt.close(fig)

    # --- time series
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), dpi=110, sharex=True)
    a1.plot(t, x1, color="#204a87", lw=1.0, label="x1")
    a1.plot(t, 0.1 * x2, color="#4e9a06", lw=1.0, label="0.1 x2")
    if run["xi"].size:
        a1.plot((run["dbg_t"] - t0) / NS, run["xi"], color="#ce5c00", lw=0.8, alpha=0.8,
                label="xi (perturbation)")
    a1.axhline(0.0, color="k", lw=0.5)
    a1.set_ylabel("state")
    a1.legend(loc="best", fontsize=8)
    a1.grid(True, alpha=0.3)
    a1.set_title(f"states and perturbation -- {title_tail}", fontsize=9)
    if run["applied"].size:
        a2.step((run["dbg_t"] - t0) / NS, run["applied"], where="post", color="#5c3566",
                lw=0.8, label="u applied (emulator)")
    if run["force"].size:
        a2.step((run["cmd_t"] - t0) / NS, run["force"], where="post", color="#729fcf",
                lw=0.6, alpha=0.7, label="u commanded")
    if run["xi"].size:
        a2.plot((run["dbg_t"] - t0) / NS, run["xi"], color="#ce5c00", lw=0.8, alpha=0.8,
                label="xi")
    a2.axhline(cfg.force_bound, color="#cc0000", lw=0.5, ls=":")
    a2.axhline(-cfg.force_bound, color="#cc0000", lw=0.5, ls=":")
    a2.set_ylabel("force")
    a2.set_xlabel("time [s]")
    a2.legend(loc="best", fontsize=8)
    a2.grid(True, alpha=0.3)
    fig.tight_layout()
    p2 = out / "time_series.png"
    fig.savefig(p2)
    plt.close(fig)
    from otsm_tools.trace.figures import extra_paper_figures

    return [p1, p2, *extra_paper_figures(t, x1, x2, cfg, out)]


def _lims(v: np.ndarray, margin: float) -> tuple[float, float]:
    lo, hi = float(np.min(v)), float(np.max(v))
    span = max(hi - lo, 1e-9)
    return lo - margin * span, hi + margin * span

"""Figures from a trace: report histograms, and the paper's figure (drawn by otsm_tools.sim.plots).

matplotlib (Agg) is imported inside the functions only: the recorder and the report's text and
JSON paths never load it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from otsm_rt.codec import MsgType
from otsm_tools.trace.frames import Gate, iter_raw, recorded_config
from otsm_tools.trace.reference import ReferenceFollower
from otsm_tools.trace.source import open_trace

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
             warn: Any = None, config: Any = None) -> dict[str, Any]:
    """Time series of one axis from a trace (also used by ``otsm-bench``).

    Keys: ``node``, ``config`` (the ControllerConfig followed: *config*, else the one recorded
    in the trace, else None for the defaults), ``metadata``, ``truncated``,
    ``enc_t``/``position``/``velocity``/``x_ref``/``v_ref`` (per Encoder frame; the reference
    as :class:`~otsm_tools.trace.reference.ReferenceFollower` rebuilds it from the frames, the
    same values the recorder derives x1 from; :func:`axis_errors` gives x1, x2),
    ``cmd_t``/``force``, ``dbg_t``/``xi``/``applied``. Times are receive times in ns since the
    epoch; frames a receiver would drop (decode or sequence rejects) are left out.
    """
    reader = open_trace(path, progress=progress, warn=warn)
    gate = Gate()
    # The reference needs the config, whose metadata may come anywhere in the file: keep the
    # frames that move it, in order, and follow them after the pass.
    frames: list[tuple[int, int, Any, bool]] = []
    chosen = node
    for t_ns, msg in iter_raw(reader):
        frame, reason, _, _ = gate.judge(msg)
        if frame is None:
            continue
        n = msg.arbitration_id >> 5
        mt = frame.msg_type
        if reason is not None and mt != MsgType.FORCE_COMMAND:
            continue  # a receiver drops it; a command the gate drops still tells the state
        if chosen is None and mt == MsgType.ENCODER:
            chosen = n
        if mt in _RUN_TYPES:
            frames.append((n, t_ns, frame, reason is None))
    if chosen is None:
        raise ValueError(f"{path}: no Encoder frames in the trace: nothing to plot")
    cfg = config if config is not None else _controller_cfg(reader.metadata, chosen)
    follow = ReferenceFollower.from_config(cfg if cfg is not None else _default_cfg(chosen))
    enc_t, pos, vel, x_ref, v_ref = [], [], [], [], []
    cmd_t, force = [], []
    dbg_t, xi, applied = [], [], []
    for n, t_ns, frame, accepted in frames:
        if n != chosen:
            continue
        mt = frame.msg_type
        if mt == MsgType.ENCODER:
            enc_t.append(t_ns)
            pos.append(frame.position)
            vel.append(frame.velocity)
            x_ref.append(follow.at(t_ns))
            v_ref.append(follow.reference.velocity)
            follow.encoder(frame.counter, t_ns)
        elif mt == MsgType.FORCE_COMMAND:
            follow.command(frame.answers, frame.safe, t_ns, paired=accepted)
            if accepted:
                cmd_t.append(t_ns)
                force.append(frame.force)
        elif mt == MsgType.SETPOINT:
            follow.setpoint(frame.position, frame.velocity, t_ns)
        else:
            dbg_t.append(t_ns)
            xi.append(frame.xi)
            applied.append(frame.applied_force)
    return {
        "node": chosen,
        "config": cfg,
        "metadata": reader.metadata,
        "truncated": reader.status.truncated,
        "enc_t": np.asarray(enc_t, dtype=np.int64),
        "position": np.asarray(pos),
        "velocity": np.asarray(vel),
        "x_ref": np.asarray(x_ref),
        "v_ref": np.asarray(v_ref),
        "cmd_t": np.asarray(cmd_t, dtype=np.int64),
        "force": np.asarray(force),
        "dbg_t": np.asarray(dbg_t, dtype=np.int64),
        "xi": np.asarray(xi),
        "applied": np.asarray(applied),
    }


_RUN_TYPES = frozenset((MsgType.ENCODER, MsgType.SETPOINT, MsgType.FORCE_COMMAND,
                        MsgType.EMULATOR_DEBUG))


def _default_cfg(node: int) -> Any:
    from otsm_rt import config

    return config.controller_config_from_dict({"axis": {"node_id": node}})


def axis_errors(run: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """``(x1, x2)`` per Encoder frame of a :func:`load_run` result: the state minus the
    reference the controller followed."""
    return (np.asarray(run["position"]) - np.asarray(run["x_ref"]),
            np.asarray(run["velocity"]) - np.asarray(run["v_ref"]))


def paper_plots(
    path: str | Path,
    out_dir: str | Path,
    *,
    node: int | None = None,
    alpha: float | None = None,
    zoom: float | None = None,
    progress: bool | None = None,
    warn: Any = None,
    config: Any = None,
) -> list[Path]:
    """The paper's figures from a recorded run, drawn as `otsm-sim --plot` draws them
    (:mod:`otsm_tools.sim.plots`): the phase portrait with the switching curve and a zoom near
    the origin, the time series x1, 0.1 x2, xi, u (Figs. 3-5, as two files), the run over the
    time-optimal parabola (Fig. 1) and the zoomed steady-state x1(t)."""
    from otsm_rt import laws
    from otsm_tools.sim import plots
    from otsm_tools.trace.figures import extra_paper_figures

    run = load_run(path, node, progress=progress, warn=warn, config=config)
    cfg = run["config"] or _default_cfg(run["node"])
    law_cfg = cfg.law
    if alpha is not None:
        import dataclasses

        law_cfg = dataclasses.replace(cfg.law, kind="otsm", alpha=alpha)
    law = laws.make_law(law_cfg, cfg.mass, cfg.force_bound)
    x1, x2 = axis_errors(run)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    src = "config" if run["config"] is not None else "defaults"
    title = (f"axis{run['node']}, {law.describe()}, m = {cfg.mass:g}, U = {cfg.force_bound:g} "
             f"({src})")
    view = run_view(run, x1, x2, name=f"{Path(path).name}, axis{run['node']}")
    return [plots.plot_scenario(view, law, out / "phase_portrait.png", panels="phase",
                                title=title, zoom=zoom),
            plots.plot_scenario(view, law, out / "time_series.png", panels="time", title=title),
            *extra_paper_figures(view.t, x1, x2, cfg, out)]


def run_view(run: dict[str, Any], x1: np.ndarray, x2: np.ndarray, name: str) -> Any:
    """A :func:`load_run` result as the paper figure's :class:`~otsm_tools.sim.plots.RunView`:
    per Encoder frame, the commanded force and the emulator's xi held from their last frame
    (xi NaN without EmulatorDebug frames, e.g. on a real axis)."""
    from otsm_tools.sim import plots

    enc_t = np.asarray(run["enc_t"], dtype=np.int64)
    t0 = int(enc_t[0])

    def held(t_ns: np.ndarray, values: np.ndarray, before: float) -> np.ndarray:
        if not len(values):
            return np.full(enc_t.shape, np.nan)
        i = np.searchsorted(np.asarray(t_ns, dtype=np.int64), enc_t, side="right") - 1
        return np.where(i >= 0, np.asarray(values, dtype=float)[np.maximum(i, 0)], before)

    return plots.RunView(t=(enc_t - t0) / NS, x1=x1, x2=x2,
                         u=held(run["cmd_t"], run["force"], 0.0),
                         xi=held(run["dbg_t"], run["xi"], np.nan), scenario=name)

"""Figures in the style of the paper (phase portraits with the switching curve, time series).

matplotlib is imported inside the functions only (the daemon never imports this module), and
only its object-oriented API is used (``Figure`` + Agg canvas): no pyplot, no global backend
switch, safe in a headless CI job.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["PANELS", "RunView", "plot_alpha_phase", "plot_scenario", "plot_steady_state",
           "plot_sweep", "plot_time_optimal", "time_optimal_arcs"]

_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _curve(ax: Any, law: Any, x2_lim: float, **kw: Any) -> None:
    x2 = np.linspace(-x2_lim, x2_lim, 801)
    ax.plot(law.curve_x1(x2), x2, **kw)


def _pad(lo: float, hi: float, frac: float = 0.08) -> tuple[float, float]:
    span = hi - lo
    if not span > 0.0:
        span = max(abs(hi), 1e-9)
    return lo - frac * span, hi + frac * span


def _save(fig: Any, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p)
    return p


def plot_alpha_phase(results: Sequence[Any], laws: Sequence[Any], path: str | Path) -> Path:
    """Fig. 2 of the paper: trajectories from the same start for several alpha, each with its
    switching curve s = 0 (dashed, same colour)."""
    fig = _figure(7.0, 5.0)
    ax = fig.add_subplot()
    x1_all = np.concatenate([r.x1 for r in results])
    x2_all = np.concatenate([r.x2 for r in results])
    vmax = float(np.nanmax(np.abs(x2_all))) * 1.15
    for i, (r, law) in enumerate(zip(results, laws, strict=True)):
        col = _COLORS[i % len(_COLORS)]
        label = f"alpha = {r.alpha:g}" if r.alpha is not None else r.law
        _curve(ax, law, vmax, color=col, lw=0.9, ls="--")
        ax.plot(r.x1, r.x2, color=col, lw=1.6, label=label)
    ax.plot([results[0].x1[0]], [results[0].x2[0]], "ko", ms=4)
    ax.plot([0.0], [0.0], "k+", ms=10)
    ax.set_xlim(*_pad(float(np.nanmin(x1_all)), float(np.nanmax(x1_all))))
    ax.set_ylim(-vmax, vmax)
    ax.axhline(0.0, color="0.6", lw=0.5)
    ax.axvline(0.0, color="0.6", lw=0.5)
    ax.set_xlabel("$x_1$ (position error)")
    ax.set_ylabel("$x_2$ (velocity)")
    r0 = results[0]
    ax.set_title(
        "OTSM trajectories and their switching curves s = 0 (dashed)\n"
        f"m = {r0.mass:g}, U = {r0.force_bound:g}, dt = {r0.dt * 1e3:g} ms, no perturbation",
        fontsize=10,
    )
    ax.legend(loc="upper right")
    ax.grid(True, lw=0.3)
    return _save(fig, path)


PANELS = ("all", "phase", "time")


@dataclass(frozen=True)
class RunView:
    """What the paper's figures need of one run, from the simulator or from a trace.

    ``t`` (s) and ``x1``, ``x2`` (the error against the reference) per sample; ``u`` the control
    and ``xi`` the perturbation held at those samples (NaN where unknown: a trace of a real axis
    has no ``xi``). A :class:`otsm_tools.sim.engine.SimResult` has these attributes too.
    """

    t: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    u: np.ndarray
    xi: np.ndarray
    scenario: str


def _zoom_limits(r: Any, zoom: float | None = None) -> tuple[float, float, float, float]:
    """Limits of the zoom: ``|x1| <= zoom`` when given, else the last 30 % of the run (the
    residual limit cycle); the x2 range is what the run reaches inside that x1 window."""
    if zoom is not None:
        a = max(float(zoom), 1e-12)
        near = np.abs(r.x1) <= a
        b = float(np.nanmax(np.abs(r.x2[near]))) * 1.2 if np.any(near) else a
        b = max(b, 1e-12)
        return -a, a, -b, b
    k0 = min(int(0.7 * len(r.t)), len(r.t) - 2)
    x1 = r.x1[k0:]
    x2 = r.x2[k0:]
    a = float(np.nanmax(np.abs(x1))) if x1.size else 1e-6
    b = float(np.nanmax(np.abs(x2))) if x2.size else 1e-6
    a = max(a, 1e-12) * 1.3
    b = max(b, 1e-12) * 1.3
    return -a, a, -b, b


def _phase_panel(fig: Any, spec: Any, r: Any, law: Any, settle_index: int | None, title: str,
                 zoom: float | None) -> None:
    ax = fig.add_subplot(spec)
    vmax = float(np.nanmax(np.abs(r.x2))) * 1.15 or 1.0
    _curve(ax, law, vmax, color="0.35", lw=0.9, ls="--", label="switching curve s = 0")
    ax.plot(r.x1, r.x2, color=_COLORS[0], lw=1.3, label="trajectory")
    ax.plot([r.x1[0]], [r.x2[0]], "ko", ms=4)
    ax.set_ylim(-vmax, vmax)
    ax.set_xlim(*_pad(float(min(np.nanmin(r.x1), 0.0)), float(max(np.nanmax(r.x1), 0.0))))
    ax.axhline(0.0, color="0.6", lw=0.5)
    ax.axvline(0.0, color="0.6", lw=0.5)
    ax.set_xlabel("$x_1$")
    ax.set_ylabel("$x_2$")
    head = f"(a) phase portrait, {r.scenario}"
    ax.set_title("\n".join([head, *textwrap.wrap(title, 90)]) if title else head, fontsize=10)
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper right", fontsize=8)
    # zoom on the origin (lower left: the quadrant the curve does not cross)
    z1a, z1b, z2a, z2b = _zoom_limits(r, zoom)
    ins = ax.inset_axes((0.06, 0.06, 0.38, 0.38))
    k0 = settle_index if settle_index is not None else 0
    k0 = max(0, k0 - 50)
    _curve(ins, law, max(abs(z2a), abs(z2b)) * 1.2, color="0.35", lw=0.8, ls="--")
    ins.plot(r.x1[k0:], r.x2[k0:], color=_COLORS[0], lw=0.7, marker=".", ms=2)
    ins.set_xlim(z1a, z1b)
    ins.set_ylim(z2a, z2b)
    ins.axhline(0.0, color="0.6", lw=0.4)
    ins.axvline(0.0, color="0.6", lw=0.4)
    ins.tick_params(labelsize=6)
    ins.ticklabel_format(style="sci", scilimits=(-2, 2))
    ins.xaxis.get_offset_text().set_fontsize(6)
    ins.yaxis.get_offset_text().set_fontsize(6)
    what = f"|x1| <= {zoom:g}" if zoom is not None else "last 30 % of the run"
    ins.set_title(f"zoom on the origin ({what})", fontsize=7, loc="right")
    ins.grid(True, lw=0.2)


def _time_panels(fig: Any, spec_b: Any, spec_c: Any, r: Any, settle_index: int | None,
                 title: str) -> None:
    ax2 = fig.add_subplot(spec_b)
    ax2.plot(r.t, r.x1, color=_COLORS[0], lw=1.3, label="$x_1$")
    ax2.plot(r.t, 0.1 * r.x2, color=_COLORS[1], lw=1.0, label=r"$0.1\,x_2$")
    if np.any(np.isfinite(r.xi)):
        ax2.plot(r.t, r.xi, color=_COLORS[2], lw=0.9, alpha=0.85, label=r"$\xi$")
    ax2.axhline(0.0, color="0.6", lw=0.5)
    ax2.set_ylabel("state, perturbation")
    head = r"(b) $x_1$, down-scaled $x_2$ and perturbation $\xi$"
    ax2.set_title(f"{head}\n{title}" if title else head, fontsize=10)
    ax2.legend(loc="lower right", fontsize=8, ncol=3)
    ax2.grid(True, lw=0.3)
    ax3 = fig.add_subplot(spec_c, sharex=ax2)
    ax3.step(r.t, r.u, where="post", color="0.2", lw=0.6)
    u_max = float(np.nanmax(np.abs(r.u))) or 1.0
    ax3.set_ylim(-1.25 * u_max, 1.25 * u_max)
    ax3.set_ylabel("u")
    ax3.set_xlabel("t (s)")
    ax3.set_title("(c) control u = -U sign(s)")
    ax3.grid(True, lw=0.3)
    if settle_index is not None:
        ts = float(r.t[min(settle_index, len(r.t) - 1)])
        for a in (ax2, ax3):
            a.axvline(ts, color="0.4", lw=0.8, ls=":")
        ax2.annotate(f"settled {ts:.3f} s", (ts, 0.0), xytext=(4, 8),
                     textcoords="offset points", fontsize=7, color="0.3")


def plot_scenario(
    r: Any, law: Any, path: str | Path, *, settle_index: int | None = None, title: str = "",
    panels: str = "all", zoom: float | None = None,
) -> Path:
    """THE paper figure (Figs. 3-5) of one run, simulated or recorded: (a) phase portrait with
    the switching curve and a zoom on the origin, (b) x1, 0.1*x2 and xi over time, (c) the
    control u. ``panels="phase"`` draws (a) alone, ``"time"`` (b) and (c): `otsm-trace plot`
    writes them as two files, `otsm-sim --plot` as one."""
    if panels not in PANELS:
        raise ValueError(f"panels must be one of {', '.join(PANELS)}, got {panels!r}")
    if panels == "phase":
        fig = _figure(7.5, 5.2)
        _phase_panel(fig, fig.add_gridspec(1, 1)[0], r, law, settle_index, title, zoom)
    elif panels == "time":
        fig = _figure(7.5, 5.5)
        gs = fig.add_gridspec(2, 1, height_ratios=(1.0, 0.45))
        _time_panels(fig, gs[0], gs[1], r, settle_index, title)
    else:
        fig = _figure(7.5, 9.5)
        gs = fig.add_gridspec(3, 1, height_ratios=(1.25, 1.0, 0.45))
        _phase_panel(fig, gs[0], r, law, settle_index, title, zoom)
        _time_panels(fig, gs[1], gs[2], r, settle_index, "")
    return _save(fig, path)


def plot_sweep(
    values: np.ndarray,
    name: str,
    rows: Sequence[dict[str, Any]],
    path: str | Path,
    trajectories: Sequence[tuple[float, np.ndarray, np.ndarray]] = (),
) -> Path:
    """A sweep: settling time relative to the time-optimal bound (when defined) and switches
    against the swept value; plus phase portraits of (a subset of) the trajectories."""
    fig = _figure(7.5, 8.5 if trajectories else 5.0)
    n_rows = 2 if trajectories else 1
    gs = fig.add_gridspec(n_rows, 1)
    ax = fig.add_subplot(gs[0])
    settle = np.array([np.nan if r["settling_time_s"] is None else r["settling_time_s"]
                       for r in rows])
    t_opt = np.array([np.nan if r["time_optimal_s"] is None else r["time_optimal_s"]
                      for r in rows])
    ax.plot(values, settle, "o-", ms=3, color=_COLORS[0], label="settling time")
    if np.any(np.isfinite(t_opt)):
        ax.plot(values, t_opt, "--", color="0.3", label=r"time-optimal $2\sqrt{m|x_1(0)|/U}$")
    ax.set_xlabel(name)
    ax.set_ylabel("t (s)")
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper left", fontsize=8)
    axr = ax.twinx()
    axr.plot(values, [r["switches"] for r in rows], "s:", ms=2, color=_COLORS[1], lw=0.8)
    axr.set_ylabel("switches of u", color=_COLORS[1])
    ax.set_title(f"sweep over {name}: settling time (tol) and switching")
    if trajectories:
        from matplotlib import colormaps

        cmap = colormaps["viridis"]
        axp = fig.add_subplot(gs[1])
        k = max(len(trajectories) - 1, 1)
        for i, (val, x1, x2) in enumerate(trajectories):
            axp.plot(x1, x2, lw=0.9, color=cmap(0.9 * i / k),
                     label=f"{name} = {val:g}" if len(trajectories) <= 8 else None)
        axp.axhline(0.0, color="0.6", lw=0.5)
        axp.axvline(0.0, color="0.6", lw=0.5)
        axp.set_xlabel("$x_1$")
        axp.set_ylabel("$x_2$")
        axp.set_title("phase portraits")
        axp.grid(True, lw=0.3)
        if len(trajectories) <= 8:
            axp.legend(fontsize=7, loc="upper right")
    return _save(fig, path)


def time_optimal_arcs(mass: float, force_bound: float, x1_0: float,
                      n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The time-optimal trajectory from ``(x1_0, 0)`` to the origin, exactly: full force
    towards the origin along ``x1 = x1_0 + sign*m/(2U) x2^2`` up to the switching curve, then
    the decelerating arc ``x1 = -m/(2U) x2|x2|`` (eq. (6) of the paper) into the origin.
    Returns ``(x1_acc, x2_acc, x1_dec, x2_dec)``."""
    c = mass / (2.0 * force_bound)
    sgn = -1.0 if x1_0 > 0 else 1.0  # the direction of motion
    v_s = math.sqrt(abs(x1_0) / (2.0 * c))  # |x2| where the arcs meet (x1 = x1_0 / 2)
    x2_acc = sgn * np.linspace(0.0, v_s, n)
    x1_acc = x1_0 + sgn * c * x2_acc**2
    x2_dec = sgn * np.linspace(v_s, 0.0, n)
    x1_dec = -c * x2_dec * np.abs(x2_dec)
    return x1_acc, x2_acc, x1_dec, x2_dec


def plot_time_optimal(mass: float, force_bound: float, path: str | Path, *,
                      x1_0: float = -1.0, trajectory: tuple[Any, Any, str] | None = None,
                      ) -> Path:
    """Fig. 1 of the paper: the time-optimal switching curve ``x1 = -m/(2U) x2|x2|`` (both
    branches), the decelerating parabola after the one switch, and the accelerating arc that
    leads onto it from ``(x1_0, 0)``; ``trajectory`` = ``(x1, x2, label)`` overlays a run."""
    fig = _figure(7.0, 5.0)
    ax = fig.add_subplot()
    x1a, x2a, x1d, x2d = time_optimal_arcs(mass, force_bound, x1_0)
    vmax = float(np.max(np.abs(x2a))) * 1.25
    if trajectory is not None:
        vmax = max(vmax, float(np.nanmax(np.abs(trajectory[1]))) * 1.1)
    x2c = np.linspace(-vmax, vmax, 801)
    c = mass / (2.0 * force_bound)
    ax.plot(-c * x2c * np.abs(x2c), x2c, color="0.35", lw=0.9, ls="--",
            label="switching curve x1 = -m/(2U) x2|x2|")
    ax.plot(x1a, x2a, color=_COLORS[0], lw=1.6, label="full force towards the origin")
    ax.plot(x1d, x2d, color=_COLORS[1], lw=2.2,
            label="decelerating parabola $u = -U$ sign$(x_2)$")
    ax.plot([x1a[-1]], [x2a[-1]], "o", color=_COLORS[1], ms=5, label="the one switch")
    if trajectory is not None:
        ax.plot(trajectory[0], trajectory[1], color=_COLORS[2], lw=0.9, alpha=0.9,
                label=trajectory[2])
    ax.plot([x1_0], [0.0], "ko", ms=4)
    ax.plot([0.0], [0.0], "k+", ms=10)
    mid = len(x1d) // 2
    ax.annotate("", xy=(x1d[mid + 5], x2d[mid + 5]), xytext=(x1d[mid], x2d[mid]),
                arrowprops={"arrowstyle": "->", "color": _COLORS[1], "lw": 1.5})
    lo = min(x1_0, float(np.min(x1d)), 0.0)
    hi = max(x1_0, float(np.max(x1d)), 0.0)
    ax.set_xlim(*_pad(lo, hi))
    ax.set_ylim(-vmax, vmax)
    ax.axhline(0.0, color="0.6", lw=0.5)
    ax.axvline(0.0, color="0.6", lw=0.5)
    ax.set_xlabel("$x_1$")
    ax.set_ylabel("$x_2$")
    t_opt = 2.0 * math.sqrt(mass * abs(x1_0) / force_bound)
    ax.set_title("Decelerating trajectory of time-optimal control (Fig. 1)\n"
                 f"m = {mass:g}, U = {force_bound:g}, from ({x1_0:g}, 0): "
                 f"t_opt = {t_opt:.3f} s", fontsize=10)
    ax.legend(loc="best", fontsize=7)
    ax.grid(True, lw=0.3)
    return _save(fig, path)


def plot_steady_state(t: Any, x1: Any, path: str | Path, *, settle_index: int | None = None,
                      title: str = "") -> Path:
    """The zoomed steady-state output error x1(t) after settling (the zoom of Fig. 4): the
    limit cycle at the sampling limit, on its own scale.  Without a settling index, the last
    30 % of the run."""
    t = np.asarray(t, dtype=float)
    x1 = np.asarray(x1, dtype=float)
    k0 = settle_index if settle_index is not None and settle_index < t.size - 1 else None
    if k0 is None:
        k0 = min(int(0.7 * t.size), max(t.size - 2, 0))
    # the scale of the residual: the second half after settling; show from where |x1| enters
    # three times that band (the end of the approach) to the end
    tail = np.abs(x1[k0 + (t.size - k0) // 2:])
    amp = float(np.nanmax(tail)) if tail.size else 0.0
    inside = np.flatnonzero(np.abs(x1[k0:]) <= 3.0 * amp) if amp > 0.0 else np.zeros(0, int)
    if inside.size:
        k0 += int(inside[0])
    fig = _figure(7.5, 3.6)
    ax = fig.add_subplot()
    ax.plot(t[k0:], x1[k0:], color=_COLORS[0], lw=0.8, marker=".", ms=2)
    ax.axhline(0.0, color="0.6", lw=0.5)
    if amp > 0.0:
        ax.set_ylim(-3.3 * amp, 3.3 * amp)
    ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("$x_1$")
    head = f"steady-state output error, zoomed: |x1| <= {amp:.2e} at the end"
    ax.set_title(f"{head}\n{title}" if title else head, fontsize=9)
    ax.grid(True, lw=0.3)
    return _save(fig, path)


def settle_index_of(settling_time_s: float | None, dt: float) -> int | None:
    """Sample index of a settling time (None stays None)."""
    if settling_time_s is None or not math.isfinite(settling_time_s):
        return None
    return int(round(settling_time_s / dt))

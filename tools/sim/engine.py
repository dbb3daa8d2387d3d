"""Offline closed-loop simulation of a :class:`~otsm_rt.config.Scenario`.

:func:`simulate` is a per-tick Python loop over *exactly* the objects the daemon and the
emulator run: :func:`otsm_rt.laws.make_law` (the scalar hot path), :class:`RegimeTracker`,
:class:`plant_emulator.plant.Plant`, :func:`plant_emulator.perturbations.build_perturbation`
and :class:`plant_emulator.encoder.Encoder`.  One tick ``k`` (``t = k*dt``, ``dt`` = the
plant's period, since the controller is event-driven on the plant's ENCODER frames):

1. the encoder samples the true state ``(x, v)``;
2. the controller shifts by the set point, ``x1 = x_m - x_ref(t)``, ``x2 = v_m - v_ref``
   (:class:`otsm_rt.reference.Reference`, ACTIVE from t = 0: ``x_ref(t) = position +
   velocity*t``, a velocity set point is a ramp), and computes
   ``(u, s)``; the regime tracker is updated;
3. the perturbation gives ``xi`` for the tick; the plant integrates ``u`` (clamped to the
   plant's bound) and ``xi``, both held over the tick.

The command computed from sample k acts on tick k (no transport delay: the ideal
sampled-data loop of the paper; the bus latency is what ``otsm-bench`` measures).

:func:`simulate_batch` runs N trajectories (an alpha sweep and/or a set of initial states) with
the same semantics: bit-identical plant and law arithmetic, the same perturbation realisation
for every trajectory (Dahl friction state per trajectory), and :class:`RegimeTrackerBatch`'s
classification.  It has two backends with the same results: a compiled kernel
(:mod:`otsm_tools.sim.kernels`, numba, the ``fast`` extra) and the numpy loop it falls back to.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from otsm_rt.laws import BangBangLaw, Law, OtsmLaw, make_law
from otsm_rt.reference import Reference
from otsm_rt.regime import DEFAULT_REGIME_WINDOW, Regime, RegimeTracker, RegimeTrackerBatch
from plant_emulator.encoder import Encoder
from plant_emulator.perturbations import (
    Constant,
    DahlFrictionBatch,
    Harmonic,
    RandomBinary,
    build_perturbation,
)
from plant_emulator.plant import Plant, PlantBatch, clamp_force

__all__ = [
    "SimResult",
    "BatchResult",
    "simulate",
    "simulate_batch",
    "metrics",
    "batch_metrics",
    "settling_time",
    "count_switches",
    "dominant_regime",
    "time_optimal",
    "METRIC_KEYS",
]

METRIC_KEYS = (
    "scenario",
    "law",
    "alpha",
    "settling_time_s",
    "time_optimal_s",
    "settling_ratio",
    "switches",
    "max_abs_u",
    "final_abs_x1",
    "regime",
)


@dataclass
class SimResult:
    """One trajectory; every array has one entry per sample ``k = 0..steps`` (``t = k*dt``).

    ``x1, x2`` are the *true* errors, ``x1_meas, x2_meas`` what the controller saw; ``u`` is
    the commanded force (sample k's command acts over [t_k, t_k+1)), ``u_applied`` after the
    plant's clamp, ``xi`` the perturbation over that tick, ``regime`` the tracker's
    instantaneous :class:`Regime` (None if the run did not track it).  (The last sample's
    command is computed but not applied.)
    """

    scenario: str
    law: str
    alpha: float | None
    dt: float
    mass: float
    force_bound: float
    t: np.ndarray
    x: np.ndarray
    v: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    x1_meas: np.ndarray
    x2_meas: np.ndarray
    s: np.ndarray
    u: np.ndarray
    u_applied: np.ndarray
    xi: np.ndarray
    regime: np.ndarray | None
    perturbation: str = ""

    @property
    def steps(self) -> int:
        return len(self.t) - 1


def _steps(scenario: Any, duration_s: float | None) -> tuple[float, int]:
    dt = float(scenario.plant.period_s)
    dur = float(scenario.duration_s if duration_s is None else duration_s)
    if not (math.isfinite(dur) and dur > 0.0):
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s!r}")
    return dt, max(1, int(round(dur / dt)))


def _alpha_of(law: Law) -> float | None:
    a = law.alpha
    return None if a is None or np.ndim(a) != 0 else float(a)


def simulate(
    scenario: Any,
    duration_s: float | None = None,
    *,
    regime: bool = True,
    regime_window: int = DEFAULT_REGIME_WINDOW,
) -> SimResult:
    """Run ``scenario`` (a :class:`otsm_rt.config.Scenario`) for ``duration_s`` (default: the
    scenario's) with the per-tick Python loop.  ``regime=False`` skips the regime tracker
    (``metrics()["regime"]`` is then None).  Raises ``ValueError`` on an invalid law."""
    c, p = scenario.controller, scenario.plant
    dt, n = _steps(scenario, duration_s)
    law = make_law(c.law, c.mass, c.force_bound)
    plant = Plant.from_config(p)
    pert = build_perturbation(p.perturbations, p.seed)
    enc = Encoder.from_config(p.encoder, p.seed)
    tracker = RegimeTracker(regime_window)
    ref = Reference(c.setpoint.position, c.setpoint.velocity)
    ref.run(0.0)  # the simulated axis is ACTIVE from t = 0: x_ref(t) = p + v*t
    x_ref_at, v_ref = ref.at, ref.velocity

    control = law.control
    update = tracker.update if regime else _no_regime
    measure = enc.measure
    pstep = pert.step
    plant_step = plant.step
    cols: list[list[float]] = [[] for _ in range(11)]
    tx, xx, vx, x1m_l, x2m_l, s_l, u_l, ua_l, xi_l, r_l, xr_l = (c_.append for c_ in cols)
    for k in range(n + 1):
        t = k * dt
        x = plant.x
        v = plant.v
        xm, vm = measure(x, v, dt)
        x_ref = x_ref_at(t)
        u, s = control(xm - x_ref, vm - v_ref)
        r = update(s, u)
        xi = pstep(t, x, v, dt)
        ua = plant_step(u, xi, dt) if k < n else clamp_force(u, plant.force_bound)
        tx(t)
        xx(x)
        vx(v)
        x1m_l(xm - x_ref)
        x2m_l(vm - v_ref)
        s_l(s)
        u_l(u)
        ua_l(ua)
        xi_l(xi)
        r_l(r)
        xr_l(x_ref)
    a = [np.asarray(c_, dtype=float) for c_ in cols]
    t_a, x_a, v_a, x1m, x2m, s_a, u_a, ua_a, xi_a, r_a, xr_a = a
    return SimResult(
        scenario=scenario.name,
        law=law.kind,
        alpha=_alpha_of(law),
        dt=dt,
        mass=p.mass,
        force_bound=p.force_bound,
        t=t_a,
        x=x_a,
        v=v_a,
        x1=x_a - xr_a,
        x2=v_a - v_ref,
        x1_meas=x1m,
        x2_meas=x2m,
        s=s_a,
        u=u_a,
        u_applied=ua_a,
        xi=xi_a,
        regime=r_a.astype(np.int8) if regime else None,
        perturbation=pert.name,
    )


def _no_regime(s: float, u: float) -> int:
    return 0


# --------------------------------------------------------------------------------------------
# metrics
# --------------------------------------------------------------------------------------------
def settling_time(t: np.ndarray, x1: np.ndarray, tol: float) -> float | None:
    """First time after which ``|x1| < tol`` for the rest of the run (None: never; NaN counts
    as outside)."""
    outside = np.flatnonzero(~(np.abs(x1) < tol))
    if outside.size == 0:
        return float(t[0])
    last = int(outside[-1])
    return None if last >= len(t) - 1 else float(t[last + 1])


def count_switches(u: np.ndarray) -> int:
    """Sign changes of ``u`` (zeros are skipped: +U, 0, -U is one switch)."""
    nz = np.sign(u[(u != 0.0) & ~np.isnan(u)])
    return int(np.count_nonzero(nz[1:] != nz[:-1]))


def dominant_regime(regime: np.ndarray | None, settle_index: int | None) -> str | None:
    """Most frequent regime from the first sample that reached s = 0 (the first SLIDING,
    TWISTING or TIME_OPTIMAL sample) up to the settling sample -- the convergence phase.
    After settling the loop sits in a ~U/m*dt^2 limit cycle at the sampling limit (sliding
    for alpha = 0.6, twisting for alpha = 0.3: see :mod:`otsm_rt.regime`), which says little
    about how the trajectory converged; if the run never settles, up to the end.  Never
    reached: "reaching".  Not tracked: None."""
    if regime is None:
        return None
    reg = np.asarray(regime)
    hit = np.flatnonzero(reg >= Regime.SLIDING)  # sliding, twisting or time-optimal
    if hit.size == 0:
        return "reaching" if np.any(reg == Regime.REACHING) else "unknown"
    start = int(hit[0])
    end = len(reg) if settle_index is None or settle_index <= start else settle_index
    counts = np.bincount(reg[start:end].astype(np.int64), minlength=len(Regime))
    return Regime(int(np.argmax(counts))).name.lower()


def time_optimal(mass: float, force_bound: float, x1_0: float, x2_0: float) -> float | None:
    """``2*sqrt(m*|x1(0)|/U)``: the bang-bang minimum time to the origin from rest (None if
    the start is not at rest, where the bound has another form)."""
    if x2_0 != 0.0:
        return None
    return 2.0 * math.sqrt(mass * abs(x1_0) / force_bound)


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _metrics_dict(
    scenario: str,
    law: str,
    alpha: float | None,
    settle: float | None,
    t_opt: float | None,
    switches: int,
    max_abs_u: float,
    final_abs_x1: float,
    regime: str | None,
) -> dict[str, Any]:
    ratio = settle / t_opt if settle is not None and t_opt else None
    return {
        "scenario": scenario,
        "law": law,
        "alpha": alpha,
        "settling_time_s": settle,
        "time_optimal_s": t_opt,
        "settling_ratio": ratio,
        "switches": int(switches),
        "max_abs_u": float(max_abs_u),
        "final_abs_x1": _finite_or_none(final_abs_x1),
        "regime": regime,
    }


def metrics(result: SimResult, tol: float = 1e-2) -> dict[str, Any]:
    """Summary of one run (keys :data:`METRIC_KEYS`); JSON-serialisable (None for n/a).

    ``settling_time_s``: first time after which the *true* |x1| stays below ``tol``;
    ``time_optimal_s``: ``2*sqrt(m*|x1(0)|/U)`` with the plant's m and U for a start at rest;
    ``switches``: sign changes of the commanded u; ``regime``: see :func:`dominant_regime`.
    """
    if not (tol > 0.0 and math.isfinite(tol)):
        raise ValueError(f"tol must be finite and > 0, got {tol!r}")
    settle = settling_time(result.t, result.x1, tol)
    settle_idx = None if settle is None else int(round(settle / result.dt))
    return _metrics_dict(
        result.scenario,
        result.law,
        result.alpha,
        settle,
        time_optimal(result.mass, result.force_bound, result.x1[0], result.x2[0]),
        count_switches(result.u),
        float(np.max(np.abs(result.u))),
        abs(float(result.x1[-1])),
        dominant_regime(result.regime, settle_idx),
    )


# --------------------------------------------------------------------------------------------
# batch
# --------------------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """N trajectories.  Streaming metrics (at ``tol``) are always there; the full arrays only
    with ``record=True`` (shape ``(N, steps + 1)``, same meaning as in :class:`SimResult`)."""

    scenario: str
    law: str
    dt: float
    steps: int
    tol: float
    mass: float
    force_bound: float
    alpha: np.ndarray | None
    x0: np.ndarray
    v0: np.ndarray
    x1_0: np.ndarray
    x2_0: np.ndarray
    last_outside: np.ndarray
    switches: np.ndarray
    max_abs_u: np.ndarray
    final_abs_x1: np.ndarray
    regime: np.ndarray | None
    perturbation: str = ""
    arrays: dict[str, np.ndarray] | None = None
    backend: str = "numpy"  # which loop ran: "numba" (the compiled kernel) or "numpy"

    @property
    def n(self) -> int:
        return int(self.x0.size)

    def settling_times(self) -> list[float | None]:
        out: list[float | None] = []
        for lo in self.last_outside.tolist():
            if lo < 0:
                out.append(0.0)
            elif lo >= self.steps:
                out.append(None)
            else:
                out.append((lo + 1) * self.dt)
        return out

    def trajectory(self, i: int) -> SimResult:
        """Row ``i`` as a :class:`SimResult` (needs ``record=True``)."""
        if self.arrays is None:
            raise ValueError("simulate_batch(..., record=False) kept no trajectories")
        a = {k: v[i].copy() for k, v in self.arrays.items()}
        return SimResult(
            scenario=self.scenario,
            law=self.law,
            alpha=None if self.alpha is None else float(self.alpha[i]),
            dt=self.dt,
            mass=self.mass,
            force_bound=self.force_bound,
            t=np.arange(self.steps + 1) * self.dt,
            regime=None if self.regime is None else self.regime[:, i].copy(),
            perturbation=self.perturbation,
            **a,
        )


def _as_1d(v: Any, name: str) -> np.ndarray:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D sequence")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


BACKENDS = ("auto", "numba", "numpy")
"""``simulate_batch(backend=...)``: ``numba`` is the compiled kernel (:mod:`.kernels`, the
``fast`` extra), ``numpy`` the vectorised loop it falls back to, ``auto`` the kernel where
numba is installed and the scenario is one it covers, else numpy."""

BACKEND_ENV = "OTSM_SIM_BACKEND"
"""Environment variable read when ``backend`` is not given (e.g. ``numpy`` to force the
fallback in a whole run); unset means ``auto``."""


def simulate_batch(
    scenario: Any,
    *,
    alphas: Any = None,
    x0: Any = None,
    v0: Any = None,
    duration_s: float | None = None,
    tol: float = 1e-2,
    record: bool = True,
    regime: bool = True,
    regime_window: int = DEFAULT_REGIME_WINDOW,
    backend: str | None = None,
) -> BatchResult:
    """Run N trajectories of ``scenario`` at once.

    ``alphas`` (OTSM only), ``x0`` and ``v0`` are 1-D sequences broadcast against each other
    (a scalar or length-1 value is shared); what is not given comes from the scenario.  The
    trajectories differ only in these; the perturbation realisation is the scenario's.
    ``record=False`` keeps only the streaming metrics and the regime series (one byte per
    trajectory and sample, 30 MB for 10,000 x 3,000), which is what a big sweep can afford;
    ``record=True`` adds ten float64 arrays of that shape.  ``regime=False`` skips the regime
    tracker when only settling figures are needed.  ``backend`` is one of :data:`BACKENDS`
    (default: :data:`BACKEND_ENV`, else ``auto``); both compute the same regimes, switches,
    settling times and bit-identical states (Dahl friction excepted: each calls its own
    ``exp``, within 1 ulp); :attr:`BatchResult.backend` says which one ran.
    """
    c, p = scenario.controller, scenario.plant
    dt, n_steps = _steps(scenario, duration_s)
    if not (tol > 0.0 and math.isfinite(tol)):
        raise ValueError(f"tol must be finite and > 0, got {tol!r}")
    parts = {
        "alpha": None if alphas is None else _as_1d(alphas, "alphas"),
        "x0": _as_1d(p.initial_position if x0 is None else x0, "x0"),
        "v0": _as_1d(p.initial_velocity if v0 is None else v0, "v0"),
    }
    sizes = {k: a.size for k, a in parts.items() if a is not None and a.size > 1}
    if len(set(sizes.values())) > 1:
        raise ValueError(f"batch sizes differ: {sizes}")
    n = max(sizes.values(), default=1)
    if parts["alpha"] is not None:
        if c.law.kind != "otsm":
            raise ValueError(
                f"an alpha sweep needs controller.law.kind = otsm, got {c.law.kind!r}"
            )
        alpha_arr = np.broadcast_to(parts["alpha"], (n,)).copy()
        law: Law = OtsmLaw(alpha_arr, c.mass, c.force_bound)
    else:
        law = make_law(c.law, c.mass, c.force_bound)
        a = _alpha_of(law)
        alpha_arr = None if a is None else np.full(n, a)
    x0_arr = np.broadcast_to(parts["x0"], (n,)).copy()
    v0_arr = np.broadcast_to(parts["v0"], (n,)).copy()

    run = _Run(
        law=law,
        plant=PlantBatch(p.mass, p.force_bound, x0_arr, v0_arr, p.integrator),
        pert=build_perturbation(p.perturbations, p.seed).batch(n),
        enc=Encoder.from_config(p.encoder, p.seed).batch(n),
        tracker=RegimeTrackerBatch(n, regime_window),
        ref=Reference(c.setpoint.position, c.setpoint.velocity),
        u_eff=min(law.force_bound, float(p.force_bound)),
        dt=dt,
        n_steps=n_steps,
        tol=float(tol),
        record=record,
        regime=regime,
    )
    run.ref.run(0.0)  # as in simulate()
    which = _backend(backend, run)
    out = _batch_kernel(run) if which == "numba" else _batch_numpy(run)
    x_ref_at, v_ref = run.ref.at, run.ref.velocity
    return BatchResult(
        scenario=scenario.name,
        law=law.kind,
        dt=dt,
        steps=n_steps,
        tol=float(tol),
        mass=p.mass,
        force_bound=p.force_bound,
        alpha=alpha_arr,
        x0=x0_arr,
        v0=v0_arr,
        x1_0=x0_arr - x_ref_at(0.0),
        x2_0=v0_arr - v_ref,
        last_outside=out.last_outside.astype(np.int64),
        switches=out.switches.astype(np.int64),
        max_abs_u=np.where(out.any_u, law.force_bound, 0.0),
        final_abs_x1=np.abs(run.plant.x - x_ref_at(n_steps * dt)),
        regime=out.regime,
        perturbation=run.pert.name,
        arrays=out.arrays,
        backend=which,
    )


@dataclass
class _Run:
    """One batch run's objects, shared by the two backends (the plant's state is the output)."""

    law: Law
    plant: PlantBatch
    pert: Any
    enc: Any
    tracker: RegimeTrackerBatch
    ref: Reference
    u_eff: float  # clamp(+-U_ctrl) == +-min(U_ctrl, U_plant)
    dt: float
    n_steps: int
    tol: float
    record: bool
    regime: bool


@dataclass
class _Out:
    last_outside: np.ndarray  # last sample with |x1| >= tol (NaN counts), -1: none
    switches: np.ndarray
    any_u: np.ndarray
    regime: np.ndarray | None
    arrays: dict[str, np.ndarray] | None


_RECORDED = ("x", "v", "x1", "x2", "x1_meas", "x2_meas", "s", "u", "u_applied", "xi")


def _batch_numpy(run: _Run) -> _Out:
    """The vectorised loop: one numpy pass per operation over the N trajectories per tick."""
    law, plant, pert, enc, tracker = run.law, run.plant, run.pert, run.enc, run.tracker
    n, n_steps, dt, tol = plant.n, run.n_steps, run.dt, run.tol
    ideal_enc = enc.ideal
    x_ref_at, v_ref = run.ref.at, run.ref.velocity

    # regime history (one byte per trajectory and sample); the other metrics stream
    hist = np.empty((n_steps + 1, n), dtype=np.int8) if run.regime else None
    u_last = np.zeros(n, dtype=np.int8)  # switch counting without the tracker
    t8 = np.empty(n, dtype=np.int8)
    swb = np.empty(n, dtype=bool)
    since_out = np.zeros(n, dtype=np.int32)
    ever_out = np.zeros(n, dtype=bool)
    switches = np.zeros(n, dtype=np.int64)
    sw16 = np.zeros(n, dtype=np.int16)
    any_u = np.zeros(n, dtype=bool)
    rec: dict[str, np.ndarray] | None = None
    if run.record:
        rec = {k: np.empty((n_steps + 1, n)) for k in _RECORDED}
    s = np.empty(n)
    scratch = np.empty(n)
    x1m_buf = np.empty(n)
    x2m_buf = np.empty(n)
    x1t_buf = np.empty(n)
    w = np.empty(n)  # U*sign(s) = -u
    sg = np.empty(n, dtype=np.int8)
    us = np.empty(n, dtype=np.int8)
    pos = np.empty(n, dtype=bool)
    neg = np.empty(n, dtype=bool)
    xi_full = np.empty(n)
    u_ctrl = law.force_bound
    u_eff = run.u_eff
    relay = law.kind != "bang_bang"  # u = -U sign(s) exactly (bang-bang differs on s = 0)
    signs = RegimeTrackerBatch.signs
    surface_into = law.surface_into
    update_signs = tracker.update_signs
    pert_step = pert.step
    x, v = plant.x, plant.v  # updated in place
    for k in range(n_steps + 1):
        t = k * dt
        if ideal_enc:
            xm, vm = x, v
        else:
            xm, vm = enc.measure(x, v, dt)
        x_ref = x_ref_at(t)
        x1m = xm if x_ref == 0.0 else np.subtract(xm, x_ref, out=x1m_buf)
        x2m = vm if v_ref == 0.0 else np.subtract(vm, v_ref, out=x2m_buf)
        # the law: u = -U sign(s), 0 on s = 0 (bang-bang: decelerates along the curve)
        surface_into(x1m, x2m, s, scratch)
        signs(s, pos, neg, sg)
        if not relay:
            np.negative(sg, out=us)
            on = s == 0.0
            if on.any():
                us[on] = law.sign_u_at_zero(x2m[on])
        if hist is not None:
            hist[k] = update_signs(s, sg) if relay else update_signs(s, sg, us)
            switched = tracker.switched
        else:  # u switches: sign(u)*last non-zero sign(u) < 0 (sign(u) = -sg for a relay)
            su = us if not relay else np.negative(sg, out=us)
            np.multiply(su, u_last, out=t8)
            switched = np.less(t8, 0, out=swb)
            np.equal(su, 0, out=neg)
            u_last *= neg.view(np.int8)
            u_last += su
        if not relay:
            np.negative(us, out=sg)  # sg := sign(-u), for w below and the record
        # w = U_eff*sign(-u) = -u_applied, exact (sg in {-1, 0, 1}); u + xi == xi - w bitwise
        w[...] = sg
        if u_eff != 1.0:
            w *= u_eff
        np.not_equal(sg, 0, out=pos)
        any_u |= pos
        sw16 += switched.view(np.int8)
        if k & 0x3FFF == 0x3FFF:  # flush the int16 switch counter long before it can wrap
            switches += sw16
            sw16[...] = 0
        xi = pert_step(t, x, v, dt)
        # samples since |x1| was last >= tol on the true error (NaN counts as outside)
        x1t = x if x_ref == 0.0 else np.subtract(x, x_ref, out=x1t_buf)
        np.abs(x1t, out=scratch)
        np.less(scratch, tol, out=neg)
        since_out += 1
        since_out *= neg
        np.logical_not(neg, out=neg)
        ever_out |= neg
        if rec is not None:
            rec["x"][k] = x
            rec["v"][k] = v
            rec["x1"][k] = x1t
            rec["x2"][k] = v - v_ref
            rec["x1_meas"][k] = x1m
            rec["x2_meas"][k] = x2m
            rec["s"][k] = s
            np.multiply(sg, -u_ctrl, out=rec["u"][k])
            np.negative(w, out=rec["u_applied"][k])
            xi_full[...] = xi
            rec["xi"][k] = xi_full
        if k < n_steps:
            plant.step_trusted(w, xi, dt, negated=True)
    switches += sw16
    arrays = None
    if rec is not None:
        arrays = {k: np.ascontiguousarray(a.T) for k, a in rec.items()}
    return _Out(
        last_outside=np.where(ever_out, n_steps - since_out, -1),
        switches=switches,
        any_u=any_u,
        regime=hist,
        arrays=arrays,
    )


def _backend(backend: str | None, run: _Run) -> str:
    """The backend that runs: the requested one, or for ``auto`` the kernel where it can."""
    want = backend if backend is not None else (os.environ.get(BACKEND_ENV) or "auto")
    if want not in BACKENDS:
        src = "backend" if backend is not None else BACKEND_ENV
        raise ValueError(f"{src} must be one of {', '.join(BACKENDS)}, got {want!r}")
    if want == "numpy":
        return "numpy"
    why = _kernel_unsupported(run)
    if why is None:
        try:
            import numba  # noqa: F401  (first: a stale kernels module must not hide its absence)

            from otsm_tools.sim import kernels  # noqa: F401  (imports numba, compiles nothing)
        except ImportError:
            why = "numba is not installed (pip install 'otsm-rt[fast]')"
        except RuntimeError as e:  # numba found no writable directory for its cache
            why = f"numba cannot cache the kernel: {e}"
    if why is None:
        return "numba"
    if want == "numba":
        raise ValueError(f"backend numba: {why}")
    return "numpy"


_TIME_ONLY = (Harmonic, Constant, RandomBinary)
"""Perturbation models whose batch copy is one shared function of time (a float per tick)."""


def _split_perturbation(pert: Any) -> tuple[list[Any], Any, list[Any]] | None:
    """``(time-only terms before, the Dahl friction term or None, time-only terms after)``,
    or None if the sum is not of that form (two friction terms, an unknown model)."""
    pre: list[Any] = []
    post: list[Any] = []
    fric = None
    for term in pert.terms:
        if isinstance(term, DahlFrictionBatch):
            if fric is not None:
                return None
            fric = term
        elif isinstance(term, _TIME_ONLY):
            (pre if fric is None else post).append(term)
        else:
            return None
    return pre, fric, post


def _kernel_unsupported(run: _Run) -> str | None:
    """Why the kernel cannot run this batch (None: it can)."""
    if not isinstance(run.law, (OtsmLaw, BangBangLaw)):
        return f"law {run.law.kind!r} (the kernel covers otsm and bang_bang)"
    if run.enc.position_noise > 0.0 or run.enc.velocity_noise > 0.0:
        return "encoder noise (the kernel covers noise-free encoders)"
    if _split_perturbation(run.pert) is None:
        return f"perturbation {run.pert.name!r} (the kernel covers time-only terms and one friction)"
    return None


def _batch_kernel(run: _Run) -> _Out:
    """The compiled kernel (:func:`.kernels.run`) on the same objects' parameters; the
    time-only inputs (reference, time-only perturbation terms) are tabulated per tick here by
    the same Python objects the numpy path calls."""
    from otsm_tools.sim import kernels

    law, plant, enc, tracker = run.law, run.plant, run.enc, run.tracker
    n, n_steps, dt = plant.n, run.n_steps, run.dt
    split = _split_perturbation(run.pert)
    assert split is not None
    pre, fric, post = split
    ts = [k * dt for k in range(n_steps + 1)]
    x_ref = np.array([run.ref.at(t) for t in ts])
    xi_pre = np.zeros(n_steps + 1)
    xi_post = np.zeros((len(post), n_steps + 1))
    for k, t in enumerate(ts):
        total = 0.0  # PerturbationSum.step's additions, in its order
        for term in pre:
            total = total + term.step(t, 0.0, 0.0, dt)
        xi_pre[k] = total
        for j, term in enumerate(post):
            xi_post[j, k] = term.step(t, 0.0, 0.0, dt)
    enc_beta = 0.0
    if enc.velocity == "filtered":
        enc_beta = -math.expm1(-dt / enc.filter_tau_s)
    hist = np.empty((n_steps + 1, n) if run.regime else (0, 0), dtype=np.int8)
    rec = np.empty((len(_RECORDED), n_steps + 1, n) if run.record else (0, 0, 0))
    last_out = np.empty(n, dtype=np.int64)
    switches = np.empty(n, dtype=np.int64)
    any_u = np.empty(n, dtype=bool)
    # the coefficients are the objects' own (law._c, fric._k, plant._inv_m): the numpy path's bits
    kernels.run(
        plant.x,
        plant.v,
        np.array(np.broadcast_to(law._c, (n,)), dtype=float),  # a writable copy: one signature
        law.kind == "bang_bang",
        float(law.force_bound),
        float(run.u_eff),
        x_ref,
        float(run.ref.velocity),
        xi_pre,
        xi_post,
        fric is not None,
        0.0 if fric is None else float(fric.coulomb),
        0.0 if fric is None else float(fric._k),
        0.0 if fric is None else float(fric.f0),
        0.0 if enc.counts_per_unit is None else float(enc.counts_per_unit),
        kernels.ENCODER_VELOCITY[enc.velocity],
        float(enc_beta),
        plant.integrator == "zoh",
        float(plant._inv_m),
        float(dt),
        float(run.tol),
        run.regime,
        int(tracker.switch_window),  # the rule constants and codes are otsm_rt.regime's
        float(tracker.hold_factor),
        float(tracker.s_floor),
        kernels.regime_codes(),
        hist,
        run.record,
        rec,
        last_out,
        switches,
        any_u,
    )
    return _Out(
        last_outside=last_out,
        switches=switches,
        any_u=any_u,
        regime=hist if run.regime else None,
        arrays=(
            {k: np.ascontiguousarray(a.T) for k, a in zip(_RECORDED, rec, strict=True)}
            if run.record
            else None
        ),
    )


def batch_metrics(batch: BatchResult) -> list[dict[str, Any]]:
    """:func:`metrics` for every trajectory of a batch (at the batch's ``tol``), plus ``x0``
    and ``v0``."""
    out = []
    settles = batch.settling_times()
    for i in range(batch.n):
        settle = settles[i]
        settle_idx = None if settle is None else int(batch.last_outside[i] + 1)
        d = _metrics_dict(
            batch.scenario,
            batch.law,
            None if batch.alpha is None else float(batch.alpha[i]),
            settle,
            time_optimal(batch.mass, batch.force_bound, batch.x1_0[i], batch.x2_0[i]),
            int(batch.switches[i]),
            float(batch.max_abs_u[i]),
            float(batch.final_abs_x1[i]),
            dominant_regime(None if batch.regime is None else batch.regime[:, i], settle_idx),
        )
        d["x0"] = float(batch.x0[i])
        d["v0"] = float(batch.v0[i])
        out.append(d)
    return out


def with_alpha(scenario: Any, alpha: float) -> Any:
    """A copy of ``scenario`` with ``controller.law.alpha = alpha`` (validated by config)."""
    law = dataclasses.replace(scenario.controller.law, alpha=alpha)
    ctrl = dataclasses.replace(scenario.controller, law=law)
    return dataclasses.replace(scenario, controller=ctrl)

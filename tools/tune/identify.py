"""Identify the plant ``m*x'' = u + xi`` from one closed-loop run: arrays in, estimate out.

No I/O here (the CLI reads the trace): the inputs are the encoder samples ``t, x, v`` and the
force applied over each interval between two samples, ``u`` -- what a trace holds on a real
axis too (there is no xi channel on a real drive; ``EmulatorDebug`` is only used by the tests
to check the result).

**Mass.**  Over one sampling interval the velocity changes by ``dt*(u + xi)/m`` whatever the
integrator (forward Euler and the exact zero-order hold differ in the position only).  A
constant xi and the mass cannot be told apart from one saturated segment (``(U + xi)/m`` is
one number), but xi does not jump when the relay switches u by ``2U``: the *change* of the
acceleration across a switch is ``2U/m``.  So the estimator regresses the second difference of
the velocity on the first difference of the force (least squares over every saturated interval
of the run: the big switch where the trajectory meets the curve and every chatter switch of the
sliding phase), ``Delta^2 w_k = dt * sum_j g_j * Delta u_(k-j)``, and ``1/m = sum_j g_j``
(the DC gain).  The short impulse response ``g`` absorbs how the velocity is measured: ``g_0``
alone for the true velocity, a one-sample delay for a difference velocity, a lead tap for the
position-difference of a ZOH plant, an AR(1) term for a first-order filter.  The model is
chosen by BIC (the simplest within 2 of the best); when the recorded velocity needs a filter
model, the estimate is taken from the position difference instead (the encoder position is
never filtered).  Rows where the axis is slow (``|v| < 5 %`` of the run's peak: presliding
friction, the limit cycle at rest) are left out, and so are outliers -- a residual above a
tenth of the typical switch response is a step in xi (a binary perturbation) or a command the
trace paired with the wrong interval, not noise.  Quantisation (1e-4 velocity, 1e-6 position on
the wire) averages out over the hundreds of switches of a run.  Confidence: the larger of the
least-squares and a 10-block jackknife standard error; ``mass_ci95`` is its 95 % interval.

**Perturbation.**  With ``g`` known, the residual of the undifferenced equation is
``dt*sum_j g_j*xi_(k-j)``: xi per interval, averaged over 20 ms blocks while the axis moves.
From the blocks: mean, extremes, bound ``max|xi|``, the largest push along the velocity error
``max xi*sign(x2)`` (what the sliding condition needs, :mod:`otsm_tools.sim.condition`), whether
it is dissipative (never pushes along the velocity, on average brakes), and the simplest model
that explains the blocks to within their noise (or 3 % of U): none, a constant (a load, or
Coulomb friction when the run moves one way only -- the two look alike then), Coulomb friction
plus load (both directions), a harmonic (frequency by least squares over a grid) or a random
binary (two levels, mean hold from the level changes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["IdentificationError", "Identification", "PerturbationEstimate", "VelocityModel",
           "applied_force", "identify", "interval_steps", "MODELS"]

SATURATION = 0.99  # |u| >= SATURATION*U is a saturated command
MIN_SPEED_FRACTION = 0.05  # rows slower than this fraction of the peak |v| are left out
JUMP_FRACTION = 0.1  # residual / typical switch response above which a row is an outlier
OUTLIER_SIGMAS = 6.0
MIN_SWITCHES = 2  # one switch alone cannot be cross-checked
FILTER_DISAGREEMENT = 0.1  # short and filter models disagreeing by more: the velocity is filtered
JACKKNIFE_BLOCKS = 10
BLOCK_S = 0.02  # perturbation blocks
FIT_FRACTION = 0.03  # a perturbation model "explains" the blocks to within this fraction of U
#: Fewest perturbation blocks (BLOCK_S each) an estimate may rest on. A UML guest under host load
#: stalls the drive every few ms: the uniform grid then kept 2-3 blocks of the usual ~54, and
#: those told "no perturbation" for a friction axis (the prediction missed by 50-200 %). Reading
#: xi from every interval's mean acceleration instead was tried and was no better (wrong sign of
#: the mean on the same runs): too little clean data is refused, not guessed from.
MIN_BLOCKS = 10
LEAD, JMAX = 1, 3  # the tap range every model lives in: j = -LEAD .. JMAX


class IdentificationError(ValueError):
    """The run does not determine the plant (too short, no switching, no saturated force)."""


@dataclass(frozen=True)
class VelocityModel:
    """How a velocity change follows the force: taps j of ``Delta u_(k-j)``, optional AR(1)."""

    name: str
    taps: tuple[int, ...]
    ar: bool = False
    description: str = ""

    @property
    def params(self) -> int:
        return len(self.taps) + self.ar


MODELS = (
    VelocityModel("direct", (0,), description="the velocity itself (true velocity, Euler "
                  "position difference)"),
    VelocityModel("delay", (1,), description="one sample late (a difference velocity)"),
    VelocityModel("average", (0, 1), description="mean of two samples (a difference velocity "
                  "of a ZOH plant)"),
    VelocityModel("lead", (-1, 0), description="half a sample early (position difference of a "
                  "ZOH plant)"),
    VelocityModel("fir", (-1, 0, 1, 2, 3), description="a short filter"),
    VelocityModel("filtered", (-1, 0, 1, 2, 3), ar=True, description="a first-order filter"),
)
_TRIM = MODELS[4]  # outliers are judged against the short filter (no AR: a spike would echo)


@dataclass(frozen=True)
class PerturbationEstimate:
    """xi over 20 ms blocks while the axis moves, and what it looks like."""

    t: np.ndarray = field(repr=False)
    xi: np.ndarray = field(repr=False)
    v: np.ndarray = field(repr=False)
    x2: np.ndarray = field(repr=False)
    noise: float  # standard deviation of a block mean from the measurement noise
    mean: float
    min: float
    max: float
    bound: float  # max |xi|
    push: float  # max xi*sign(x2): the sliding condition's input
    dissipative: bool
    directions: int  # 1: moved one way only (friction and a constant load look alike), 2: both
    character: str
    model: dict[str, dict[str, Any]]  # config perturbation terms for the simulator
    fit_rms: float  # of the chosen model over the blocks

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "min": self.min, "max": self.max, "bound": self.bound,
                "push": self.push, "dissipative": self.dissipative,
                "directions": self.directions, "character": self.character,
                "model": self.model, "fit_rms": self.fit_rms, "noise": self.noise,
                "blocks": int(self.t.size)}


@dataclass(frozen=True)
class Identification:
    """The identified plant (mass, force bound, perturbation) and how sure it is."""

    mass: float
    mass_ci95: tuple[float, float]
    mass_rel_se: float
    force_bound: float
    period_s: float
    source: str  # "velocity" | "position": what the mass was read from
    velocity_model: VelocityModel
    taps: tuple[float, ...]  # normalised impulse response (sums to 1), taps of the model
    ar: float
    rows: int
    outliers: int
    switches: int
    perturbation: PerturbationEstimate
    x0: float  # the first sample: where the recorded move started
    v0: float
    duration_s: float
    multi_period: int = 0  # intervals that spanned several periods (missed, dropped frames)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mass": self.mass,
            "mass_ci95": list(self.mass_ci95),
            "mass_rel_se": self.mass_rel_se,
            "force_bound": self.force_bound,
            "period_s": self.period_s,
            "method": {"source": self.source, "velocity_model": self.velocity_model.name,
                       "taps": dict(zip(map(str, self.velocity_model.taps), self.taps,
                                        strict=True)),
                       "ar": self.ar, "rows": self.rows, "outliers": self.outliers,
                       "switches": self.switches, "multi_period_intervals": self.multi_period},
            "perturbation": self.perturbation.to_dict(),
        }


# ------------------------------------------------------------------------------- inputs


def applied_force(enc_t: np.ndarray, cmd_t: np.ndarray, force: np.ndarray, period_s: float,
                  max_age: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
    """The force over each interval between encoder samples k and k+1, and whether it is known.

    A drive applies the newest command it received before it samples again (zero-order
    hold), so interval k gets the last command received before sample k+1 (receive times on
    one clock, as the recorder stamps them), and holds it until its command timeout.
    Unknown: no command yet, or the newest is older than ``max_age`` periods (the drive may
    have timed out: pass its timeout less a period).
    """
    enc_t = np.asarray(enc_t, dtype=float)
    cmd_t = np.asarray(cmd_t, dtype=float)
    force = np.asarray(force, dtype=float)
    if enc_t.size < 2:
        return np.zeros(0), np.zeros(0, dtype=bool)
    nxt = enc_t[1:]
    idx = np.searchsorted(cmd_t, nxt, side="left") - 1
    known = idx >= 0
    idx_c = np.clip(idx, 0, max(cmd_t.size - 1, 0))
    u = np.where(known, force[idx_c] if force.size else 0.0, 0.0)
    if cmd_t.size:
        known &= (nxt - cmd_t[idx_c]) <= max_age * period_s
    return u, known


# ------------------------------------------------------------------------------- the mass


@dataclass
class _Rows:
    k: np.ndarray  # interval index of each row
    y: np.ndarray  # second difference of w
    X: np.ndarray  # dt*Delta u at taps -LEAD..JMAX
    ar: np.ndarray  # the previous row's y (AR regressor)
    scale: float  # the size of the response to one switch


def _rows(w: np.ndarray, u: np.ndarray, ok_int: np.ndarray, slow: np.ndarray, dt: float,
          k_max: int) -> _Rows:
    """Rows k of ``Delta^2 w`` with every interval k-JMAX-2 .. k+LEAD valid and no slow sample."""
    dw = np.diff(w)  # dw[k] follows the force of interval k
    du = np.diff(u)  # du[i] = u[i+1] - u[i]
    ks = np.arange(JMAX + 3, min(dw.size, k_max) - LEAD)
    if ks.size == 0:
        raise IdentificationError("the run is too short to identify anything")
    from numpy.lib.stride_tricks import sliding_window_view

    span = JMAX + LEAD + 3  # intervals k-JMAX-2 .. k+LEAD
    bad = ~ok_int[: k_max]
    bad_any = sliding_window_view(np.r_[bad, np.ones(span, bool)], span).any(axis=1)
    slow_any = sliding_window_view(np.r_[slow, np.ones(span + 1, bool)], span + 1).any(axis=1)
    good = ~bad_any[ks - JMAX - 2] & ~slow_any[ks - JMAX - 2]
    ks = ks[good]
    if ks.size == 0:
        raise IdentificationError("no interval of the run is saturated, commanded and moving")
    y = dw[ks] - dw[ks - 1]
    js = np.arange(-LEAD, JMAX + 1)
    X = dt * du[ks[:, None] - js[None, :] - 1]
    ar = dw[ks - 1] - dw[ks - 2]
    with_switch = np.any(X != 0.0, axis=1)
    # a switch shows in the rows of the taps that carry the response, a fifth or more of the
    # rows touched by it: the 90th percentile is the size of a switch's response
    scale = float(np.percentile(np.abs(y[with_switch]), 90)) if with_switch.any() else 0.0
    return _Rows(ks, y, X, ar[:, None], scale)


def _design(rows: _Rows, model: VelocityModel) -> np.ndarray:
    cols = [t + LEAD for t in model.taps]
    A = rows.X[:, cols]
    return np.hstack([A, rows.ar]) if model.ar else A


def _direct_rows(v: np.ndarray, u: np.ndarray, steps: np.ndarray, ok_int: np.ndarray,
                 slow: np.ndarray, dt: float) -> _Rows:
    """Rows of the direct model on the drive's own grid: an interval may span several
    periods (missed periods, dropped frames) with the held command, so the mean acceleration
    of interval k is ``Delta v_k / (steps_k*dt)``; a row is the change of it between two
    valid intervals next to each other."""
    dv = np.diff(v)
    k = np.arange(1, dv.size)
    good = ok_int[k] & ok_int[k - 1] & ~slow[k - 1] & ~slow[k] & ~slow[k + 1]
    k = k[good]
    if k.size == 0:
        raise IdentificationError("no interval of the run is saturated, commanded and moving")
    y = dv[k] / steps[k] - dv[k - 1] / steps[k - 1]
    X = np.zeros((k.size, LEAD + JMAX + 1))
    X[:, LEAD] = dt * (u[k] - u[k - 1])
    with_switch = X[:, LEAD] != 0.0
    scale = float(np.percentile(np.abs(y[with_switch]), 90)) if with_switch.any() else 0.0
    return _Rows(k, y, X, np.zeros((k.size, 1)), scale)


def _gain(sol: np.ndarray, model: VelocityModel) -> float:
    g = float(np.sum(sol[: len(model.taps)]))
    c = float(sol[-1]) if model.ar else 0.0
    return g / (1.0 - c)


def _gain_grad(sol: np.ndarray, model: VelocityModel) -> np.ndarray:
    n = len(model.taps)
    c = float(sol[-1]) if model.ar else 0.0
    grad = np.full(sol.size, 1.0 / (1.0 - c))
    if model.ar:
        grad[-1] = float(np.sum(sol[:n])) / (1.0 - c) ** 2
    return grad


def _lstsq(A: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(A, y, rcond=None)[0]


def _robust_sigma(r: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(r))) if r.size else 0.0


def _trim(rows: _Rows, model: VelocityModel = _TRIM) -> np.ndarray:
    """Rows kept after rejecting steps in xi and mispaired commands (see the module doc)."""
    A = _design(rows, model)
    keep = np.ones(rows.y.size, dtype=bool)
    floor = JUMP_FRACTION * rows.scale
    for _ in range(8):
        if keep.sum() <= A.shape[1]:
            break
        sol = _lstsq(A[keep], rows.y[keep])
        r = rows.y - A @ sol
        thr = max(OUTLIER_SIGMAS * _robust_sigma(r[keep]), floor)
        new = np.abs(r) <= thr
        if np.array_equal(new, keep):
            break
        keep = new
    return keep


@dataclass
class _Fit:
    model: VelocityModel
    sol: np.ndarray
    gain: float
    se: float
    bic: float
    sigma: float
    rows: _Rows
    keep: np.ndarray


def _fit(rows: _Rows, keep: np.ndarray, model: VelocityModel) -> _Fit:
    A = _design(rows, model)[keep]
    y = rows.y[keep]
    n, p = A.shape
    sol = _lstsq(A, y)
    r = y - A @ sol
    tiny = (1e-9 * rows.scale) ** 2 or 1e-300
    bic = n * math.log(max(float(np.mean(r**2)), tiny)) + p * math.log(n)
    gain = _gain(sol, model)
    # least-squares standard error of the gain
    s2 = float(r @ r) / max(n - p, 1)
    try:
        cov = s2 * np.linalg.inv(A.T @ A)
        grad = _gain_grad(sol, model)
        se_ls = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    except np.linalg.LinAlgError:
        se_ls = math.inf
    return _Fit(model, sol, gain, se_ls, bic, _robust_sigma(r), rows, keep)


def _jackknife(fit: _Fit) -> float:
    """Standard error of the gain from leaving out each of 10 contiguous blocks of rows."""
    idx = np.flatnonzero(fit.keep)
    if idx.size < 5 * JACKKNIFE_BLOCKS:
        return math.inf
    A_all = _design(fit.rows, fit.model)
    parts = np.array_split(idx, JACKKNIFE_BLOCKS)
    gains = []
    for i in range(JACKKNIFE_BLOCKS):
        sub = np.concatenate([p for j, p in enumerate(parts) if j != i])
        A, y = A_all[sub], fit.rows.y[sub]
        if np.linalg.matrix_rank(A) < A.shape[1]:
            return math.inf
        gains.append(_gain(_lstsq(A, y), fit.model))
    g = np.asarray(gains)
    b = JACKKNIFE_BLOCKS
    return float(math.sqrt((b - 1) / b * np.sum((g - g.mean()) ** 2)))


def _select(rows: _Rows, keep: np.ndarray, models: tuple[VelocityModel, ...]) -> _Fit:
    fits = []
    for m in models:
        A = _design(rows, m)[keep]
        if A.shape[0] <= A.shape[1] or np.linalg.matrix_rank(A) < A.shape[1]:
            continue
        fits.append(_fit(rows, keep, m))
    if not fits:
        raise IdentificationError("the saturated intervals do not determine the mass (the "
                                  "force never switches while the axis moves)")
    best = min(f.bic for f in fits)
    near = [f for f in fits if f.bic <= best + 2.0]  # "not worth more than a bare mention"
    return min(near, key=lambda f: (f.model.params, f.bic))


def _switches(u: np.ndarray, rows: _Rows, keep: np.ndarray) -> int:
    k = rows.k[keep]
    if k.size == 0:
        return 0
    touched = np.zeros(u.size, dtype=bool)
    touched[k] = True
    du = np.r_[False, np.diff(np.sign(u)) != 0]
    return int(np.count_nonzero(du & touched))


# ------------------------------------------------------------------------------- perturbation


def _xi_series(w: np.ndarray, u: np.ndarray, fit: _Fit, dt: float) -> tuple[np.ndarray,
                                                                             np.ndarray]:
    """xi per interval from the undifferenced equation, and where it is defined."""
    model, sol = fit.model, fit.sol
    dw = np.diff(w)
    n = dw.size
    pred = np.zeros(n)
    for i, j in enumerate(model.taps):
        src = np.arange(n) - j
        inside = (src >= 0) & (src < u.size)
        pred[inside] += dt * sol[i] * u[src[inside]]
    e = dw - pred
    if model.ar:
        e[1:] -= sol[-1] * dw[:-1]
        e[0] = np.nan
    g = float(np.sum(sol[: len(model.taps)]))
    return e / (dt * g), np.isfinite(e)


def _blocks(t: np.ndarray, xi: np.ndarray, v: np.ndarray, x2: np.ndarray, ok: np.ndarray,
            steps: np.ndarray, length: int) -> tuple[np.ndarray, ...]:
    """Means (weighted by the periods each interval spans) over runs of good intervals,
    closed once they cover ``length`` periods (runs broken at bad ones)."""
    out: list[list[float]] = [[], [], [], []]
    k, n = 0, ok.size
    while k < n:
        if not ok[k]:
            k += 1
            continue
        s, acc = k, 0
        while k < n and ok[k]:
            acc += int(steps[k])
            k += 1
            if acc >= length:
                sl = slice(s, k)
                wts = steps[sl].astype(float)
                for lst, a in zip(out, (t, xi, v, x2), strict=True):
                    lst.append(float(np.average(a[sl], weights=wts)))
                s, acc = k, 0
    return tuple(np.asarray(o) for o in out)


def interval_steps(t: Any, x: Any, v: Any, period_s: float) -> np.ndarray:
    """Periods each interval between two samples spans on the drive's grid (>= 0).

    Receive times jitter by up to a period and more (a stalled loop), so the count is read
    from the motion itself where the axis moves: ``Delta x / (period * mean v)`` is an integer
    for both integrators to within ``Delta v / (2 v)``; where it is slow, from the receive
    times.
    """
    t, x, v = (np.asarray(a, dtype=float) for a in (t, x, v))
    vbar = 0.5 * (v[:-1] + v[1:])
    by_time = np.rint(np.diff(t) / period_s)
    fast = np.abs(vbar) >= 0.01 * float(np.nanmax(np.abs(v))) if v.size else vbar > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        by_motion = np.rint(np.diff(x) / (period_s * vbar))
    n = np.where(fast & np.isfinite(by_motion), by_motion, by_time)
    return np.clip(np.nan_to_num(n, nan=0.0), 0, None).astype(np.int64)


def _harmonic(t: np.ndarray, xi: np.ndarray) -> tuple[float, float, float, float, float]:
    """Best ``c + A sin(w t + phi)`` over a frequency grid: (rms, c, A, omega, phi)."""
    span = float(t.max() - t.min()) if t.size else 0.0
    if t.size < 6 or span <= 0.0:
        return math.inf, 0.0, 0.0, 0.0, 0.0
    w_lo = 2.0 * math.pi / span
    w_hi = 0.5 * math.pi / BLOCK_S

    def rss(w: float) -> tuple[float, np.ndarray]:
        A = np.column_stack([np.ones_like(t), np.sin(w * t), np.cos(w * t)])
        sol = _lstsq(A, xi)
        r = xi - A @ sol
        return float(r @ r), sol

    grid = np.geomspace(w_lo, w_hi, 600)
    vals = [rss(w)[0] for w in grid]
    i = int(np.argmin(vals))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    for _ in range(40):  # golden-section refinement around the grid minimum
        m1, m2 = lo + 0.382 * (hi - lo), lo + 0.618 * (hi - lo)
        if rss(m1)[0] < rss(m2)[0]:
            hi = m2
        else:
            lo = m1
    w = 0.5 * (lo + hi)
    r2, (c, a_s, a_c) = rss(w)
    amp = math.hypot(a_s, a_c)
    phi = math.atan2(a_c, a_s)  # a_s sin + a_c cos = amp sin(w t + phi)
    return math.sqrt(r2 / t.size), float(c), amp, w, phi


def _binary(t: np.ndarray, xi: np.ndarray) -> tuple[float, float, float, float]:
    """Two levels by 2-means: (rms, centre, half the level distance, mean hold in s)."""
    if xi.size < 6:
        return math.inf, 0.0, 0.0, 0.0
    lo, hi = float(xi.min()), float(xi.max())
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        a, b = xi[xi <= mid], xi[xi > mid]
        if a.size == 0 or b.size == 0:
            return math.inf, 0.0, 0.0, 0.0
        nlo, nhi = float(a.mean()), float(b.mean())
        if nlo == lo and nhi == hi:
            break
        lo, hi = nlo, nhi
    label = xi > 0.5 * (lo + hi)
    fitted = np.where(label, hi, lo)
    rms = float(np.sqrt(np.mean((xi - fitted) ** 2)))
    changes = int(np.count_nonzero(label[1:] != label[:-1]))
    span = float(t.max() - t.min())
    hold = span / changes if changes else math.inf
    return rms, 0.5 * (lo + hi), 0.5 * (hi - lo), hold


def _characterise(t: np.ndarray, xi: np.ndarray, v: np.ndarray, x2: np.ndarray, noise: float,
                  force_bound: float) -> PerturbationEstimate:
    if xi.size == 0:
        raise IdentificationError("no 20 ms stretch of the run is saturated and moving: the "
                                  "perturbation cannot be estimated")
    tol = max(3.0 * noise, FIT_FRACTION * force_bound)
    sv = np.sign(v)
    opposing = xi * sv
    # Both ways as soon as a block of each was seen: a move from rest overshoots only briefly,
    # and a guest run with 2 braking blocks (where 3 were asked) read its Coulomb friction as
    # a random binary load with a 1 s hold (the prediction then missed by 150 %). The fit below
    # still has to explain every block to within tol to be chosen.
    directions = 2 if (np.count_nonzero(sv > 0) >= 1 and np.count_nonzero(sv < 0) >= 1) else 1
    dissipative = bool(np.max(opposing) <= tol and np.mean(opposing) < -tol)
    cands: list[tuple[int, float, str, dict[str, dict[str, Any]]]] = []

    def rms(r: np.ndarray) -> float:
        return float(np.sqrt(np.mean(r**2)))

    cands.append((0, rms(xi), "none", {}))
    c = float(np.mean(xi))
    if directions == 1:
        brakes = c * float(np.mean(sv)) < 0.0
        model = ({"friction": {"coulomb": abs(c)}} if brakes else {"constant": {"value": c}})
        name = ("coulomb friction or a load (moved one way only)" if brakes
                else "constant load")
        cands.append((1, rms(xi - c), name, model))
    else:
        A = np.column_stack([np.ones_like(xi), -sv])
        (c0, fc) = _lstsq(A, xi)
        model: dict[str, dict[str, Any]] = {}
        if fc > 0.0:
            model["friction"] = {"coulomb": float(fc)}
        if abs(c0) > tol or fc <= 0.0:
            model["constant"] = {"value": float(c0 if fc > 0.0 else c)}
        name = ("coulomb friction" if "constant" not in model
                else "coulomb friction and a load" if "friction" in model else "constant load")
        fitted = A @ np.array([c0, fc]) if fc > 0.0 else np.full_like(xi, c)
        cands.append((2, rms(xi - fitted), name, model))
    h_rms, h_c, h_a, h_w, h_phi = _harmonic(t, xi)
    if math.isfinite(h_rms):
        model = {"harmonic": {"amplitude": h_a, "omega": h_w, "phase": h_phi}}
        if abs(h_c) > tol:
            model["constant"] = {"value": h_c}
        cands.append((4, h_rms, "harmonic", model))
    b_rms, b_c, b_a, b_hold = _binary(t, xi)
    if math.isfinite(b_rms) and math.isfinite(b_hold):
        model = {"binary": {"amplitude": b_a, "switching": "poisson", "hold_s": b_hold}}
        if abs(b_c) > tol:
            model["constant"] = {"value": b_c}
        cands.append((3, b_rms, "random binary", model))
    explained = [cd for cd in cands if cd[1] <= tol]
    if explained:
        _, fit_rms, character, model = min(explained, key=lambda cd: (cd[0], cd[1]))
    else:
        _, fit_rms, character, model = min(cands, key=lambda cd: cd[1])
        character = f"unexplained (closest: {character})"
    return PerturbationEstimate(
        t=t, xi=xi, v=v, x2=x2, noise=noise, mean=c, min=float(xi.min()), max=float(xi.max()),
        bound=float(np.max(np.abs(xi))), push=float(np.max(xi * np.sign(x2))),
        dissipative=dissipative, directions=directions, character=character, model=model,
        fit_rms=fit_rms)


# ------------------------------------------------------------------------------- entry point


def identify(t: Any, x: Any, v: Any, u: Any, known: Any = None, *,
             force_bound: float | None = None, period_s: float | None = None,
             v_ref: float = 0.0, source: str = "auto", steps: Any = None) -> Identification:
    """Identify m and xi from encoder samples ``t, x, v`` (n each, seconds and units) and the
    force ``u`` over each of the n-1 intervals (``known``: where it is; a longer ``u`` is cut).

    ``force_bound`` is U (default: the largest |u|); ``period_s`` the sampling period (default:
    the median interval); ``v_ref`` the set-point velocity (x2 = v - v_ref, for the push);
    ``source``: ``"auto"``, ``"velocity"`` or ``"position"`` (see the module doc); ``steps``
    the periods each interval spans (default :func:`interval_steps`).
    Raises :class:`IdentificationError` when the run does not determine the mass.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    v = np.asarray(v, dtype=float)
    n = t.size
    if not (x.size == v.size == n):
        raise ValueError("t, x and v must have the same length")
    if n < 3 * (JMAX + LEAD + 4):
        raise IdentificationError(f"the run has {n} samples: too short to identify anything")
    u = np.asarray(u, dtype=float)[: n - 1]
    if u.size != n - 1:
        raise ValueError("u needs one value per interval (len(t) - 1)")
    if source not in ("auto", "velocity", "position"):
        raise ValueError(f"source must be auto, velocity or position, got {source!r}")
    known = np.ones(n - 1, dtype=bool) if known is None else np.asarray(known, bool)[: n - 1]
    dt = float(np.median(np.diff(t))) if period_s is None else float(period_s)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise IdentificationError("the sample times do not increase")
    U = float(np.max(np.abs(u[known]))) if force_bound is None and known.any() else force_bound
    if not U or not (U > 0.0):
        raise IdentificationError("the force is zero throughout: nothing to identify from")
    n_int = interval_steps(t, x, v, dt) if steps is None else np.asarray(steps)[: n - 1]
    finite = np.isfinite(x[:-1]) & np.isfinite(x[1:]) & np.isfinite(v[:-1]) & np.isfinite(v[1:])
    ok_any = known & finite & (np.abs(u) >= SATURATION * U) & (n_int >= 1)
    ok_int = ok_any & (n_int == 1)  # the filter models need the uniform grid
    vmin = MIN_SPEED_FRACTION * float(np.nanmax(np.abs(v)))
    slow = ~(np.abs(v) >= vmin)
    short = tuple(m for m in MODELS if not m.ar and max(m.taps) <= 1)
    direct = MODELS[0]

    def attempt(src: str, models: tuple[VelocityModel, ...]) -> tuple[_Fit, np.ndarray]:
        w = v if src == "velocity" else np.diff(x) / dt  # position: w[k] goes with interval k
        rows = _rows(w, u, ok_int, slow, dt, k_max=w.size - 1)
        keep = _trim(rows)
        return _select(rows, keep, models), w

    src = "position" if source == "position" else "velocity"
    uniform: IdentificationError | None = None
    fit: _Fit | None = None
    try:
        fit, w = attempt(src, short if src == "position" else MODELS)
        if source == "auto" and fit.model not in short:
            # a filter explains the velocity better; keep a short model if it gives the same
            # mass (a smooth xi also favours the AR term), else read it from the position
            simple = _select(fit.rows, fit.keep, short)
            if abs(simple.gain / fit.gain - 1.0) <= FILTER_DISAGREEMENT:
                fit = simple
            else:
                fit, w = attempt("position", short)
                src = "position"
    except IdentificationError as exc:  # too few stretches on the uniform grid
        uniform = exc
    irregular = False
    if src == "velocity" and (fit is None or fit.model is direct):
        # the direct model also reads intervals that span several periods: on a loaded
        # machine that is most of the run (a stalled drive sends one frame for n periods)
        try:
            drows = _direct_rows(v, u, n_int, ok_any, slow, dt)
            dfit = _fit(drows, _trim(drows, direct), direct)
        except (IdentificationError, np.linalg.LinAlgError):
            dfit = None
        if dfit is not None and (fit is None or _switches(u, dfit.rows, dfit.keep)
                                 > _switches(u, fit.rows, fit.keep)):
            fit, w, irregular = dfit, v, True
    if fit is None:
        raise uniform or IdentificationError("the run does not determine the mass")
    switches = _switches(u, fit.rows, fit.keep)
    if switches < MIN_SWITCHES or not fit.gain > 0.0:
        raise IdentificationError(
            f"the force switched {switches} times while the axis moved: a saturated segment "
            "alone cannot tell the mass from a constant perturbation; record a move that "
            "brakes (the switch onto the curve) or slides")
    se = max(fit.se, _jackknife(fit))
    if not math.isfinite(se):
        se = fit.se
    b = fit.gain
    mass = 1.0 / b
    lo = 1.0 / (b + 1.96 * se)
    hi = 1.0 / (b - 1.96 * se) if b > 1.96 * se else math.inf
    g = fit.sol[: len(fit.model.taps)]
    taps = tuple(float(x_) for x_ in g / np.sum(g))

    length = max(1, int(round(BLOCK_S / dt)))

    if irregular:  # xi from each interval's mean acceleration
        dv = np.diff(v)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = dv / (np.maximum(n_int, 1) * dt) / b - u
        xi_ok = ok_any & np.isfinite(xi)
        weights = np.maximum(n_int, 1)
    else:
        xi, xi_ok = _xi_series(w, u, fit, dt)
        weights = np.ones(xi.size, dtype=np.int64)
    m_int = xi.size
    good = np.zeros(m_int, dtype=bool)
    good[fit.rows.k[fit.keep]] = True  # intervals of rows that survived the trimming
    good &= xi_ok[:m_int]
    t_mid = 0.5 * (t[:-1] + t[1:])[:m_int] - t[0]
    v_mid = 0.5 * (v[:-1] + v[1:])[:m_int]
    tb, xb, vb, x2b = _blocks(t_mid, xi, v_mid, v_mid - v_ref, good, weights[:m_int], length)
    if tb.size < MIN_BLOCKS:
        raise IdentificationError(
            f"only {tb.size} stretches of {BLOCK_S * 1e3:g} ms are saturated and moving (at "
            f"least {MIN_BLOCKS} needed): too little to estimate the perturbation; record a "
            "longer move, or on a quieter machine (missed periods break the stretches)")
    sigma_w = fit.sigma / math.sqrt(6.0)
    noise = math.sqrt(2.0) * sigma_w / (length * dt * float(np.sum(g)))
    pert = _characterise(tb, xb, vb, x2b, noise, U)
    return Identification(
        mass=mass, mass_ci95=(lo, hi), mass_rel_se=se / b, force_bound=U, period_s=dt,
        source=src, velocity_model=fit.model, taps=taps,
        ar=float(fit.sol[-1]) if fit.model.ar else 0.0, rows=int(fit.keep.sum()),
        outliers=int((~fit.keep).sum()), switches=switches, perturbation=pert,
        x0=float(x[0]), v0=float(v[0]), duration_s=float(t[-1] - t[0]),
        multi_period=int(np.count_nonzero(ok_any & (n_int > 1))))

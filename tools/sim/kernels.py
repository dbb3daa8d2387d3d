"""The batch simulator's compiled kernel (numba, the optional ``fast`` extra).

:func:`run` is :func:`otsm_tools.sim.engine.simulate_batch`'s per-tick loop -- encoder, law,
regime tracker, perturbation, record, plant and the streaming metrics -- compiled.  It runs the
trajectories in blocks of :data:`BLOCK`: a block advances tick by tick through a few short
loops over its lanes whose branches are all selects, so LLVM turns them into SIMD code and the
block's state stays in L1 (one trajectory at a time would be a chain of dependent operations,
slower than numpy).  The arithmetic is the numpy path's, operation for operation and in the
same order (numba without fast-math does not reassociate or contract to FMA), so every state
is bit-identical to it and to the per-step :func:`~otsm_tools.sim.engine.simulate` loop --
except Dahl friction's ``exp``, which is :func:`exp_neg` here, numpy's own SIMD ``exp`` there
and libm's in the loop: all within 1 ulp, none the same bits.

The regime classification is :class:`otsm_rt.regime.RegimeTrackerBatch`'s (so the scalar
:class:`~otsm_rt.regime.RegimeTracker`'s), per lane; the tests check it sample for sample
against both.  The regime codes are an argument, not globals: numba freezes globals into the
cached machine code, and its cache, keyed on this file, would not see a change in
:class:`~otsm_rt.regime.Regime` (:func:`regime_codes` builds them from it); so are the rule
constants, the tracker's switch window and hold factor.

Importing this module imports numba and compiles nothing; the first call loads the machine
code cached in ``__pycache__`` or compiles it there (about a second).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from otsm_rt.regime import Regime, default_switch_window

__all__ = ["run", "tracker_series", "regime_codes", "exp_neg", "ENCODER_VELOCITY", "BLOCK"]

BLOCK = 128
"""Trajectories advanced together, tick by tick (their state, ~30 kB, stays in L1)."""

ENCODER_VELOCITY = {"true": 0, "difference": 1, "filtered": 2}
"""The kernel's codes for :class:`~plant_emulator.encoder.Encoder` velocity sources."""


_POW2 = 2.0 ** np.arange(-1022, 1, dtype=np.float64)  # 2**k for k = -1022..0


@numba.njit(inline="always", error_model="numpy")
def exp_neg(x: float) -> float:
    """``exp(x)`` for ``x <= 0`` within 1 ulp (fdlibm's algorithm), 0 below -700 (< 1e-304),
    NaN for NaN: no call and no branch, so a loop around it vectorises (libm's ``exp`` is a
    call per element, about half of a friction tick)."""
    kf = math.floor(x * 1.44269504088896338700e00 + 0.5)  # x/ln2, rounded
    hi = x - kf * 6.93147180369123816490e-01  # ln2 in two parts: kf*hi is exact
    lo = kf * 1.90821492927058770002e-10
    r = hi - lo  # |r| <= ln2/2
    t = r * r
    p = t * (-1.65339022054652515390e-06 + t * 4.13813679705723846039e-08)
    p = t * (6.61375632143793436117e-05 + p)
    p = t * (-2.77777777770155933842e-03 + p)
    c = r - t * (1.66666666666666019037e-01 + p)
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    k = min(max(np.int64(kf), -1022), 0)  # (NaN converts to INT64_MIN: any index in range)
    return 0.0 if x < -700.0 else y * _POW2[k + 1022]


# The regime tracker's state per lane (RegimeTrackerBatch's): a tuple of int64 arrays and one
# of float64 arrays, indexed by these.
_SINCE, _SIGN, _REACHED, _SEG_LEN, _GAP, _SHRINKING, _DEPARTED = range(7)
_SEG_REF, _PREV_A = range(2)


@numba.njit(inline="always")
def _tracker_state(n: int) -> tuple:
    """The int64 state (separate arrays: LLVM vectorises the loops over them, not over the
    rows of one 2-D array)."""
    return (
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
        np.empty(n, np.int64),
    )


@numba.njit(inline="always")
def _tracker_reset(ti: tuple, tf: tuple, j: int, switch_window: int) -> None:
    ti[_SINCE][j] = switch_window
    ti[_SIGN][j] = 0
    ti[_REACHED][j] = 0
    ti[_SEG_LEN][j] = 0
    ti[_GAP][j] = 0
    ti[_SHRINKING][j] = 1
    ti[_DEPARTED][j] = 0
    tf[_SEG_REF][j] = 0.0
    tf[_PREV_A][j] = 0.0


@numba.njit
def _tracker_update(
    ti: tuple,
    tf: tuple,
    j: int,
    s: float,
    sj: int,  # sign(s) (0 at 0 and NaN)
    uj: int,  # sign(u)
    switched: bool,  # u changed between non-zero signs at this sample
    switch_window: int,
    growth: float,  # hold_factor - 1
    s_floor: float,
    r_unknown: np.int8,
    r_reaching: np.int8,
    r_sliding: np.int8,
    r_twisting: np.int8,
    r_time_optimal: np.int8,
) -> np.int8:
    """:meth:`RegimeTrackerBatch.update_signs` for lane ``j``: the regime of this sample.

    Every branch is a select, so the block loop around it vectorises; the codes come as
    scalars (loads from an array would stay in the loop: LLVM cannot tell that the stores do
    not alias it).  A plain call, not numba's ``inline="always"`` (whose inlined tuple handling
    runs several times slower); LLVM inlines it."""
    a = abs(s)
    cross = sj * ti[_SIGN][j] < 0  # a change between non-zero signs of s
    since = 0 if switched else min(ti[_SINCE][j] + 1, switch_window)
    seg_len = ti[_SEG_LEN][j] + 1
    gap = ti[_GAP][j]
    departed = ti[_DEPARTED][j]
    reached = ti[_REACHED][j]
    prev_a = tf[_PREV_A][j]
    seg_ref = tf[_SEG_REF][j]
    # at a crossing the segment that ends gives the gap (if it departed) and whether it shrank
    shrank = np.int64((gap == 0) | (seg_len <= gap) | (departed == 0))
    shrinking = shrank if cross else ti[_SHRINKING][j]
    gap = (seg_len if departed != 0 else 0) if cross else gap
    ref = (a + prev_a) * growth + a  # the hold band |s_c| + (hold_factor - 1)*|s - s_prev|
    ref = s_floor if ref < s_floor else ref  # np.maximum(ref, s_floor)
    tf[_SEG_REF][j] = ref if cross else seg_ref
    departed = 0 if cross else (departed | np.int64((reached != 0) & (a > seg_ref)))
    seg_len = 0 if cross else seg_len
    reached = reached | np.int64(cross)
    ti[_SIGN][j] = sj if sj != 0 else ti[_SIGN][j]
    ti[_SINCE][j] = since
    ti[_SEG_LEN][j] = seg_len
    ti[_GAP][j] = gap
    ti[_SHRINKING][j] = shrinking
    ti[_DEPARTED][j] = departed
    ti[_REACHED][j] = reached
    # the classification (departed implies reached; "held" = reached and not departed):
    #   held, after a departed segment, not longer than it -> TWISTING (provisional)
    #   else held and (u switched in the switch window or s on 0) -> SLIDING
    #   else held and u != 0 -> TIME_OPTIMAL, else held -> UNKNOWN
    #   departed and (no previous gap or shrinking and not longer) -> TWISTING
    #   departed, longer, |s| decreasing -> REACHING, else UNKNOWN
    short = (shrinking != 0) & (seg_len <= gap)
    on = (sj == 0) if s_floor == 0.0 else (a <= s_floor)
    ride = r_time_optimal if uj != 0 else r_unknown
    held = r_sliding if (since < switch_window) | on else ride
    held = r_twisting if (gap > 0) & short else held
    gone = r_twisting if (gap == 0) | short else (r_reaching if a < prev_a else r_unknown)
    r = r_reaching if reached == 0 else (held if departed == 0 else gone)
    nan = s != s  # NaN: no information, keep the last valid |s|
    tf[_PREV_A][j] = prev_a if nan else a
    return r_unknown if nan else r


def regime_codes() -> np.ndarray:
    """The kernel's ``codes`` argument: UNKNOWN, REACHING, SLIDING, TWISTING, TIME_OPTIMAL as
    :class:`~otsm_rt.regime.Regime` numbers them (int8)."""
    return np.array([Regime.UNKNOWN, Regime.REACHING, Regime.SLIDING, Regime.TWISTING,
                     Regime.TIME_OPTIMAL], dtype=np.int8)


def tracker_series(
    s: np.ndarray,  # (steps, n) float64
    us: np.ndarray,  # (steps, n) int64 sign of u
    window: int,
    hold_factor: float,
    s_floor: float,
    codes: np.ndarray | None = None,
    switch_window: int | None = None,
) -> np.ndarray:
    """The kernel's regime tracker alone over given ``s`` and ``sign(u)`` (for the tests:
    against :func:`otsm_rt.regime.regime_series` on arbitrary input, zeros and NaN), with the
    switch window :class:`~otsm_rt.regime.RegimeTracker` derives from ``window`` by default
    and the codes of :func:`regime_codes` by default."""
    codes = regime_codes() if codes is None else np.asarray(codes, dtype=np.int8)
    if codes.shape != (len(Regime),):
        raise ValueError(f"codes must hold the {len(Regime)} regimes, got {codes!r}")
    if switch_window is None:
        switch_window = default_switch_window(window)
    return _tracker_series(s, us, int(switch_window), float(hold_factor), float(s_floor), codes)


@numba.njit(cache=True, nogil=True)
def _tracker_series(
    s: np.ndarray,
    us: np.ndarray,
    switch_window: int,
    hold_factor: float,
    s_floor: float,
    codes: np.ndarray,
) -> np.ndarray:
    steps, n = s.shape
    r_unknown, r_reaching, r_sliding = codes[0], codes[1], codes[2]
    r_twisting, r_time_optimal = codes[3], codes[4]
    growth = hold_factor - 1.0
    ti = _tracker_state(n)
    tf = (np.empty(n), np.empty(n))
    u_last = np.zeros(n, np.int64)
    out = np.empty((steps, n), np.int8)
    for j in range(n):
        _tracker_reset(ti, tf, j, switch_window)
    for k in range(steps):
        for j in range(n):
            sk = s[k, j]
            sj = np.int64(sk > 0.0) - np.int64(sk < 0.0)
            uj = us[k, j]
            switched = uj * u_last[j] < 0
            u_last[j] = uj if uj != 0 else u_last[j]
            out[k, j] = _tracker_update(ti, tf, j, sk, sj, uj, switched, switch_window, growth,
                                        s_floor, r_unknown, r_reaching, r_sliding, r_twisting,
                                        r_time_optimal)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def run(
    x: np.ndarray,  # (n,) initial positions, final positions on return
    v: np.ndarray,  # (n,) initial velocities, final velocities on return
    c: np.ndarray,  # (n,) surface coefficient of s = x1 + c*x2|x2| per trajectory
    bang_bang: bool,  # on s == 0 the command is -U sign(x2) (time-optimal law), else 0
    u_ctrl: float,  # the law's bound U
    u_eff: float,  # min(U, plant bound): the applied |u|
    x_ref: np.ndarray,  # (steps + 1,) reference position per tick
    v_ref: float,
    xi_pre: np.ndarray,  # (steps + 1,) time-only perturbation terms before the friction term
    xi_post: np.ndarray,  # (m, steps + 1) time-only terms after it, each added in turn
    friction: bool,  # a Dahl friction term (after xi_pre, before xi_post)
    fr_coulomb: float,
    fr_k: float,  # stiffness / coulomb
    fr_f0: float,
    enc_cpu: float,  # counts per unit; 0: no quantisation
    enc_velocity: int,  # ENCODER_VELOCITY
    enc_beta: float,  # the velocity filter's -expm1(-dt/tau)
    zoh: bool,  # integrator: exact zero-order hold, else forward Euler
    inv_m: float,
    dt: float,
    tol: float,
    track: bool,  # run the regime tracker into `hist`
    switch_window: int,  # the tracker's (RegimeTracker.switch_window)
    hold_factor: float,
    s_floor: float,
    codes: np.ndarray,  # (5,) int8: regime_codes()
    hist: np.ndarray,  # (steps + 1, n) int8 if track
    record: bool,
    rec: np.ndarray,  # (10, steps + 1, n) if record: x v x1 x2 x1_meas x2_meas s u u_applied xi
    last_out: np.ndarray,  # (n,) int64: last tick with |x1| >= tol (or NaN), -1: none
    switches: np.ndarray,  # (n,) int64: sign changes of u
    any_u: np.ndarray,  # (n,) bool: u was non-zero at least once
) -> None:
    """Simulate every trajectory for ``len(x_ref) - 1`` ticks; outputs in place.

    One flat signature of fixed types, so there is one compiled specialisation to cache.
    """
    n = x.size
    n_steps = x_ref.size - 1
    n_post = xi_post.shape[0]
    r_unknown, r_reaching, r_sliding = codes[0], codes[1], codes[2]
    r_twisting, r_time_optimal = codes[3], codes[4]
    growth = hold_factor - 1.0
    half_dt = 0.5 * dt
    ideal_enc = enc_cpu == 0.0 and enc_velocity == 0
    B = BLOCK
    # one block's state (all int64/float64: one SIMD width); each tick is a few short loops
    # over the block, every branch inside them a select, so LLVM vectorises them
    px = np.empty(B)  # plant
    pv = np.empty(B)
    cc = np.empty(B)
    xm = np.empty(B)  # encoder
    vm = np.empty(B)
    pp = np.empty(B)
    yf = np.empty(B)
    ss = np.empty(B)  # law
    ww = np.empty(B)  # -u_applied
    x1m = np.empty(B)
    x2m = np.empty(B)
    sg = np.empty(B, np.int64)
    us = np.empty(B, np.int64)
    sw = np.empty(B, np.int64)
    ul = np.empty(B, np.int64)
    nsw = np.empty(B, np.int64)
    anyu = np.empty(B, np.int64)
    last = np.empty(B, np.int64)
    ti = _tracker_state(B)  # regime tracker
    tf = (np.empty(B), np.empty(B))
    force = np.empty(B)  # friction
    fxp = np.empty(B)
    xi = np.empty(B)
    for i0 in range(0, n, B):
        m = min(B, n - i0)
        for j in range(m):
            px[j] = x[i0 + j]
            pv[j] = v[i0 + j]
            cc[j] = c[i0 + j]
            pp[j] = 0.0
            yf[j] = 0.0
            ul[j] = 0
            nsw[j] = 0
            anyu[j] = 0
            last[j] = -1
            _tracker_reset(ti, tf, j, switch_window)
            force[j] = fr_f0
            fxp[j] = 0.0
        emx, emv = (px, pv) if ideal_enc else (xm, vm)
        for k in range(n_steps + 1):
            xr = x_ref[k]
            # 1. encoder
            if not ideal_enc:
                for j in range(m):
                    p = px[j]
                    if enc_cpu > 0.0:
                        cq = p * enc_cpu
                        p = math.floor(cq + 0.5) / enc_cpu if math.isfinite(cq) else p
                    xm[j] = p
                    if enc_velocity == 0:
                        vm[j] = pv[j]
                    else:
                        d = 0.0 if k == 0 else (p - pp[j]) / dt
                        pp[j] = p
                        if enc_velocity == 1:
                            vm[j] = d
                        else:
                            yf[j] += enc_beta * (d - yf[j])
                            vm[j] = yf[j]
            # 2. the law, s = (c*x2)*|x2| + x1 as in the scalar path; u switches (a change
            #    between non-zero signs of u); metrics on the true error (NaN is outside)
            for j in range(m):
                e1 = emx[j] - xr
                e2 = emv[j] - v_ref
                s = e2 * cc[j] * abs(e2) + e1
                sj = np.int64(s > 0.0) - np.int64(s < 0.0)
                uj = -sj
                if bang_bang:
                    uj = np.int64(e2 < 0.0) - np.int64(e2 > 0.0) if s == 0.0 else uj
                u0 = ul[j]
                swj = np.int64(uj * u0 < 0)
                ul[j] = uj if uj != 0 else u0
                anyu[j] |= np.int64(uj != 0)
                nsw[j] += swj
                last[j] = last[j] if abs(px[j] - xr) < tol else k
                ss[j] = s
                sg[j] = sj
                us[j] = uj
                sw[j] = swj
                x1m[j] = e1
                x2m[j] = e2
                ww[j] = (-uj) * u_eff  # -u_applied, exact: -uj in {-1, 0, 1}
            # 3. the regime tracker (RegimeTrackerBatch.update_signs, per lane)
            if track:
                for j in range(m):
                    hist[k, i0 + j] = _tracker_update(
                        ti, tf, j, ss[j], sg[j], us[j], sw[j] != 0, switch_window, growth,
                        s_floor, r_unknown, r_reaching, r_sliding, r_twisting, r_time_optimal,
                    )
            # 4. perturbation (the numpy path's order of additions)
            xt = xi_pre[k]
            if friction:
                if k == 0:
                    for j in range(m):
                        fxp[j] = px[j]
                        xi[j] = xt + -force[j]
                else:
                    for j in range(m):
                        p = px[j]
                        dx = p - fxp[j]
                        tg = fr_coulomb if dx > 0.0 else (-fr_coulomb if dx < 0.0 else dx * 0.0)
                        f0 = force[j]
                        f = (f0 - tg) * exp_neg(abs(dx) * -fr_k) + tg
                        ok = f == f  # a NaN position must not poison the friction state
                        force[j] = f if ok else f0
                        fxp[j] = p if ok else fxp[j]
                        xi[j] = xt + -(f if ok else f0)
                for jp in range(n_post):
                    xp = xi_post[jp, k]
                    for j in range(m):
                        xi[j] = xi[j] + xp
            else:
                for jp in range(n_post):
                    xt = xt + xi_post[jp, k]
            # 5. the record
            if record:
                for j in range(m):
                    rec[0, k, i0 + j] = px[j]
                    rec[1, k, i0 + j] = pv[j]
                    rec[2, k, i0 + j] = px[j] - xr
                    rec[3, k, i0 + j] = pv[j] - v_ref
                    rec[4, k, i0 + j] = x1m[j]
                    rec[5, k, i0 + j] = x2m[j]
                    rec[6, k, i0 + j] = ss[j]
                    rec[7, k, i0 + j] = (-us[j]) * -u_ctrl
                    rec[8, k, i0 + j] = -ww[j]
                    rec[9, k, i0 + j] = xi[j] if friction else xt
            # 6. plant, PlantBatch.step_trusted(w, xi, dt, negated=True)
            if k < n_steps:
                for j in range(m):
                    acc = ((xi[j] if friction else xt) - ww[j]) * inv_m
                    p = pv[j]
                    dpos = (acc * half_dt + p) * dt if zoh else p * dt
                    px[j] += dpos
                    pv[j] = p + acc * dt
        for j in range(m):
            x[i0 + j] = px[j]
            v[i0 + j] = pv[j]
            last_out[i0 + j] = last[j]
            switches[i0 + j] = nsw[j]
            any_u[i0 + j] = anyu[j] != 0

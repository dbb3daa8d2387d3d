"""Closed-loop behaviour of the offline simulator (otsm_tools.sim.engine).

Reference example (paper): m = 0.1, U = 1, start (-1, 0), 1 kHz forward Euler.  Time-optimal
settling from rest: T = 2*sqrt(m*|x1(0)|/U) = 0.632 s.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from otsm_rt.config import load_scenario
from otsm_rt.regime import Regime
from otsm_tools.sim.engine import (
    METRIC_KEYS,
    batch_metrics,
    metrics,
    simulate,
    simulate_batch,
    with_alpha,
)

M, U = 0.1, 1.0
T_OPT = 2 * math.sqrt(M * 1.0 / U)


def scenario(name="none", *overrides):
    return load_scenario(name, list(overrides))


def run(alpha, *overrides, name="none", duration=None):
    return simulate(with_alpha(scenario(name, *overrides), alpha), duration)


def first_reach(r) -> int:
    return int(np.flatnonzero((r.regime == Regime.SLIDING) | (r.regime == Regime.TWISTING))[0])


# ------------------------------------------------------------------------------- unperturbed
def test_alpha_06_settles_within_10_percent_of_time_optimal_and_slides():
    m = metrics(run(0.6), tol=1e-2)
    assert m["time_optimal_s"] == pytest.approx(T_OPT)
    assert m["settling_time_s"] is not None
    assert m["settling_time_s"] < 1.1 * T_OPT
    assert m["regime"] == "sliding"


def test_alpha_05_is_time_optimal():
    """The time-optimal trajectory itself enters |x1| < tol at T - sqrt(2*m*tol/U) (the rest of
    its deceleration parabola); alpha = 0.5 must be within 3 % of T of that instant."""
    tol = 1e-2
    m = metrics(run(0.5), tol=tol)
    t_band = T_OPT - math.sqrt(2 * M * tol / U)
    assert abs(m["settling_time_s"] - t_band) < 0.03 * T_OPT


def test_alpha_03_twists_and_takes_clearly_longer():
    m = metrics(run(0.3), tol=1e-2)
    assert m["regime"] == "twisting"
    assert m["settling_time_s"] > 1.5 * T_OPT
    m6 = metrics(run(0.6), tol=1e-2)
    assert m["switches"] < m6["switches"]  # twisting switches once per crossing, not per tick


@pytest.mark.parametrize("alpha", [0.6, 1.0, 2.0])
def test_alpha_above_half_slides(alpha):
    m = metrics(run(alpha), tol=1e-2)
    assert m["regime"] == "sliding"
    assert m["settling_time_s"] is not None
    # sliding on a steeper-than-optimal curve is slower than time-optimal, never faster
    # than the tolerance-adjusted bound
    assert m["settling_time_s"] > T_OPT - math.sqrt(2 * M * 1e-2 / U) - 0.01


def test_settling_time_grows_with_alpha_above_half():
    times = [metrics(run(a))["settling_time_s"] for a in (0.6, 0.8, 1.0, 1.5)]
    assert times == sorted(times)


@pytest.mark.parametrize("integ", ["euler", "zoh"])
@pytest.mark.parametrize("period_us", [1000, 250])
@pytest.mark.parametrize("alpha", [0.55, 0.6, 0.8, 1.0, 2.0])
def test_s_stays_within_one_tick_of_the_surface_once_reached(integ, period_us, alpha):
    """Bound on |s| after the first crossing, alpha > 0.5, no perturbation.

    Per tick (Euler: dx1 = x2*dt, dx2 = u*dt/m with |u| <= U; C = alpha*m/U):
        ds = x2*dt + C*((x2 + dv)|x2 + dv| - x2|x2|),  |f(v+d) - f(v)| <= 2|v||d| + d^2
        |ds| <= (1 + 2*alpha)*|x2|*dt + alpha*U*dt^2/m
    (ZOH adds U*dt^2/(2m) from dx1 = x2*dt + u*dt^2/(2m)).  For alpha > 0.5 s*ds/dt < 0 on
    both sides of the surface, so after a crossing s moves back towards 0: |s| never exceeds
    one maximal step, B = (1 + 2*alpha)*max|x2|*dt + (alpha [+ 1/2])*U*dt^2/m, which is O(dt).
    """
    r = run(alpha, f"plant.integrator={integ}", f"plant.period_us={period_us}",
            f"controller.period_us={period_us}")
    dt = r.dt
    k0 = first_reach(r)
    extra = alpha + (0.5 if integ == "zoh" else 0.0)
    bound = (1 + 2 * alpha) * np.abs(r.x2[k0:]).max() * dt + extra * U * dt * dt / M
    assert np.abs(r.s[k0:]).max() <= bound


def test_the_s_band_shrinks_with_the_period():
    def s_max(period_us):
        r = run(0.6, f"plant.period_us={period_us}", f"controller.period_us={period_us}")
        return np.abs(r.s[first_reach(r):]).max()

    coarse, fine = s_max(1000), s_max(250)
    assert fine < 0.3 * coarse  # O(dt): 4x shorter period, ~4x narrower band


def test_the_s_bound_is_violated_by_twisting():
    r = run(0.3)
    k0 = first_reach(r)
    bound = (1 + 2 * 0.3) * np.abs(r.x2[k0:]).max() * r.dt + 0.3 * U * r.dt**2 / M
    assert np.abs(r.s[k0:]).max() > 10 * bound


def test_control_is_bounded_in_every_run():
    for name in ("none", "friction", "harmonic", "binary"):
        r = simulate(scenario(name))
        assert np.all(np.abs(r.u) <= U) and not np.isnan(r.u).any()
        assert np.all(np.abs(r.u_applied) <= U)


def test_plant_clamps_a_controller_bound_above_the_actuator():
    sc = scenario("none", "controller.force_bound=2.0")
    r = simulate(sc)
    assert np.abs(r.u).max() == 2.0
    assert np.abs(r.u_applied).max() == 1.0  # plant.force_bound


# ------------------------------------------------------------------------------- perturbed
def _neighbourhood(xi_bound, dt):
    """The quasi-sliding neighbourhood of a 1 kHz relay: a tick at full net force changes the
    velocity by (U + Xi)*dt/m and the position by ~(U + Xi)*dt^2/m; after convergence the state
    stays within a few ticks of that: |x1| <= 30*(U + Xi)*dt^2/m, |x2| <= 6*(U + Xi)*dt/m.
    (At 1 kHz with Xi = 0.5: |x1| <= 4.5e-4, |x2| <= 0.09.)"""
    a = (U + xi_bound) / M
    return 30 * a * dt * dt, 6 * a * dt


PERTURBED = [("friction", ()), ("harmonic", ())] + [
    ("binary", (f"plant.perturbation.binary.seed={s}", f"plant.perturbation.binary.switching={w}"))
    for s in range(4)
    for w in ("poisson", "periodic")
]


@pytest.mark.parametrize("period_us", [1000, 500])
@pytest.mark.parametrize("name, extra", PERTURBED)
def test_perturbed_runs_converge_and_stay_near_the_origin(name, extra, period_us):
    sc = scenario(name, "duration_s=4", f"plant.period_us={period_us}",
                  f"controller.period_us={period_us}", *extra)
    assert sc.plant.perturbation_bound == pytest.approx(0.5)
    r = simulate(sc)
    m = metrics(r, tol=1e-2)
    assert m["settling_time_s"] is not None and m["settling_time_s"] < 2.0
    late = r.t >= 2.0
    bx1, bx2 = _neighbourhood(0.5, r.dt)
    assert np.abs(r.x1[late]).max() <= bx1
    assert np.abs(r.x2[late]).max() <= bx2
    assert np.abs(r.xi).max() <= 0.5 + 1e-12


def test_friction_saturates_while_moving_and_is_continuous():
    r = simulate(scenario("friction"))
    moving = np.abs(r.x2) > 0.5
    np.testing.assert_allclose(r.xi[moving], -0.5 * np.sign(r.x2[moving]), rtol=1e-6)
    # continuous through every velocity reversal: xi over tick k is the Dahl force after the
    # displacement x_k - x_(k-1), and moves by at most 2*sigma*|dx| (never the 2*Fc jump)
    sigma = 1.0e4
    dxi = np.abs(np.diff(r.xi))
    dx = np.abs(np.diff(r.x))
    assert np.all(dxi <= 2 * sigma * dx + 1e-12)
    assert np.count_nonzero(np.diff(np.sign(r.x2[r.t > 1.0])) != 0) > 50  # many reversals


def test_binary_perturbation_forces_reaching_and_twisting_phases():
    r = simulate(scenario("binary"))
    k0 = first_reach(r)
    seen = set(r.regime[k0:].tolist())
    assert {Regime.SLIDING, Regime.TWISTING} <= seen


# ------------------------------------------------------------------------------- measurement, set point
def test_controller_sees_the_quantised_encoder():
    sc = scenario("none", "plant.encoder.counts_per_unit=1000", "plant.encoder.velocity=difference")
    r = simulate(sc)
    q = r.x1_meas * 1000
    np.testing.assert_allclose(q, np.round(q), atol=1e-6)
    assert not np.array_equal(r.x1_meas, r.x1)
    m = metrics(r, tol=1e-2)
    assert m["settling_time_s"] is not None
    assert np.abs(r.x1[r.t > 1.5]).max() < 5e-3  # a few counts


def test_set_point_shift():
    sc = scenario("none", "controller.setpoint.position=0.5", "plant.initial.position=-0.5")
    r = simulate(sc)
    assert r.x1[0] == pytest.approx(-1.0)
    assert r.x[-1] == pytest.approx(0.5, abs=1e-4)
    m = metrics(r)
    assert m["time_optimal_s"] == pytest.approx(T_OPT)
    assert m["settling_time_s"] < 1.1 * T_OPT


def test_velocity_set_point_is_a_ramp():
    sc = scenario("none", "controller.setpoint.velocity=0.2", "plant.initial.velocity=0.2",
                  "duration_s=3")
    r = simulate(sc)
    assert np.abs(r.x2[r.t > 2.0]).max() < 0.1
    assert np.abs(r.x1[r.t > 2.0]).max() < 1e-3
    assert metrics(r)["time_optimal_s"] == pytest.approx(T_OPT)  # at rest relative to the ramp


def test_velocity_set_point_from_rest_settles_onto_the_moving_reference():
    """The issue's case, v_ref = 0.1 from (-1, 0): x1 -> 0 while x itself tracks p + v t (the
    axis moves on; a constant x_ref = p would call that 'not settled'); batch = scalar."""
    sc = scenario("none", "controller.setpoint.position=0.05", "controller.setpoint.velocity=0.1")
    r = simulate(sc)
    m = metrics(r)
    assert m["settling_time_s"] is not None and m["final_abs_x1"] < 1e-3
    assert m["time_optimal_s"] is None  # x2(0) = -v_ref: not at rest relative to the ramp
    late = r.t > 1.5
    np.testing.assert_allclose(r.x[late], 0.05 + 0.1 * r.t[late], atol=1e-3)
    assert np.array_equal(r.x1, r.x - (0.05 + 0.1 * r.t))
    assert np.array_equal(r.x2, r.v - 0.1)
    b = simulate_batch(sc)
    _compare(b, 0, r)
    assert {k: batch_metrics(b)[0][k] for k in METRIC_KEYS} == m


# ------------------------------------------------------------------------------- metrics
def test_metrics_keys_types_and_json():
    m = metrics(simulate(scenario("friction")))
    assert set(METRIC_KEYS) <= set(m)
    json.dumps(m, allow_nan=False)
    assert m["scenario"] == "friction" and m["alpha"] == 0.6 and m["law"] == "otsm"
    assert isinstance(m["switches"], int) and m["switches"] > 0
    assert m["max_abs_u"] == 1.0
    assert 0.0 <= m["final_abs_x1"] < 1e-3
    assert m["settling_ratio"] == pytest.approx(m["settling_time_s"] / m["time_optimal_s"])


def test_metrics_edge_cases():
    m = metrics(simulate(scenario("none", "duration_s=0.2")))
    assert m["settling_time_s"] is None and m["settling_ratio"] is None
    assert m["regime"] == "reaching"  # s never reached 0 in 0.2 s
    m = metrics(simulate(scenario("none", "plant.initial.velocity=1.0")))
    assert m["time_optimal_s"] is None
    m = metrics(simulate(scenario("none", "plant.initial.position=0.0")))
    assert m["settling_time_s"] == 0.0 and m["time_optimal_s"] == 0.0
    with pytest.raises(ValueError, match="tol"):
        metrics(simulate(scenario("none", "duration_s=0.01")), tol=0.0)


@pytest.mark.parametrize("kind", ["tsm", "ntsm", "bang_bang"])
def test_other_laws_run_bounded(kind):
    r = simulate(scenario("none", f"controller.law.kind={kind}", "controller.law.beta=5.0"))
    assert np.all(np.abs(r.u) <= U)
    m = metrics(r)
    assert m["law"] == kind
    if kind == "bang_bang":
        assert m["settling_time_s"] < 1.05 * T_OPT
        assert m["alpha"] == 0.5


# ------------------------------------------------------------------------------- batch
def _compare(batch, i, r, exact=True):
    tr = batch.trajectory(i)
    for k in ("x", "v", "s", "u", "u_applied", "xi", "x1", "x2", "x1_meas", "x2_meas"):
        a, b = getattr(tr, k), getattr(r, k)
        if exact:
            np.testing.assert_array_equal(a, b, err_msg=k)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=k)
    if exact:
        np.testing.assert_array_equal(tr.regime, r.regime)
    else:
        assert np.mean(tr.regime == r.regime) > 0.99


@pytest.mark.parametrize("name", ["none", "harmonic", "binary", "friction"])
def test_batch_alpha_sweep_agrees_with_scalar(name):
    sc = scenario(name)
    alphas = [0.3, 0.5, 0.6, 1.0]
    b = simulate_batch(sc, alphas=alphas)
    bm = batch_metrics(b)
    for i, a in enumerate(alphas):
        r = simulate(with_alpha(sc, a))
        # friction: numpy's and libm's exp may differ in the last bit
        _compare(b, i, r, exact=name != "friction")
        m = metrics(r)
        for k in METRIC_KEYS:
            if k == "final_abs_x1":
                assert bm[i][k] == pytest.approx(m[k], rel=1e-9, abs=1e-15)
            else:
                assert bm[i][k] == m[k], k


@pytest.mark.parametrize(
    "extra",
    [
        (),
        ("plant.integrator=zoh",),
        ("controller.law.kind=bang_bang",),
        ("controller.law.kind=tsm", "controller.law.beta=4.0"),
        ("controller.law.kind=ntsm", "controller.law.beta=4.0"),
        ("controller.setpoint.position=0.25", "controller.setpoint.velocity=0.1"),
        ("plant.encoder.counts_per_unit=2000", "plant.encoder.velocity=filtered"),
        ("controller.force_bound=1.5",),
    ],
)
def test_batch_initial_state_sweep_agrees_with_scalar(extra):
    sc = scenario("none", *extra)
    x0 = np.array([-1.5, -0.2, 0.0, 0.7])
    v0 = np.array([0.0, 1.0, -0.5, 0.0])
    b = simulate_batch(sc, x0=x0, v0=v0)
    bm = batch_metrics(b)
    for i in range(len(x0)):
        sci = dataclasses.replace(
            sc, plant=dataclasses.replace(sc.plant, initial_position=float(x0[i]),
                                          initial_velocity=float(v0[i])))
        r = simulate(sci)
        # NTSM: numpy's and libm's pow may differ in the last bit; everything else is IEEE exact
        _compare(b, i, r, exact="controller.law.kind=ntsm" not in extra)
        m = metrics(r)
        assert {k: bm[i][k] for k in METRIC_KEYS} == m
        assert bm[i]["x0"] == x0[i] and bm[i]["v0"] == v0[i]


def test_batch_without_recording_has_the_same_metrics():
    sc = scenario("binary")
    a = batch_metrics(simulate_batch(sc, alphas=[0.4, 0.6, 0.9], record=True))
    b = batch_metrics(simulate_batch(sc, alphas=[0.4, 0.6, 0.9], record=False))
    assert a == b
    with pytest.raises(ValueError, match="record"):
        simulate_batch(sc, alphas=[0.6], record=False).trajectory(0)


@pytest.mark.parametrize("name", ["none", "friction", "binary"])
def test_without_regime_tracking_only_the_regime_is_missing(name):
    sc = scenario(name)
    full = metrics(simulate(sc))
    fast = metrics(simulate(sc, regime=False))
    assert fast.pop("regime") is None
    full.pop("regime")
    assert fast == full
    alphas = [0.3, 0.6, 1.0]
    bfull = batch_metrics(simulate_batch(sc, alphas=alphas, record=False))
    bfast = simulate_batch(sc, alphas=alphas, record=False, regime=False)
    assert bfast.regime is None
    for a, b in zip(bfull, batch_metrics(bfast), strict=True):
        assert b.pop("regime") is None
        a.pop("regime")
        if name == "friction":
            assert b.pop("final_abs_x1") == pytest.approx(a.pop("final_abs_x1"), rel=1e-9)
        assert a == b


def test_batch_input_validation():
    sc = scenario("none")
    with pytest.raises(ValueError, match="sizes"):
        simulate_batch(sc, alphas=[0.5, 0.6], x0=[0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="otsm"):
        simulate_batch(scenario("none", "controller.law.kind=tsm"), alphas=[0.5])
    with pytest.raises(ValueError, match="finite"):
        simulate_batch(sc, x0=[np.nan])

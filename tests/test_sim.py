"""Closed-loop behaviour of the offline simulator (otsm_tools.sim.engine).

Reference example (paper): m = 0.1, U = 1, start (-1, 0), 1 kHz forward Euler.  Time-optimal
settling from rest: T = 2*sqrt(m*|x1(0)|/U) = 0.632 s.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys

import numpy as np
import pytest

from otsm_rt.config import list_scenarios, load_scenario
from otsm_rt.regime import DEFAULT_HOLD_FACTOR, Regime, regime_series
from otsm_tools.sim.engine import (
    BACKEND_ENV,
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
def _numba_or_skip() -> None:
    """The kernel's tests: skipped where numba is missing, a failure under CI=true (CI installs
    ``.[all]``, which has the ``fast`` extra: both backends are tested there)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail("CI=true and numba is not installed: the batch kernel is not tested")
        pytest.skip("numba is not installed (pip install 'otsm-rt[fast]')")


@pytest.fixture(params=["auto", "numpy"])
def sim_backend(request, monkeypatch):
    """A batch test runs twice: ``auto`` (the compiled kernel wherever it covers the scenario)
    and the numpy fallback, forced by the environment variable as a user would."""
    if request.param == "auto":
        _numba_or_skip()
    monkeypatch.setenv(BACKEND_ENV, request.param)
    return request.param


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
@pytest.mark.usefixtures("sim_backend")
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
@pytest.mark.usefixtures("sim_backend")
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


@pytest.mark.usefixtures("sim_backend")
def test_batch_without_recording_has_the_same_metrics():
    sc = scenario("binary")
    a = batch_metrics(simulate_batch(sc, alphas=[0.4, 0.6, 0.9], record=True))
    b = batch_metrics(simulate_batch(sc, alphas=[0.4, 0.6, 0.9], record=False))
    assert a == b
    with pytest.raises(ValueError, match="record"):
        simulate_batch(sc, alphas=[0.6], record=False).trajectory(0)


@pytest.mark.parametrize("name", ["none", "friction", "binary"])
@pytest.mark.usefixtures("sim_backend")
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


# ------------------------------------------------------------- batch backends: kernel, numpy
BACKENDS = ["numba", "numpy"]
# a sample of starts: both sides of the origin, at rest and moving, the origin itself (s = 0)
SAMPLE_X0 = np.array([-1.7, -1.0, -0.35, 0.0, 0.0, 0.6, 1.3])
SAMPLE_V0 = np.array([0.0, 0.0, 0.4, 0.0, -0.3, -0.5, 0.0])
STATES = ("x", "v", "s", "u", "u_applied", "xi", "x1", "x2", "x1_meas", "x2_meas")


def _friction(sc) -> bool:
    """Dahl friction calls exp, which each path takes from elsewhere (libm, numpy, the kernel's
    own): the states then agree within 1e-12, not bit for bit."""
    return any(type(p).__name__ == "FrictionConfig" for p in sc.plant.perturbations)


def _assert_states(a, b, exact: bool, what: str) -> None:
    if exact:
        np.testing.assert_array_equal(a, b, err_msg=what)
    else:
        np.testing.assert_allclose(a, b, rtol=0.0, atol=1e-12, err_msg=what)


def _started(sc, x0: float, v0: float):
    return dataclasses.replace(sc, plant=dataclasses.replace(
        sc.plant, initial_position=float(x0), initial_velocity=float(v0)))


# every shipped scenario, and what else the kernel covers: time-only terms after the friction
# term, the encoder's quantisation and difference velocity, the bang-bang law, the exact
# integrator, a moving set point
CASES = {name: (name, ()) for name in list_scenarios()} | {
    "friction+harmonic+constant+difference_encoder": ("friction", (
        "plant.perturbation.harmonic.amplitude=0.2", "plant.perturbation.harmonic.omega=15",
        "plant.perturbation.constant.value=0.1", "plant.encoder.counts_per_unit=5000",
        "plant.encoder.velocity=difference")),
    "binary+bang_bang+zoh+setpoint": ("binary", (
        "controller.law.kind=bang_bang", "plant.integrator=zoh",
        "controller.setpoint.position=0.3", "controller.setpoint.velocity=-0.05")),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(CASES))
def test_each_backend_equals_the_per_step_loop(case, backend):
    """Same regime at every step, same settling time and metrics, states within 1e-12 (bit
    for bit without friction) as the per-step loop the daemon's objects run."""
    if backend == "numba":
        _numba_or_skip()
    name, overrides = CASES[case]
    sc = scenario(name, *overrides)
    b = simulate_batch(sc, x0=SAMPLE_X0, v0=SAMPLE_V0, backend=backend)
    assert b.backend == backend
    exact = not _friction(sc)
    bm = batch_metrics(b)
    for i in range(b.n):
        r = simulate(_started(sc, SAMPLE_X0[i], SAMPLE_V0[i]))
        tr = b.trajectory(i)
        np.testing.assert_array_equal(tr.regime, r.regime, err_msg=f"{name} trajectory {i}")
        for k in STATES:
            _assert_states(getattr(tr, k), getattr(r, k), exact, f"{name} trajectory {i}: {k}")
        m = metrics(r)
        assert bm[i]["final_abs_x1"] == pytest.approx(m.pop("final_abs_x1"), rel=0, abs=1e-12)
        assert {k: bm[i][k] for k in m} == m
    if not overrides:
        assert {m["regime"] for m in bm} >= {"sliding" if "alpha03" not in name else "twisting"}


@pytest.mark.parametrize("name", list_scenarios())
def test_the_kernel_and_the_numpy_fallback_agree_on_a_large_batch(name):
    """The two backends on the same 1,500 trajectories (an alpha sweep crossed with starts):
    the whole regime history, settling, switches, metrics; on 48 of them every recorded state."""
    _numba_or_skip()
    sc = scenario(name)
    n = 1500
    rng = np.random.default_rng(7)
    kw = {"alphas": np.linspace(0.1, 1.0, n), "x0": rng.uniform(-2.0, 2.0, n),
          "v0": rng.uniform(-1.0, 1.0, n) * (rng.random(n) < 0.5)}
    fast = simulate_batch(sc, record=False, backend="numba", **kw)
    slow = simulate_batch(sc, record=False, backend="numpy", **kw)
    assert (fast.backend, slow.backend) == ("numba", "numpy")
    np.testing.assert_array_equal(fast.regime, slow.regime)
    assert len(np.unique(fast.regime)) == 5  # every regime occurs: a meaningful comparison
    np.testing.assert_array_equal(fast.last_outside, slow.last_outside)
    np.testing.assert_array_equal(fast.switches, slow.switches)
    np.testing.assert_array_equal(fast.max_abs_u, slow.max_abs_u)
    exact = not _friction(sc)
    _assert_states(fast.final_abs_x1, slow.final_abs_x1, exact, "final_abs_x1")
    fm, sm = batch_metrics(fast), batch_metrics(slow)
    for a, b in zip(fm, sm, strict=True):
        assert a.pop("final_abs_x1") == pytest.approx(b.pop("final_abs_x1"), rel=0, abs=1e-12)
    assert fm == sm
    few = {k: v[::32] for k, v in kw.items()}
    fast = simulate_batch(sc, backend="numba", **few)
    slow = simulate_batch(sc, backend="numpy", **few)
    for k in STATES:
        _assert_states(fast.arrays[k], slow.arrays[k], exact, k)
    np.testing.assert_array_equal(fast.regime, slow.regime)


@pytest.mark.parametrize("s_floor", [0.0, 1e-3])
@pytest.mark.parametrize("relay", [True, False])
def test_the_kernel_tracker_matches_the_scalar_tracker_sample_for_sample(relay, s_floor):
    """The kernel's regime tracker on arbitrary s (exact zeros, NaN) and u, not only on what
    a simulation produces: the same regime as RegimeTracker at every sample."""
    _numba_or_skip()
    from support.signals import random_walks as _random_walks

    from otsm_tools.sim import kernels

    s = _random_walks(3, 24, 1500)
    u = -np.nan_to_num(np.sign(s), nan=0.0)
    if not relay:  # a u that does not follow s exactly (like bang-bang on its curve)
        rng = np.random.default_rng(13)
        flip = rng.random(s.shape) < 0.05
        u[flip] = rng.choice([-1.0, 0.0, 1.0], size=flip.sum())
    window = 37
    codes = np.array([Regime.UNKNOWN, Regime.REACHING, Regime.SLIDING, Regime.TWISTING,
                      Regime.TIME_OPTIMAL], dtype=np.int8)
    got = kernels.tracker_series(np.ascontiguousarray(s.T), np.ascontiguousarray(u.T, np.int64),
                                 window, DEFAULT_HOLD_FACTOR, s_floor, codes)
    for i in range(s.shape[0]):
        want = regime_series(s[i], u[i], window=window, s_floor=s_floor)
        np.testing.assert_array_equal(got[:, i], want, err_msg=f"trajectory {i}")
    assert len(set(got.ravel().tolist())) == 5


def test_the_kernels_exp_is_within_one_ulp_of_libm():
    _numba_or_skip()
    from otsm_tools.sim.kernels import exp_neg

    rng = np.random.default_rng(5)
    xs = np.concatenate([-rng.random(2000) * 50.0, -rng.random(300) * 1e-6,
                         -rng.random(300) * 700.0, [-0.5 * math.log(2), -math.log(2), -1e-300]])
    for x in xs.tolist():
        want = math.exp(x)
        assert abs(exp_neg(x) - want) <= math.ulp(want), x
    assert exp_neg(-0.0) == 1.0 and exp_neg(0.0) == 1.0  # dx = 0 leaves the friction force as is
    assert exp_neg(-700.5) == 0.0 and exp_neg(-math.inf) == 0.0 and exp_neg(-1e300) == 0.0
    assert math.isnan(exp_neg(math.nan))


def test_backend_choice(monkeypatch):
    sc = scenario("none")
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    assert simulate_batch(sc, x0=[0.5], backend="numpy").backend == "numpy"
    with pytest.raises(ValueError, match="backend must be one of"):
        simulate_batch(sc, x0=[0.5], backend="fortran")
    monkeypatch.setenv(BACKEND_ENV, "numpy")
    assert simulate_batch(sc, x0=[0.5]).backend == "numpy"
    monkeypatch.setenv(BACKEND_ENV, "gpu")
    with pytest.raises(ValueError, match=BACKEND_ENV):
        simulate_batch(sc, x0=[0.5])
    monkeypatch.delenv(BACKEND_ENV)
    # what the kernel does not cover runs on numpy under auto, and is refused when asked for
    for overrides, why in (
        (("controller.law.kind=tsm", "controller.law.beta=4.0"), "law 'tsm'"),
        (("plant.encoder.position_noise=1e-4",), "noise"),
    ):
        other = scenario("none", *overrides)
        assert simulate_batch(other, x0=[0.5]).backend == "numpy"
        with pytest.raises(ValueError, match=why):
            simulate_batch(other, x0=[0.5], backend="numba")
    # without numba: auto falls back, an explicit request says how to install it
    monkeypatch.setitem(sys.modules, "numba", None)
    assert simulate_batch(sc, x0=[0.5]).backend == "numpy"
    with pytest.raises(ValueError, match=r"otsm-rt\[fast\]"):
        simulate_batch(sc, x0=[0.5], backend="numba")


def test_auto_picks_the_kernel_where_numba_is_installed(monkeypatch):
    _numba_or_skip()
    monkeypatch.delenv(BACKEND_ENV, raising=False)
    assert simulate_batch(scenario("friction"), x0=[0.5]).backend == "numba"


def test_the_simulator_imports_numba_only_when_a_batch_runs():
    """The kernel's import (numba, ~0.3 s) is paid by the first batch, not by every process
    that imports the simulator or its CLI."""
    from support.interp import modules_after

    mods = modules_after("import otsm_tools.sim.engine, otsm_tools.sim.cli")
    assert "otsm_tools.sim.engine" in mods
    assert not {m for m in mods if m.split(".")[0] in ("numba", "llvmlite")}
    assert "otsm_tools.sim.kernels" not in mods

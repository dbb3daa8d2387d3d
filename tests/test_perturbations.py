"""Perturbations xi(t, x, v): Dahl friction, harmonic, random binary, constant, sums."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt.config import BinaryConfig, ConstantConfig, FrictionConfig, HarmonicConfig
from plant_emulator.perturbations import (
    Constant,
    DahlFriction,
    Harmonic,
    PerturbationSum,
    RandomBinary,
    build_perturbation,
)

FC, SIGMA = 0.5, 1.0e4


def _drive(fr: DahlFriction, xs) -> np.ndarray:
    """Apply the positions xs tick by tick; return the friction force after each."""
    out = []
    for k, x in enumerate(xs):
        fr.step(k * 1e-3, float(x), 0.0, 1e-3)
        out.append(fr.force)
    return np.array(out)


# ------------------------------------------------------------------------------- Dahl
def test_dahl_saturates_at_coulomb_for_sustained_motion():
    fr = DahlFriction(FC, SIGMA)
    f = _drive(fr, np.linspace(0.0, 0.05, 501))  # 1e-4 per tick, 2 presliding lengths
    assert f[-1] == pytest.approx(FC, rel=1e-9)
    assert fr.value(0.0, 0.05, 1.0, 1e-3) == pytest.approx(-FC, rel=1e-9)  # xi = -F
    f = _drive(fr, np.linspace(0.05, -0.05, 1001))
    assert f[-1] == pytest.approx(-FC, rel=1e-9)
    # the approach is exponential in the displacement with length Fc/sigma
    fr2 = DahlFriction(FC, SIGMA)
    _drive(fr2, [0.0, FC / SIGMA])
    assert fr2.force == pytest.approx(FC * (1 - math.exp(-1.0)), rel=1e-12)


def test_dahl_presliding_is_a_spring_of_stiffness_sigma():
    fr = DahlFriction(FC, SIGMA)
    dx = 1e-9
    _drive(fr, [0.0, dx])
    assert fr.force == pytest.approx(SIGMA * dx, rel=1e-4)


def test_dahl_is_continuous_through_zero_velocity():
    """A velocity reversal moves F by at most ~2*sigma*|dx| per tick (no jump), while signum
    Coulomb friction would jump by 2*Fc."""
    fr = DahlFriction(FC, SIGMA)
    t = np.arange(0, 2.0, 1e-3)
    xs = 0.01 * np.sin(2 * np.pi * 2 * t)  # sliding, reversing four times
    f = _drive(fr, xs)
    dx = np.abs(np.diff(xs))
    df = np.abs(np.diff(f))
    assert np.all(df <= 2 * SIGMA * dx + 1e-12)
    rev = np.flatnonzero(np.sign(np.diff(xs))[1:] != np.sign(np.diff(xs))[:-1]) + 1
    assert rev.size >= 3
    assert np.max(df[rev]) < 0.1 * 2 * FC
    # while sliding it is at +-Fc, opposing the motion
    v = np.gradient(xs)
    sliding = (np.abs(v) > 0.5 * np.abs(v).max()) & (t > 0.02)  # after the start-up ramp
    np.testing.assert_allclose(f[sliding], FC * np.sign(v[sliding]), rtol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6), min_size=1, max_size=60),
       st.floats(1e-3, 1e9), st.floats(1e-6, 10.0))
def test_dahl_never_exceeds_coulomb_whatever_the_step(xs, sigma, fc):
    fr = DahlFriction(fc, sigma)
    for k, x in enumerate(xs):
        xi = fr.step(k * 1e-3, x, 0.0, 1e-3)
        assert abs(xi) <= fc * (1 + 1e-12)
        assert not math.isnan(xi)


def test_dahl_per_tick_solution_is_exact_in_the_displacement():
    # one big step == many small steps in the same direction (the exact solution composes)
    a = DahlFriction(FC, SIGMA)
    b = DahlFriction(FC, SIGMA)
    _drive(a, [0.0, 3e-5])
    _drive(b, np.linspace(0.0, 3e-5, 301))
    assert a.force == pytest.approx(b.force, rel=1e-12)


def test_dahl_ignores_a_nan_position():
    fr = DahlFriction(FC, SIGMA)
    _drive(fr, [0.0, 1e-4])
    f = fr.force
    assert fr.step(0.0, math.nan, 0.0, 1e-3) == -f  # holds the last force
    assert fr.force == f
    fr.step(0.0, 1e-4, 0.0, 1e-3)
    assert fr.force == f


def test_dahl_batch_matches_scalar():
    rng = np.random.default_rng(0)
    xs = np.cumsum(rng.normal(size=(300, 3)) * 1e-4, axis=0)
    scal = [DahlFriction(FC, SIGMA) for _ in range(3)]
    batch = scal[0].batch(3)
    for k in range(300):
        xb = batch.step(k * 1e-3, xs[k], np.zeros(3), 1e-3)
        for i in range(3):
            assert scal[i].step(k * 1e-3, float(xs[k, i]), 0.0, 1e-3) == pytest.approx(
                xb[i], rel=1e-12, abs=1e-15)


def test_dahl_batch_nan_row_holds_its_force():
    b = DahlFriction(FC, SIGMA).batch(2)
    b.step(0.0, np.array([0.0, 0.0]), np.zeros(2), 1e-3)
    xi = b.step(1e-3, np.array([1e-4, 1e-4]), np.zeros(2), 1e-3)
    xi2 = b.step(2e-3, np.array([np.nan, 2e-4]), np.zeros(2), 1e-3)
    assert xi2[0] == xi[0] and not np.isnan(xi2).any()
    assert xi2[1] < xi[1]  # kept sliding: friction grew towards Fc (xi = -F)
    assert b.force[0] == -xi[0]


# ------------------------------------------------------------------------------- harmonic, constant
def test_harmonic_and_constant():
    h = Harmonic(0.5, 20.0, 0.3)
    for t in (0.0, 0.1, 1.234):
        assert h.step(t, 0.0, 0.0, 1e-3) == pytest.approx(0.5 * math.sin(20 * t + 0.3))
    assert h.bound == 0.5 and Harmonic(-0.7, 1.0).bound == 0.7
    c = Constant(-0.2)
    assert c.value(5.0, 1.0, 1.0, 1e-3) == -0.2 and c.bound == 0.2


# ------------------------------------------------------------------------------- random binary
@pytest.mark.parametrize("switching", ["poisson", "periodic"])
def test_binary_values_seed_and_realisation(switching):
    a = RandomBinary(0.5, switching, 0.1, seed=3)
    b = RandomBinary(0.5, switching, 0.1, seed=3)
    c = RandomBinary(0.5, switching, 0.1, seed=4)
    t = np.arange(0, 20.0, 1e-3)
    va = np.array([a.step(x) for x in t])
    vb = np.array([b.step(x) for x in t])
    vc = np.array([c.step(x) for x in t])
    assert set(np.unique(va)) == {-0.5, 0.5}
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, vc)
    # a deterministic function of time: another sampling rate sees the same signal
    d = RandomBinary(0.5, switching, 0.1, seed=3)
    t2 = np.arange(0, 20.0, 0.37e-3)
    vd = np.array([d.step(x) for x in t2])
    np.testing.assert_array_equal(vd, [a.value(x) for x in t2])
    a.reset()
    assert a.step(0.0) == va[0]


def test_binary_history_is_bounded_for_a_long_run():
    b = RandomBinary(0.5, "poisson", 0.001, seed=1)
    ref = RandomBinary(0.5, "poisson", 0.001, seed=1)
    want = [ref.value(k * 1e-3) for k in range(0, 60000, 7)]
    got = []
    for k in range(60000):  # ~60000 events
        v = b.step(k * 1e-3)
        if k % 7 == 0:
            got.append(v)
    assert got == want
    assert len(b._times) < 2 * RandomBinary._TRIM + RandomBinary._CHUNK
    with pytest.raises(ValueError, match="before"):
        b.value(0.0)


def test_binary_poisson_mean_hold():
    b = RandomBinary(0.5, "poisson", 0.1, seed=11)
    times = np.array(b.switch_times(400.0))
    gaps = np.diff(times)
    assert gaps.mean() == pytest.approx(0.1, rel=0.05)  # ~4000 events
    assert gaps.std() == pytest.approx(0.1, rel=0.1)  # exponential: std == mean
    t = times[:50] + 1e-9
    v = [b.value(x) for x in t]
    assert all(v[i] == -v[i + 1] for i in range(len(v) - 1))  # flips at each event


def test_binary_periodic_switches_only_on_the_grid():
    b = RandomBinary(0.5, "periodic", 0.05, seed=2)
    t = np.arange(0, 10.0, 1e-3)
    v = np.array([b.step(x) for x in t])
    changes = t[1:][np.diff(v) != 0]
    k = changes / 0.05
    np.testing.assert_allclose(k, np.round(k), atol=0.03)
    assert 0.3 < np.mean(v > 0) < 0.7


# ------------------------------------------------------------------------------- sums, build
def test_sum_bound_and_value():
    p = DahlFriction(0.2, SIGMA) + Harmonic(0.1, 3.0) + Constant(0.05)
    assert isinstance(p, PerturbationSum) and len(p.terms) == 3
    assert p.bound == pytest.approx(0.35)
    x = 0.0
    for k in range(100):
        t = k * 1e-3
        x += 1e-3
        want = p.terms[0].value(t, x, 0, 1e-3) + 0.1 * math.sin(3 * t) + 0.05
        assert p.step(t, x, 0.0, 1e-3) == pytest.approx(want)


def test_build_from_config_dataclasses():
    cfgs = (FrictionConfig(coulomb=0.2, stiffness=5e3), HarmonicConfig(0.1, 20.0),
            BinaryConfig(0.15, "periodic", 0.05), ConstantConfig(0.05))
    p = build_perturbation(cfgs, seed=5)
    assert [type(t).__name__ for t in p.terms] == ["DahlFriction", "Harmonic", "RandomBinary",
                                                   "Constant"]
    assert p.bound == pytest.approx(sum(c.bound for c in cfgs))
    assert p.terms[0].stiffness == 5e3
    assert build_perturbation((), 0).bound == 0.0
    assert build_perturbation((), 0).step(0.0, 1.0, 1.0, 1e-3) == 0.0
    with pytest.raises(TypeError, match="str"):
        build_perturbation(("friction",), 0)


def test_build_seeds_binary_terms_reproducibly_and_independently():
    def realisation(cfgs, seed, idx=-1):
        p = build_perturbation(cfgs, seed)
        b = [t for t in p.terms if isinstance(t, RandomBinary)][idx]
        return [b.step(k * 1e-3) for k in range(3000)]

    only = (BinaryConfig(0.5),)
    assert realisation(only, 1) == realisation(only, 1)
    assert realisation(only, 1) != realisation(only, 2)
    # the term's own seed wins over the plant seed
    own = (BinaryConfig(0.5, seed=9),)
    assert realisation(own, 1) == realisation(own, 2)
    # adding a deterministic term does not change the binary realisation of the same index
    with_h = (BinaryConfig(0.5), HarmonicConfig(0.1, 1.0))
    assert realisation(with_h, 1, 0) == realisation(only, 1)

"""The plant m*x'' = u + xi (plant_emulator.plant) and the encoder model (encoder.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from otsm_rt.config import EncoderConfig, PlantConfig
from plant_emulator.encoder import Encoder
from plant_emulator.plant import Plant, PlantBatch, clamp_force


@pytest.mark.parametrize("dt", [1e-3, 2.5e-4, 0.0137])
@pytest.mark.parametrize("force", [0.7, -0.25])
def test_zoh_is_exact_for_a_constant_force(dt, force):
    m, x0, v0, n = 0.1, -1.0, 0.3, 2000
    p = Plant(m, 1.0, x0, v0, "zoh")
    for _ in range(n):
        p.step(force, 0.0, dt)
    t = n * dt
    a = force / m
    assert p.v == pytest.approx(v0 + a * t, rel=1e-12, abs=1e-12)
    assert p.x == pytest.approx(x0 + v0 * t + 0.5 * a * t * t, rel=1e-12, abs=1e-12)
    assert p.t == pytest.approx(t, rel=1e-12)


def test_zoh_splits_u_and_xi_the_same_way():
    a = Plant(0.2, 1.0, 0.0, 0.0, "zoh")
    b = Plant(0.2, 1.0, 0.0, 0.0, "zoh")
    for _ in range(100):
        a.step(0.5, 0.25, 1e-3)
        b.step(0.75, 0.0, 1e-3)
    assert a.x == pytest.approx(b.x, rel=1e-14) and a.v == pytest.approx(b.v, rel=1e-14)


def test_euler_is_forward_euler_and_first_order():
    m, dt, n, f = 0.1, 1e-3, 1000, 1.0
    p = Plant(m, 1.0, 0.0, 0.0, "euler")
    for _ in range(n):
        p.step(f, 0.0, dt)
    a = f / m
    # forward Euler's own closed form: x_n = a*dt^2*n(n-1)/2, v_n = a*dt*n
    assert p.v == pytest.approx(a * dt * n, rel=1e-12)
    assert p.x == pytest.approx(a * dt * dt * n * (n - 1) / 2, rel=1e-12)
    # ... which lags the exact solution by a*dt*t/2 (first order in dt)
    t = n * dt
    assert 0.5 * a * t * t - p.x == pytest.approx(0.5 * a * dt * t, rel=1e-9)


def test_actuator_clamp():
    p = Plant(0.1, 1.0, 0.0, 0.0, "zoh")
    assert p.step(10.0, 0.0, 1e-3) == 1.0
    assert p.step(-math.inf, 0.0, 1e-3) == -1.0
    assert p.step(math.nan, 0.0, 1e-3) == 0.0
    assert p.step(0.3, 0.0, 1e-3) == 0.3
    assert clamp_force(math.nan, 2.0) == 0.0 and clamp_force(5.0, 2.0) == 2.0
    # the perturbation is not clamped: it is the world, not the actuator
    q = Plant(0.1, 1.0, 0.0, 0.0, "zoh")
    q.step(5.0, 3.0, 1e-3)
    assert q.v == pytest.approx((1.0 + 3.0) / 0.1 * 1e-3)


@settings(max_examples=40, deadline=None)
@given(
    integ=st.sampled_from(["zoh", "euler"]),
    seed=st.integers(0, 2**31),
    bound=st.floats(0.1, 10.0),
)
def test_batch_plant_is_bit_identical_to_scalar(integ, seed, bound):
    rng = np.random.default_rng(seed)
    n, steps, dt = 5, 200, 1e-3
    x0 = rng.normal(size=n)
    v0 = rng.normal(size=n)
    batch = PlantBatch(0.3, bound, x0, v0, integ)
    scal = [Plant(0.3, bound, x0[i], v0[i], integ) for i in range(n)]
    for _ in range(steps):
        u = rng.normal(size=n) * 2 * bound
        u[rng.random(n) < 0.05] = np.nan
        xi = rng.normal(size=n) * 0.3
        ua = batch.step(u, xi, dt)
        for i, p in enumerate(scal):
            assert p.step(float(u[i]), float(xi[i]), dt) == ua[i]
    assert [p.x for p in scal] == batch.x.tolist()
    assert [p.v for p in scal] == batch.v.tolist()


def test_from_config_and_validation():
    p = Plant.from_config(PlantConfig(initial_position=0.5, initial_velocity=-1.0,
                                      integrator="euler"))
    assert (p.x, p.v, p.integrator, p.mass) == (0.5, -1.0, "euler", 0.1)
    with pytest.raises(ValueError, match="mass"):
        Plant(0.0, 1.0)
    with pytest.raises(ValueError, match="force_bound"):
        Plant(0.1, math.nan)
    with pytest.raises(ValueError, match="integrator"):
        Plant(0.1, 1.0, integrator="rk4")


# ------------------------------------------------------------------------------- encoder
def test_ideal_encoder_is_transparent():
    e = Encoder()
    assert e.ideal
    assert e.measure(0.123456789, -2.5, 1e-3) == (0.123456789, -2.5)


def test_quantisation_rounds_to_counts():
    e = Encoder(counts_per_unit=1000.0)
    for x in (0.0, 0.0004, 0.0005, -0.0016, 1.23449, 12345.6789):
        p, _ = e.measure(x, 0.0, 1e-3)
        assert p == pytest.approx(math.floor(x * 1000 + 0.5) / 1000, abs=1e-15)
        assert abs(p - x) <= 0.5e-3 + 1e-15
    # non-finite positions pass through (the codec rejects them)
    assert math.isnan(e.measure(math.nan, 0.0, 1e-3)[0])
    assert e.measure(math.inf, 0.0, 1e-3)[0] == math.inf


def test_difference_velocity_is_exact_for_linear_motion():
    dt, v = 1e-3, 0.75
    e = Encoder(velocity="difference")
    got = [e.measure(0.2 + v * k * dt, v, dt)[1] for k in range(50)]
    assert got[0] == 0.0  # no previous sample yet
    np.testing.assert_allclose(got[1:], v, rtol=1e-9)


def test_filtered_velocity_is_a_first_order_lag():
    dt, tau, v = 1e-3, 0.005, 2.0
    e = Encoder(velocity="filtered", filter_tau_s=tau)
    y = [e.measure(v * k * dt, v, dt)[1] for k in range(200)]
    # the difference is v from the second sample on; the filter approaches it as 1 - exp(-t/tau)
    for k in (5, 10, 25, 50):
        assert y[k] == pytest.approx(v * (1 - math.exp(-(k * dt) / tau)), rel=1e-9)
    assert y[-1] == pytest.approx(v, rel=1e-12)


def test_noise_is_seeded_and_has_the_configured_spread():
    def run(seed):
        e = Encoder(position_noise=1e-3, velocity_noise=0.05, seed=seed)
        return np.array([e.measure(1.0, 2.0, 1e-3) for _ in range(20000)])

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a[:, 0]) == pytest.approx(1e-3, rel=0.03)
    assert np.std(a[:, 1]) == pytest.approx(0.05, rel=0.03)
    assert np.mean(a[:, 0]) == pytest.approx(1.0, abs=5e-5)
    e = Encoder(position_noise=1e-3, seed=7)
    e.measure(0.0, 0.0, 1e-3)
    e.reset()
    assert e.measure(1.0, 2.0, 1e-3)[0] == a[0, 0]


def test_encoder_from_config_and_validation():
    e = Encoder.from_config(EncoderConfig(counts_per_unit=4096.0, velocity="difference"), 0)
    assert not e.ideal and e.counts_per_unit == 4096.0
    with pytest.raises(ValueError, match="velocity"):
        Encoder(velocity="magic")
    with pytest.raises(ValueError, match="counts_per_unit"):
        Encoder(counts_per_unit=-1.0)


@pytest.mark.parametrize("mode", ["true", "difference", "filtered"])
def test_batch_encoder_matches_scalar_without_noise(mode):
    rng = np.random.default_rng(3)
    n, dt = 4, 1e-3
    scal = [Encoder(counts_per_unit=500.0, velocity=mode) for _ in range(n)]
    batch = scal[0].batch(n)
    x = rng.normal(size=n)
    v = rng.normal(size=n)
    for _ in range(100):
        x = x + v * dt
        pb, vb = batch.measure(x, v, dt)
        for i, e in enumerate(scal):
            assert e.measure(float(x[i]), float(v[i]), dt) == (pb[i], vb[i])

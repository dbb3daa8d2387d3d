"""Control laws (otsm_rt.laws) and the regime classifier (otsm_rt.regime)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.signals import random_walks as _random_walks

from otsm_rt import codec, laws
from otsm_rt.config import ControllerConfig, LawConfig, SetpointConfig
from otsm_rt.controller import ControllerCore
from otsm_rt.laws import BangBangLaw, NtsmLaw, OtsmLaw, TsmLaw, make_law
from otsm_rt.regime import (
    Regime,
    RegimeTracker,
    RegimeTrackerBatch,
    classify_regime,
    regime_series,
)

ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True)
POS = st.floats(min_value=1e-6, max_value=1e6, allow_nan=False, allow_infinity=False)
ODD = st.integers(min_value=0, max_value=20).map(lambda k: 2 * k + 1)


@st.composite
def any_law(draw):
    kind = draw(st.sampled_from(laws.LAW_KINDS))
    mass, bound = draw(POS), draw(POS)
    if kind == "otsm":
        return OtsmLaw(draw(POS), mass, bound)
    if kind == "bang_bang":
        return BangBangLaw(mass, bound)
    if kind == "tsm":
        return TsmLaw(draw(POS), mass, bound)
    return NtsmLaw(draw(POS), draw(ODD), draw(ODD), mass, bound)


# ------------------------------------------------------------------------------- sign, shift
#: (s, sign(s)) with the laws' convention sign(0) = sign(-0) = sign(NaN) = 0.
SIGNS = [(0.0, 0.0), (-0.0, 0.0), (math.nan, 0.0), (2.5, 1.0), (-1e-300, -1.0), (3.0, 1.0),
         (math.inf, 1.0), (-math.inf, -1.0)]


@pytest.mark.parametrize("law", [OtsmLaw(0.6, 0.1, 2.0), BangBangLaw(0.1, 2.0),
                                 TsmLaw(1.0, 0.1, 2.0), NtsmLaw(1.0, 5, 3, 0.1, 2.0)],
                         ids=lambda law: law.kind)
def test_sign_is_zero_on_zero_and_nan(law):
    """u = -U sign(s), on the scalar and the array path, at states where s is exactly the value
    (x2 = 0: s = x1; for TSM x1 = 0: s = x2)."""
    values = np.array([v for v, _ in SIGNS])
    zeros = np.zeros_like(values)
    x1, x2 = (zeros, values) if law.kind == "tsm" else (values, zeros)
    for a, b, (value, sgn) in zip(x1.tolist(), x2.tolist(), SIGNS, strict=True):
        u, s = law.control(a, b)
        assert s == value or (math.isnan(s) and math.isnan(value))
        assert u == -2.0 * sgn
    np.testing.assert_array_equal(law.control_array(x1, x2)[0], [-2.0 * g for _, g in SIGNS])


def test_the_law_regulates_the_error_from_the_set_point():
    """The controller feeds the law (x - x_ref, v - v_ref), not the state: here the unshifted
    state would push the other way."""
    cfg = ControllerConfig(mass=0.1, force_bound=1.0, period_s=1e-3,
                           law=LawConfig(kind="otsm", alpha=0.6),
                           setpoint=SetpointConfig(position=2.0, velocity=0.25))
    core = ControllerCore(cfg, auto_enable=True)
    msg = codec.encode(codec.Encoder(position=1.5, velocity=-0.25, counter=0), cfg.node_id)
    x, v = codec.decode(msg).position, codec.decode(msg).velocity  # as the wire carries them
    (cmd,) = core.on_message(msg, 0.0)
    law = OtsmLaw(0.6, 0.1, 1.0)
    u, s = law.control(x - 2.0, v - 0.25)
    assert (x - 2.0, v - 0.25) == pytest.approx((-0.5, -0.5))
    assert core.last_s == s and codec.decode(cmd).force == u == 1.0
    assert law.control(x, v)[0] == -1.0


# ------------------------------------------------------------------------------- bounded output
@settings(max_examples=400, deadline=None)
@given(law=any_law(), x1=ANY_FLOAT, x2=ANY_FLOAT)
def test_output_bounded_never_nan_for_every_law_and_state(law, x1, x2):
    u, s = law.control(x1, x2)
    assert isinstance(u, float)
    assert not math.isnan(u)
    assert abs(u) <= law.force_bound
    assert u in (-law.force_bound, 0.0, law.force_bound)
    if math.isnan(x1) or math.isnan(x2):
        assert u == 0.0
    # the vectorised path gives the same command
    ua, sa = law.control_array(np.array([x1]), np.array([x2]))
    assert ua[0] == u
    assert not np.isnan(ua).any()


@settings(max_examples=150, deadline=None)
@given(
    law=any_law(),
    x1=st.lists(ANY_FLOAT, min_size=1, max_size=40),
    x2=st.lists(ANY_FLOAT, min_size=1, max_size=40),
)
def test_vectorised_output_bounded(law, x1, x2):
    n = min(len(x1), len(x2))
    u, s = law.control_array(np.array(x1[:n]), np.array(x2[:n]))
    assert u.shape == (n,)
    assert not np.isnan(u).any()
    assert np.all(np.abs(u) <= law.force_bound)


def test_hot_path_returns_plain_floats():
    for law in (OtsmLaw(0.6, 0.1, 1.0), TsmLaw(1.0, 0.1, 1.0), NtsmLaw(1.0, 5, 3, 0.1, 1.0),
                BangBangLaw(0.1, 1.0)):
        u, s = law.control(-0.3, 0.7)
        assert type(u) is float and type(s) is float


# ------------------------------------------------------------------------------- OTSM
def test_otsm_surface_and_direction():
    law = OtsmLaw(0.6, 0.1, 1.0)
    c = 0.6 * 0.1 / 1.0
    for x1, x2 in [(-1.0, 0.0), (0.2, -3.0), (0.0, 1.5), (-0.05, 1.0)]:
        u, s = law.control(x1, x2)
        assert s == pytest.approx(x1 + c * x2 * abs(x2), rel=1e-15, abs=1e-300)
        assert u == (-1.0 if s > 0 else 1.0 if s < 0 else 0.0)
    # exactly on the surface: u = 0 (sign(0) = 0), the only equilibrium is the origin
    x2 = 2.0
    assert law.control(-c * x2 * abs(x2), x2)[0] == 0.0
    assert law.control(0.0, 0.0) == (0.0, 0.0)
    # the surface is the switching curve
    x2s = np.linspace(-3, 3, 7)
    np.testing.assert_allclose(law.surface_array(law.curve_x1(x2s), x2s), 0.0, atol=1e-15)


def test_otsm_alpha_half_is_the_time_optimal_curve():
    otsm = OtsmLaw(0.5, 0.1, 1.0)
    bb = BangBangLaw(0.1, 1.0)
    rng = np.random.default_rng(1)
    for x1, x2 in rng.normal(size=(200, 2)):
        assert otsm.control(x1, x2) == bb.control(x1, x2)
    # on the curve bang-bang decelerates (u = -U sign(x2)), OTSM outputs 0
    x2 = 1.0
    x1 = -0.5 * 0.1 / 1.0 * x2 * abs(x2)
    assert bb.control(x1, x2)[0] == -1.0
    assert bb.control(-x1, -x2)[0] == 1.0
    assert otsm.control(x1, x2)[0] == 0.0
    assert bb.control(0.0, 0.0)[0] == 0.0
    u, _ = bb.control_array(np.array([x1, -x1, 0.0]), np.array([x2, -x2, 0.0]))
    np.testing.assert_array_equal(u, [-1.0, 1.0, 0.0])


def test_batch_alpha_array_matches_scalar_laws():
    alphas = np.array([0.3, 0.5, 0.6, 1.0])
    batch = OtsmLaw(alphas, 0.1, 1.0)
    x1 = np.array([-0.2, 0.01, 0.05, -0.3])
    x2 = np.array([1.9, -0.4, -1.0, 1.7])
    u, s = batch.control_array(x1, x2)
    for i, a in enumerate(alphas):
        ui, si = OtsmLaw(float(a), 0.1, 1.0).control(float(x1[i]), float(x2[i]))
        assert (u[i], s[i]) == (ui, si)


# ------------------------------------------------------------------------------- TSM / NTSM
def test_tsm_surface_and_singularity_stays_bounded():
    law = TsmLaw(2.0, 0.1, 1.0)
    u, s = law.control(0.25, -0.5)
    assert s == pytest.approx(-0.5 + 2.0 * 0.5)
    u, s = law.control(-0.25, 0.5)
    assert s == pytest.approx(0.5 - 2.0 * 0.5)
    # x1 = 0, x2 != 0: ds/dt is singular there, the relay output is not
    for x2 in (1e-300, 1.0, 1e300):
        u, s = law.control(0.0, x2)
        assert s == x2 and u == -1.0
    # the surface slope at x1 = 0 is infinite: a tiny x1 moves s by sqrt(|x1|)
    assert law.control(1e-12, 0.0)[1] == pytest.approx(2e-6)


def test_ntsm_real_odd_power_keeps_the_sign():
    law = NtsmLaw(2.0, 5, 3, 0.1, 1.0)
    for x2 in (-2.0, -0.5, 0.5, 2.0):
        _, s = law.control(0.0, x2)
        assert s == pytest.approx(math.copysign(abs(x2) ** (5 / 3), x2) / 2.0)
    assert law.control(0.0, 0.0) == (0.0, 0.0)
    # huge inputs saturate instead of raising OverflowError
    u, s = law.control(0.0, -1e300)
    assert s == -math.inf and u == 1.0
    x2s = np.linspace(-2, 2, 9)
    np.testing.assert_allclose(law.surface_array(law.curve_x1(x2s), x2s), 0.0, atol=1e-12)


# ------------------------------------------------------------------------------- make_law
def test_make_law_from_config():
    assert isinstance(make_law(LawConfig(kind="otsm", alpha=0.7), 0.1, 1.0), OtsmLaw)
    assert make_law(LawConfig(kind="otsm", alpha=0.7), 0.1, 1.0).alpha == 0.7
    assert isinstance(make_law(LawConfig(kind="tsm"), 0.1, 1.0), TsmLaw)
    assert isinstance(make_law(LawConfig(kind="ntsm", p=5, q=3), 0.1, 1.0), NtsmLaw)
    bb = make_law(LawConfig(kind="bang_bang"), 0.1, 1.0)
    assert isinstance(bb, BangBangLaw) and bb.alpha == 0.5


@pytest.mark.parametrize(
    "build, needle",
    [
        (lambda: OtsmLaw(0.0, 0.1, 1.0), "alpha"),
        (lambda: OtsmLaw(math.nan, 0.1, 1.0), "alpha"),
        (lambda: OtsmLaw(0.6, -0.1, 1.0), "mass"),
        (lambda: OtsmLaw(0.6, 0.1, math.inf), "force_bound"),
        (lambda: NtsmLaw(1.0, 4, 3, 0.1, 1.0), "p"),
        (lambda: NtsmLaw(1.0, 5, 2, 0.1, 1.0), "q"),
        (lambda: TsmLaw(-1.0, 0.1, 1.0), "beta"),
    ],
)
def test_bad_parameters_raise_naming_them(build, needle):
    with pytest.raises(ValueError, match=needle):
        build()


def test_unknown_kind():
    class Cfg:
        kind = "pid"

    with pytest.raises(ValueError, match="pid"):
        make_law(Cfg(), 0.1, 1.0)


# ------------------------------------------------------------------------------- regimes
def _relay_sliding(n=400, up=2.2e-3, down=0.2e-3, s0=-0.3):
    """s of an ideal discrete sliding mode: reaching from s0, then s steps across the surface
    by `up` when negative and decays by `down` when positive (OTSM at alpha = 0.6 has the
    ratio (1 + 2a)/(2a - 1) = 11)."""
    s = [s0]
    for _ in range(n):
        x = s[-1]
        if x < -up:
            s.append(x + 0.02)  # reaching
        else:
            s.append(x + up if x < 0 else x - down)
    s = np.array(s)
    return s, -np.sign(s)


def _twisting(n_cross=10, first=300, ratio=0.55, amp=0.5):
    """Half-waves of |s| between crossings, each shorter (and smaller) than the last."""
    s = [-amp * np.sin(np.linspace(0, np.pi, first))[1:-1]]  # reaching-like first lobe
    sgn, L, A = 1.0, first * ratio, amp * ratio
    for _ in range(n_cross):
        m = max(int(L), 4)
        s.append(sgn * A * np.sin(np.linspace(0, np.pi, m + 2))[1:-1])
        sgn, L, A = -sgn, L * ratio, A * ratio
    s = np.concatenate(s)
    return s, -np.sign(s)


def test_classify_reaching():
    s = np.linspace(-1.0, -0.01, 200)
    assert classify_regime(s, -np.sign(s), 1e-3) == Regime.REACHING
    assert set(regime_series(s, -np.sign(s))) == {Regime.REACHING}
    # one-signed and moving away: not reaching
    assert classify_regime(s[::-1], -np.sign(s), 1e-3) == Regime.UNKNOWN


def test_classify_sliding():
    s, u = _relay_sliding()
    assert classify_regime(s, u, 1e-3) == Regime.SLIDING
    reg = regime_series(s, u)
    first = int(np.flatnonzero(reg != Regime.REACHING)[0])
    assert np.all(reg[first:] == Regime.SLIDING)


def test_classify_twisting():
    s, u = _twisting()
    assert classify_regime(s, u, 1e-3) == Regime.TWISTING


def test_growing_gaps_are_not_twisting():
    s, u = _twisting(n_cross=6, first=40, ratio=1.6, amp=0.01)
    reg = regime_series(s, u)
    after = reg[np.flatnonzero(reg != Regime.REACHING)[0]:]
    # only the first departed segment (no previous gap) may count as twisting
    assert np.count_nonzero(after == Regime.TWISTING) < 0.25 * after.size
    assert classify_regime(s, u, 1e-3) != Regime.TWISTING


def test_slow_switching_on_the_surface_is_not_sliding():
    # held within the crossing step but no switch for longer than the window: riding the
    # curve at full force is the time-optimal regime; held with u = 0 (a safe command) is not
    s = np.concatenate([np.linspace(-0.1, -1e-3, 50), np.full(500, 1e-4)])
    reg = regime_series(s, -np.sign(s), window=100)
    assert reg[60] == Regime.SLIDING
    assert reg[-1] == Regime.TIME_OPTIMAL
    u = -np.sign(s)
    u[60:] = 0.0
    reg = regime_series(s, u, window=100)
    assert reg[-1] == Regime.UNKNOWN


def test_perturbation_kick_from_sliding_twists_then_reaches():
    s, u = _relay_sliding(n=300)
    kick = np.concatenate([np.linspace(1e-3, 0.05, 30), np.linspace(0.05, 0.0101, 200)])
    s2 = np.concatenate([s, kick])
    reg = regime_series(s2, -np.sign(s2))
    seg = reg[len(s):]
    assert Regime.TWISTING in set(seg[:40].tolist())


def test_nan_is_unknown_and_does_not_break_tracking():
    s, u = _relay_sliding()
    s = s.copy()
    s[250] = np.nan
    reg = regime_series(s, u)
    assert reg[250] == Regime.UNKNOWN
    assert reg[251] == Regime.SLIDING
    assert classify_regime(np.full(10, np.nan), np.zeros(10), 1e-3) == Regime.UNKNOWN


def test_tracker_is_fixed_size_and_reports_the_window_majority():
    tr = RegimeTracker(window=50)
    s, u = _relay_sliding(n=2000)
    for sj, uj in zip(s.tolist(), u.tolist(), strict=True):
        tr.update(sj, uj)
    assert len(tr._ring) == 50 and len(tr._sw_ring) == 50
    assert tr.regime == Regime.SLIDING
    assert tr.switches_in_window > 0
    assert tr.crossings > 100
    tr.reset()
    assert tr.regime == Regime.UNKNOWN and tr.crossings == 0
    for _ in range(10):
        tr.update(-1.0, 1.0)
    assert tr.regime == Regime.REACHING


def test_tracker_reset_is_a_fresh_tracker_with_the_same_rings():
    """reset() zeroes the preallocated rings in place: afterwards the tracker matches a new one
    sample for sample, also once the window wraps (stale ring entries would skew the majority)."""
    s, u = _relay_sliding(n=600)
    used = RegimeTracker(window=50)
    ring, sw_ring = used._ring, used._sw_ring
    for sj, uj in zip(s.tolist(), u.tolist(), strict=True):
        used.update(sj, uj)
    used.reset()
    assert used._ring is ring and used._sw_ring is sw_ring and len(ring) == 50
    assert not any(ring) and not any(sw_ring)
    fresh = RegimeTracker(window=50)
    for sj, uj in zip(s[::-1].tolist(), u[::-1].tolist(), strict=True):
        assert used.update(sj, uj) == fresh.update(sj, uj)
        assert used.regime == fresh.regime and used.switches_in_window == fresh.switches_in_window


def test_tracker_rejects_bad_parameters():
    with pytest.raises(ValueError, match="window"):
        RegimeTracker(window=1)
    with pytest.raises(ValueError, match="hold_factor"):
        RegimeTracker(hold_factor=0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("relay", [True, False])
def test_batch_tracker_matches_scalar_sample_for_sample(seed, relay):
    s = _random_walks(seed, 24, 1500)
    if relay:
        u = -np.nan_to_num(np.sign(s), nan=0.0)
    else:  # a u that does not follow s exactly (like bang-bang on its curve)
        rng = np.random.default_rng(seed + 10)
        u = -np.nan_to_num(np.sign(s), nan=0.0)
        flip = rng.random(s.shape) < 0.05
        u[flip] = rng.choice([-1.0, 0.0, 1.0], size=flip.sum())
    window = 37
    batch = RegimeTrackerBatch(s.shape[0], window)
    got = np.empty(s.shape, dtype=np.int8)
    for k in range(s.shape[1]):
        if relay:
            sg = RegimeTrackerBatch.signs(s[:, k], np.empty(24, bool), np.empty(24, bool),
                                          np.empty(24, np.int8))
            got[:, k] = batch.update_signs(s[:, k], sg)
        else:
            got[:, k] = batch.update(s[:, k], u[:, k])
    for i in range(s.shape[0]):
        want = regime_series(s[i], u[i], window=window)
        np.testing.assert_array_equal(got[i], want, err_msg=f"trajectory {i}")
    assert len(set(got.ravel().tolist())) == len(Regime)  # every regime occurred: meaningful


def test_classifier_threshold_is_scale_free():
    s, u = _relay_sliding()
    for scale in (1e-9, 1.0, 1e6):
        assert classify_regime(s * scale, u, 1e-3) == Regime.SLIDING
    s, u = _twisting()
    for scale in (1e-9, 1e6):
        assert classify_regime(s * scale, u, 1e-3) == Regime.TWISTING


def test_s_floor_counts_tiny_s_as_on_the_surface():
    s, u = _twisting(amp=1e-6)
    assert classify_regime(s, u, 1e-3) == Regime.TWISTING
    assert classify_regime(s, u, 1e-3, s_floor=1e-5) == Regime.SLIDING


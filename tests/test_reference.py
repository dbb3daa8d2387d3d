"""One reference model for the axis error (otsm_rt.reference) and its rebuild from the wire
(otsm_tools.trace.reference): the controller, the recorder's derived channels, the trace
loader and the bench report must agree on x_ref(t) for a velocity set point (a ramp)."""

from __future__ import annotations

import math

import pytest

from otsm_rt.config import LimitsConfig
from otsm_rt.reference import Reference

V = 0.1  # the velocity set point


# ------------------------------------------------------------------------------ Reference
def test_a_running_reference_is_the_ramp_from_its_start() -> None:
    r = Reference(0.5, V)
    assert not r.running and r.at(3.0) == 0.5  # held until it runs
    r.run(1.0)
    assert r.at(1.0) == 0.5
    assert r.at(3.0) == pytest.approx(0.5 + V * 2.0)
    assert r.error(1.0, 0.3, 3.0) == pytest.approx((1.0 - 0.7, 0.3 - V))
    assert r.at(0.0) == 0.5  # before its start: never backwards


def test_zero_velocity_is_the_constant_set_point_bit_for_bit() -> None:
    r = Reference(-0.25, 0.0)
    r.run(0.0)
    assert all(r.at(k * 1e-3) == -0.25 for k in range(2000))
    assert r.error(0.1, 0.2, 1.0) == (0.1 - -0.25, 0.2)


def test_halt_keeps_where_the_ramp_was_and_run_resumes_from_there() -> None:
    r = Reference(0.0, V)
    r.run(0.0)
    r.halt(2.0)  # leaving ACTIVE
    assert not r.running and r.origin == pytest.approx(0.2)
    assert r.at(10.0) == pytest.approx(0.2)  # held, however long
    r.halt(5.0)  # already held: nothing moves
    assert r.origin == pytest.approx(0.2)
    r.run(10.0)  # re-entering ACTIVE: from 0.2, not from 0 + v*10
    assert r.at(10.0) == pytest.approx(0.2)
    assert r.at(11.0) == pytest.approx(0.3)
    r.run(50.0)  # already running: t0 stays
    assert r.at(12.0) == pytest.approx(0.4)


def test_a_set_point_while_held_waits_for_run() -> None:
    r = Reference(0.0, 0.0)
    assert r.set(1.0, V, now=5.0)
    assert r.at(9.0) == 1.0  # READY: held at p, the time in READY does not count
    r.run(9.0)
    assert r.at(9.0) == 1.0 and r.at(10.0) == pytest.approx(1.0 + V)


def test_a_new_set_point_while_running_restarts_the_ramp_at_its_arrival() -> None:
    r = Reference(0.0, V)
    r.run(0.0)
    assert r.set(2.0, -V, now=4.0)
    assert r.running and r.at(4.0) == 2.0
    assert r.at(5.0) == pytest.approx(2.0 - V)
    assert r.position == 2.0 and r.velocity == -V


def test_the_same_set_point_again_changes_nothing() -> None:
    """A host streaming its set point must not restart (or, after a halt, rewind) the ramp."""
    r = Reference(0.0, V)
    r.run(0.0)
    assert not r.set(0.0, V, now=3.0)
    assert r.at(4.0) == pytest.approx(0.4)
    r.halt(4.0)
    assert not r.set(0.0, V, now=5.0)
    assert r.origin == pytest.approx(0.4)


def test_a_halt_before_a_restart_keeps_the_new_set_point() -> None:
    """The controller halts at its last use of the reference; a set point that arrived after
    it was never used and must not be extrapolated backwards."""
    r = Reference(0.0, V)
    r.run(0.0)
    r.set(1.0, V, now=2.5)
    r.halt(2.0)
    assert r.origin == 1.0


def test_limits_violation_names_the_key() -> None:
    lim = LimitsConfig(position_min=-1.0, position_max=1.0, velocity_max=2.0)
    assert lim.violation(0.5, -1.5) is None
    assert lim.violation(1.2, 0.0) == "position 1.2 above limits.position_max 1"
    assert lim.violation(-1.5, 0.0) == "position -1.5 below limits.position_min -1"
    assert lim.violation(0.0, -3.0) == "|velocity| 3 above limits.velocity_max 2"
    assert lim.violation(math.nan, math.nan) is None  # NaN compares as no violation
    assert LimitsConfig().violation(1e9, 1e9) is None

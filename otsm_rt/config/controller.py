"""The controller's config sections: law, set point, limits, watchdog, and the whole daemon."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

from otsm_rt.laws import LAW_KINDS

from .common import (
    DEFAULT_PERIOD_S,
    REFERENCE_FORCE_BOUND,
    REFERENCE_MASS,
    BusConfig,
    RealtimeConfig,
    _check_node_id,
)
from .fields import (
    _bool,
    _choice,
    _fail,
    _int,
    _num,
    _num_opt,
    _positive,
    _set,
    _sub,
)


@dataclass(frozen=True)
class LawConfig:
    """Which sliding-mode law and its gains (see otsm_rt.laws)."""

    kind: str = "otsm"
    alpha: float = 0.6
    beta: float = 1.0
    p: int = 5
    q: int = 3

    def __post_init__(self) -> None:
        _set(self, "kind", _choice(self.kind, "kind", LAW_KINDS))
        _set(self, "alpha", _positive(
            self.alpha, "alpha",
            " (OTSM needs alpha > 0: > 0.5 terminal sliding, 0.5 time-optimal, < 0.5 twisting)"))
        _set(self, "beta", _positive(self.beta, "beta", " (TSM/NTSM gain)"))
        p = _int(self.p, "p", lo=1)
        q = _int(self.q, "q", lo=1)
        if p % 2 == 0:
            _fail("p", f"must be odd, got {p} (x2^(p/q) must keep the sign of x2)")
        if q % 2 == 0:
            _fail("q", f"must be odd, got {q} (x2^(p/q) must keep the sign of x2)")
        if not q < p < 2 * q:
            _fail("p", f"p/q = {p}/{q} must satisfy 1 < p/q < 2 "
                       "(NTSM s = x1 + x2^(p/q)/beta is non-singular and finite-time only then)")
        _set(self, "p", p)
        _set(self, "q", q)


@dataclass(frozen=True)
class SetpointConfig:
    """Initial set point (position, velocity); a SETPOINT frame replaces it at run time."""

    position: float = 0.0
    velocity: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "position", _num(self.position, "position"))
        _set(self, "velocity", _num(self.velocity, "velocity"))


@dataclass(frozen=True)
class LimitsConfig:
    """Position/velocity envelope; leaving it puts the controller in FAULT (safe state)."""

    position_min: float | None = None
    position_max: float | None = None
    velocity_max: float | None = None

    def __post_init__(self) -> None:
        lo = _num_opt(self.position_min, "position_min")
        hi = _num_opt(self.position_max, "position_max")
        if lo is not None and hi is not None and not lo < hi:
            _fail("position_max", f"must be > position_min ({lo:g}), got {hi:g}")
        vmax = self.velocity_max
        if vmax is not None:
            vmax = _positive(vmax, "velocity_max")
        _set(self, "position_min", lo)
        _set(self, "position_max", hi)
        _set(self, "velocity_max", vmax)

    def violation(self, position: float, velocity: float) -> str | None:
        """None inside the envelope, else which limit is left, naming the value and the key.

        E.g. ``"position 1.2 above limits.position_max 1"``; position is checked before
        velocity. The one limits check: the config uses it for the initial set point, the
        controller for set points and feedback at run time. A NaN position or velocity
        compares false, so it violates no limit of its own (the controller has always behaved
        so). No allocation unless a limit is left: this runs once per feedback frame.
        """
        lo = self.position_min
        if lo is not None and position < lo:
            return f"position {position:g} below limits.position_min {lo:g}"
        hi = self.position_max
        if hi is not None and position > hi:
            return f"position {position:g} above limits.position_max {hi:g}"
        vmax = self.velocity_max
        if vmax is not None and abs(velocity) > vmax:
            return f"|velocity| {abs(velocity):g} above limits.velocity_max {vmax:g}"
        return None


SAFE_STATES = ("zero", "brake")


@dataclass(frozen=True)
class WatchdogConfig:
    """When the controller gives up and goes to the safe state (controller.yaml says why each
    default is what it is)."""

    feedback_timeout_periods: float = 10.0
    max_feedback_age_periods: float = 2.0
    stale_max: int = 3
    reject_window: int = 100
    reject_max: int = 20
    lost_max: int = 35
    status_rate_hz: float = 20.0
    bus_error_fault: bool = True
    safe_state: str = "zero"

    def __post_init__(self) -> None:
        t = _num(self.feedback_timeout_periods, "feedback_timeout_periods")
        if t < 1.0:
            _fail("feedback_timeout_periods",
                  f"must be >= 1 (feedback arrives once per period), got {t:g}")
        _set(self, "feedback_timeout_periods", t)
        age = _positive(self.max_feedback_age_periods, "max_feedback_age_periods")
        _set(self, "max_feedback_age_periods", age)
        _set(self, "stale_max", _int(self.stale_max, "stale_max", lo=1))
        window = _int(self.reject_window, "reject_window", lo=1)
        _set(self, "reject_window", window)
        _set(self, "reject_max", _int(self.reject_max, "reject_max", lo=1, hi=window))
        _set(self, "lost_max", _int(self.lost_max, "lost_max", lo=0))  # > window: never
        _set(self, "status_rate_hz", _positive(self.status_rate_hz, "status_rate_hz"))
        _set(self, "bus_error_fault", _bool(self.bus_error_fault, "bus_error_fault"))
        _set(self, "safe_state", _choice(self.safe_state, "safe_state", SAFE_STATES))


@dataclass(frozen=True)
class ControllerConfig:
    """Everything ``otsm-controller`` needs. ``source``: the file it came from (not compared)."""

    node_id: int = 0
    mass: float = REFERENCE_MASS
    force_bound: float = REFERENCE_FORCE_BOUND
    law: LawConfig = field(default_factory=LawConfig)
    setpoint: SetpointConfig = field(default_factory=SetpointConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    period_s: float = DEFAULT_PERIOD_S
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    source: str | None = field(default=None, compare=False)

    _KEYS: ClassVar[Mapping[str, str]] = {"node_id": "axis.node_id", "period_s": "period_us"}

    def __post_init__(self) -> None:
        _set(self, "node_id", _check_node_id(self.node_id))
        _set(self, "mass", _positive(self.mass, "mass", " (the model mass m)"))
        _set(self, "force_bound", _positive(self.force_bound, "force_bound", " (the control bound U)"))
        _set(self, "period_s", _positive(self.period_s, "period_s"))
        for name, cls in (("law", LawConfig), ("setpoint", SetpointConfig),
                          ("limits", LimitsConfig), ("watchdog", WatchdogConfig),
                          ("bus", BusConfig), ("realtime", RealtimeConfig)):
            _sub(self, name, cls)
        lim, sp = self.limits, self.setpoint
        # one component at a time, so the error names its key: NaN violates no limit
        for key, bad in (("setpoint.position", lim.violation(sp.position, math.nan)),
                         ("setpoint.velocity", lim.violation(math.nan, sp.velocity))):
            if bad is not None:
                _fail(key, f"set point {bad}")
        if self.watchdog.status_rate_hz > 1.0 / self.period_s:
            _fail("watchdog.status_rate_hz",
                  f"{self.watchdog.status_rate_hz:g} Hz exceeds the loop rate "
                  f"({1.0 / self.period_s:g} Hz)")
        if self.source is not None:
            _set(self, "source", str(self.source))

    @property
    def feedback_timeout_s(self) -> float:
        """Feedback timeout in seconds (watchdog.feedback_timeout_periods x period)."""
        return self.watchdog.feedback_timeout_periods * self.period_s

    @property
    def max_feedback_age_s(self) -> float:
        """Oldest feedback a command may be computed from, seconds."""
        return self.watchdog.max_feedback_age_periods * self.period_s

"""Typed, validated configuration: YAML -> frozen dataclasses.

Why so strict: these files drive a moving axis. A mistyped key silently falling back to a default,
a boolean where a number belongs, or a perturbation the law cannot reject must stop the program at
start-up with the file and the dotted key -- not show up as odd behaviour at 1 kHz.

Every error is a :class:`ConfigError` ``"<file>: <dotted.key>: <message>"``. The dataclasses
validate themselves in ``__post_init__`` too, so a config built in code (``dataclasses.replace``
in a parameter sweep) obeys the same rules as one read from a file.

YAML is read with two deliberate departures from PyYAML's YAML 1.1 defaults: ``1e4`` is a float
(YAML 1.1 reads it as a string) and duplicate keys are an error (PyYAML keeps the last one).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import difflib
import math
import numbers
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import yaml

from otsm_rt import paths

__all__ = [
    "ConfigError",
    "FrozenDict",
    "LawConfig",
    "SetpointConfig",
    "LimitsConfig",
    "WatchdogConfig",
    "BusConfig",
    "RealtimeConfig",
    "ControllerConfig",
    "FrictionConfig",
    "HarmonicConfig",
    "BinaryConfig",
    "ConstantConfig",
    "PerturbationConfig",
    "PERTURBATION_TERMS",
    "EncoderConfig",
    "FaultConfig",
    "PlantConfig",
    "Scenario",
    "CONTROLLER_SCHEMA",
    "PLANT_SCHEMA",
    "SCENARIO_SCHEMA",
    "load_controller_config",
    "load_plant_config",
    "load_scenario",
    "list_scenarios",
    "scenario_path",
    "controller_config_from_dict",
    "plant_config_from_dict",
    "scenario_from_dict",
    "apply_overrides",
    "parse_override",
    "load_yaml",
    "to_dict",
]

MAX_NODE_ID = 63  # 11-bit id = node_id << 5 | MsgType
MAX_STD_ID = 0x7FF


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
class ConfigError(ValueError):
    """A configuration problem, located by file and dotted key.

    ``file`` is None for a config built in code (shown as ``<config>``); ``line`` is the YAML line
    of the offending key when known (it is then also part of ``message``).
    """

    def __init__(self, file: str | Path | None, key: str, message: str,
                 line: int | None = None) -> None:
        self.file = None if file is None else str(file)
        self.key = key
        self.message = message
        self.line = line
        super().__init__(self.file, key, message)

    def __str__(self) -> str:
        file = self.file if self.file is not None else "<config>"
        return f"{file}: {self.key}: {self.message}"

    def __reduce__(self):  # picklable across the bench's processes
        return (self.__class__, (self.file, self.key, self.message, self.line))


class _FieldError(ConfigError):
    """Raised by ``__post_init__``: key relative to the dataclass, re-keyed by the loader."""


def _fail(key: str, message: str) -> None:
    raise _FieldError(None, key, message)


# --------------------------------------------------------------------------------------------
# Hashable mapping (bus.options) -- keeps the configs hashable and immutable
# --------------------------------------------------------------------------------------------
class FrozenDict(Mapping):
    """Immutable, hashable str-keyed mapping; ``**fd`` works (python-can kwargs)."""

    __slots__ = ("_d", "_h")

    def __init__(self, data: Mapping[str, Any] | Iterable[tuple[str, Any]] = ()) -> None:
        self._d = {k: _freeze(v) for k, v in dict(data).items()}
        self._h: int | None = None

    def __getitem__(self, key: str) -> Any:
        return self._d[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._d)

    def __len__(self) -> int:
        return len(self._d)

    def __hash__(self) -> int:
        if self._h is None:
            self._h = hash(frozenset(self._d.items()))
        return self._h

    def __eq__(self, other: object) -> bool:
        if isinstance(other, Mapping):
            return dict(self._d) == dict(other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"FrozenDict({self._d!r})"

    def __reduce__(self):
        return (FrozenDict, (self._d,))


def _freeze(v: Any) -> Any:
    if isinstance(v, Mapping) and not isinstance(v, FrozenDict):
        return FrozenDict(v)
    if isinstance(v, list | tuple):
        return tuple(_freeze(x) for x in v)
    return v


# --------------------------------------------------------------------------------------------
# Field validators (raise _FieldError with the field-relative key)
# --------------------------------------------------------------------------------------------
def _desc(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean {str(v).lower()}"
    if isinstance(v, str):
        hint = ""
        with contextlib.suppress(ValueError):
            float(v)
            hint = " (a quoted number? remove the quotes)"
        return f"string {v!r}{hint}"
    if isinstance(v, Mapping):
        return "a mapping"
    if isinstance(v, list | tuple):
        return "a list"
    return f"{type(v).__name__} {v!r}"


def _num(v: Any, key: str) -> float:
    """A finite real number as a plain float; bool is not a number, int is accepted."""
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        _fail(key, f"expected a number, got {_desc(v)}")
    try:
        f = float(v)
    except OverflowError:
        _fail(key, f"number out of range: {v!r}")
    if not math.isfinite(f):
        _fail(key, f"must be finite, got {f}")
    return f


def _num_opt(v: Any, key: str) -> float | None:
    return None if v is None else _num(v, key)


def _positive(v: Any, key: str, why: str = "") -> float:
    f = _num(v, key)
    if f <= 0.0:
        _fail(key, f"must be > 0, got {f:g}{why}")
    return f


def _nonneg(v: Any, key: str) -> float:
    f = _num(v, key)
    if f < 0.0:
        _fail(key, f"must be >= 0, got {f:g}")
    return f


def _fraction(v: Any, key: str) -> float:
    f = _num(v, key)
    if not 0.0 <= f <= 1.0:
        _fail(key, f"is a probability, must be in [0, 1], got {f:g}")
    return f


def _int(v: Any, key: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        _fail(key, f"expected an integer, got {_desc(v)}")
    i = int(v)
    if lo is not None and i < lo or hi is not None and i > hi:
        if hi is None:
            _fail(key, f"must be >= {lo}, got {i}")
        _fail(key, f"must be in {lo}..{hi}, got {i}")
    return i


def _int_opt(v: Any, key: str, lo: int | None = None, hi: int | None = None) -> int | None:
    return None if v is None else _int(v, key, lo, hi)


def _bool(v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        _fail(key, f"expected true or false, got {_desc(v)}")
    return v


def _str(v: Any, key: str, allow_empty: bool = False) -> str:
    if not isinstance(v, str):
        _fail(key, f"expected a string, got {_desc(v)}")
    if not allow_empty and not v.strip():
        _fail(key, "must not be empty")
    return v


def _choice(v: Any, key: str, choices: tuple[str, ...],
            bool_alias: Mapping[bool, str] | None = None) -> str:
    """One of *choices*. *bool_alias* maps YAML 1.1 ``off``/``true`` (read as bools) back."""
    if isinstance(v, bool) and bool_alias and v in bool_alias:
        return bool_alias[v]
    if not isinstance(v, str) or v not in choices:
        hint = ""
        if isinstance(v, str):
            close = difflib.get_close_matches(v, choices, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
        _fail(key, f"must be one of {', '.join(choices)}; got {_desc(v)}{hint}")
    return v


def _instance(v: Any, key: str, cls: type) -> Any:
    if not isinstance(v, cls):
        _fail(key, f"expected a {cls.__name__}, got {type(v).__name__}")
    return v


def _rekey(e: _FieldError, prefix: str) -> _FieldError:
    return _FieldError(None, _join(prefix, e.key), e.message)


_set = object.__setattr__


# --------------------------------------------------------------------------------------------
# Controller dataclasses
# --------------------------------------------------------------------------------------------
LAW_KINDS = ("otsm", "tsm", "ntsm", "bang_bang")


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
        """None inside the envelope, else what is violated, naming the key (for logs).

        The one limits check (measured state and set points alike); NaN compares as no
        violation, as every comparison with NaN is false.
        """
        lo, hi, vmax = self.position_min, self.position_max, self.velocity_max
        if lo is not None and position < lo:
            return f"position {position:g} below limits.position_min {lo:g}"
        if hi is not None and position > hi:
            return f"position {position:g} above limits.position_max {hi:g}"
        if vmax is not None and abs(velocity) > vmax:
            return f"|velocity| {abs(velocity):g} above limits.velocity_max {vmax:g}"
        return None


@dataclass(frozen=True)
class WatchdogConfig:
    """When the controller gives up and goes to the safe state."""

    feedback_timeout_periods: float = 3.0
    reject_window: int = 100
    reject_max: int = 10
    status_rate_hz: float = 20.0
    bus_error_fault: bool = True

    def __post_init__(self) -> None:
        t = _num(self.feedback_timeout_periods, "feedback_timeout_periods")
        if t < 1.0:
            _fail("feedback_timeout_periods",
                  f"must be >= 1 (feedback arrives once per period), got {t:g}")
        _set(self, "feedback_timeout_periods", t)
        window = _int(self.reject_window, "reject_window", lo=1)
        _set(self, "reject_window", window)
        _set(self, "reject_max", _int(self.reject_max, "reject_max", lo=1, hi=window))
        _set(self, "status_rate_hz", _positive(self.status_rate_hz, "status_rate_hz"))
        _set(self, "bus_error_fault", _bool(self.bus_error_fault, "bus_error_fault"))


_BUS_RESERVED = ("interface", "channel", "bitrate")


@dataclass(frozen=True)
class BusConfig:
    """python-can bus; None = not set here (CLI / env CAN_INTERFACE, CAN_CHANNEL decide)."""

    interface: str | None = None
    channel: str | int | None = None
    bitrate: int | None = None
    options: Mapping[str, Any] = field(default_factory=FrozenDict)

    def __post_init__(self) -> None:
        if self.interface is not None:
            _str(self.interface, "interface")
        ch = self.channel
        if ch is not None and (isinstance(ch, bool) or not isinstance(ch, str | int)):
            _fail("channel", f"expected a string or an integer, got {_desc(ch)}")
        if isinstance(ch, str):
            _str(ch, "channel")
        _set(self, "bitrate", _int_opt(self.bitrate, "bitrate", lo=1))
        opts = self.options
        if opts is None:
            opts = {}
        if not isinstance(opts, Mapping):
            _fail("options", f"expected a mapping of python-can keyword arguments, got {_desc(opts)}")
        for k in opts:
            if not isinstance(k, str):
                _fail("options", f"keys must be strings, got {_desc(k)}")
            if k in _BUS_RESERVED:
                _fail(f"options.{k}", f"set bus.{k} instead of bus.options.{k}")
        _set(self, "options", opts if isinstance(opts, FrozenDict) else FrozenDict(opts))


GC_MODES = ("freeze", "disable", "off")


@dataclass(frozen=True)
class RealtimeConfig:
    """Real-time process setup (otsm_rt.rt); failures to get privileges only warn."""

    enabled: bool = True
    priority: int = 80
    cpus: tuple[int, ...] | None = None
    mlockall: bool = True
    gc: str = "freeze"
    timer_slack_ns: int | None = 1

    def __post_init__(self) -> None:
        _set(self, "enabled", _bool(self.enabled, "enabled"))
        _set(self, "priority", _int(self.priority, "priority", lo=1, hi=99))
        cpus = self.cpus
        if cpus is not None:
            if isinstance(cpus, numbers.Integral) and not isinstance(cpus, bool):
                cpus = (cpus,)
            if not isinstance(cpus, list | tuple):
                _fail("cpus", f"expected a list of CPU numbers or null, got {_desc(cpus)}")
            if not cpus:
                _fail("cpus", "must not be empty (use null for no affinity)")
            cpus = tuple(_int(c, "cpus", lo=0) for c in cpus)
            if len(set(cpus)) != len(cpus):
                _fail("cpus", f"duplicate CPU in {list(cpus)}")
        _set(self, "cpus", cpus)
        _set(self, "mlockall", _bool(self.mlockall, "mlockall"))
        _set(self, "gc", _choice(self.gc, "gc", GC_MODES, bool_alias={False: "off"}))
        _set(self, "timer_slack_ns", _int_opt(self.timer_slack_ns, "timer_slack_ns", lo=1))


def _check_node_id(v: Any) -> int:
    return _int(v, "node_id", lo=0, hi=MAX_NODE_ID)


def _sub(obj: Any, name: str, cls: type) -> None:
    """Validate a nested config instance (re-checked: it may come from dataclasses.replace)."""
    _instance(getattr(obj, name), name, cls)


@dataclass(frozen=True)
class ControllerConfig:
    """Everything ``otsm-controller`` needs. ``source``: the file it came from (not compared)."""

    node_id: int = 0
    mass: float = 0.1
    force_bound: float = 1.0
    law: LawConfig = field(default_factory=LawConfig)
    setpoint: SetpointConfig = field(default_factory=SetpointConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    period_s: float = 1e-3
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
        if lim.position_min is not None and sp.position < lim.position_min:
            _fail("setpoint.position",
                  f"{sp.position:g} is below limits.position_min ({lim.position_min:g})")
        if lim.position_max is not None and sp.position > lim.position_max:
            _fail("setpoint.position",
                  f"{sp.position:g} is above limits.position_max ({lim.position_max:g})")
        if lim.velocity_max is not None and abs(sp.velocity) > lim.velocity_max:
            _fail("setpoint.velocity",
                  f"|{sp.velocity:g}| exceeds limits.velocity_max ({lim.velocity_max:g})")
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


# --------------------------------------------------------------------------------------------
# Plant dataclasses
# --------------------------------------------------------------------------------------------
FRICTION_MODELS = ("dahl",)

# Dahl presliding stiffness default. The presliding displacement scale is coulomb/stiffness =
# 0.5/1e4 = 5e-5 position units: negligible against the unit-size motion of the reference
# example (at ~3 units/s the presliding zone is crossed in ~15 us, far below one 1 ms tick, so
# the transient sees plain Coulomb friction Fc*sign(v)), yet of the same order as the ~1e-5
# limit cycle that chattering at 1 kHz produces (U/m*dt^2 = 1e-5), which is where the paper
# reports the presliding by-effect.
DAHL_STIFFNESS = 1.0e4


@dataclass(frozen=True)
class FrictionConfig:
    """Coulomb friction with continuous presliding (Dahl): dF/dx = sigma*(1 - F/Fc*sign(v))."""

    model: str = "dahl"
    coulomb: float = 0.5
    stiffness: float = DAHL_STIFFNESS

    term: ClassVar[str] = "friction"

    def __post_init__(self) -> None:
        _set(self, "model", _choice(self.model, "model", FRICTION_MODELS))
        _set(self, "coulomb", _positive(self.coulomb, "coulomb", " (Coulomb force Fc)"))
        _set(self, "stiffness", _positive(self.stiffness, "stiffness", " (presliding stiffness)"))

    @property
    def bound(self) -> float:
        """The Dahl force never exceeds Fc in magnitude (starting from F = 0)."""
        return self.coulomb


@dataclass(frozen=True)
class HarmonicConfig:
    """xi(t) = amplitude * sin(omega * t + phase)."""

    amplitude: float = 0.5
    omega: float = 20.0
    phase: float = 0.0

    term: ClassVar[str] = "harmonic"

    def __post_init__(self) -> None:
        _set(self, "amplitude", _num(self.amplitude, "amplitude"))
        _set(self, "omega", _nonneg(self.omega, "omega"))
        _set(self, "phase", _num(self.phase, "phase"))

    @property
    def bound(self) -> float:
        return abs(self.amplitude)


SWITCHING = ("poisson", "periodic")


@dataclass(frozen=True)
class BinaryConfig:
    """xi(t) in {-amplitude, +amplitude}, sign switching randomly (poisson) or every hold_s."""

    amplitude: float = 0.5
    switching: str = "poisson"
    hold_s: float = 0.1
    seed: int | None = None

    term: ClassVar[str] = "binary"

    def __post_init__(self) -> None:
        _set(self, "amplitude", _num(self.amplitude, "amplitude"))
        _set(self, "switching", _choice(self.switching, "switching", SWITCHING))
        _set(self, "hold_s", _positive(self.hold_s, "hold_s"))
        _set(self, "seed", _int_opt(self.seed, "seed", lo=0))

    @property
    def bound(self) -> float:
        return abs(self.amplitude)


@dataclass(frozen=True)
class ConstantConfig:
    """A constant force xi = value (a load, gravity on an inclined axis)."""

    value: float

    term: ClassVar[str] = "constant"

    def __post_init__(self) -> None:
        _set(self, "value", _num(self.value, "value"))

    @property
    def bound(self) -> float:
        return abs(self.value)


PerturbationConfig = FrictionConfig | HarmonicConfig | BinaryConfig | ConstantConfig
# YAML key -> class, in the canonical order of PlantConfig.perturbations
PERTURBATION_TERMS: Mapping[str, type] = {
    "friction": FrictionConfig,
    "harmonic": HarmonicConfig,
    "binary": BinaryConfig,
    "constant": ConstantConfig,
}

VELOCITY_SOURCES = ("true", "difference", "filtered")


@dataclass(frozen=True)
class EncoderConfig:
    """What the emulated encoder reports (quantisation, velocity estimate, noise)."""

    counts_per_unit: float | None = None
    velocity: str = "true"
    filter_tau_s: float = 0.002
    position_noise: float = 0.0
    velocity_noise: float = 0.0

    def __post_init__(self) -> None:
        cpu = self.counts_per_unit
        _set(self, "counts_per_unit", None if cpu is None else _positive(cpu, "counts_per_unit"))
        _set(self, "velocity", _choice(self.velocity, "velocity", VELOCITY_SOURCES,
                                       bool_alias={True: "true"}))
        _set(self, "filter_tau_s", _positive(self.filter_tau_s, "filter_tau_s"))
        _set(self, "position_noise", _nonneg(self.position_noise, "position_noise"))
        _set(self, "velocity_noise", _nonneg(self.velocity_noise, "velocity_noise"))


@dataclass(frozen=True)
class FaultConfig:
    """Faults the emulator injects on purpose (all off by default)."""

    drop_fraction: float = 0.0
    delay_periods: int = 0
    corrupt_crc_fraction: float = 0.0
    repeat_counter_fraction: float = 0.0
    silent_at_s: float | None = None
    silent_for_s: float = 0.0
    flood_rate_hz: float = 0.0
    flood_id: int = 0x7FF
    ignore_commands: bool = False

    def __post_init__(self) -> None:
        _set(self, "drop_fraction", _fraction(self.drop_fraction, "drop_fraction"))
        _set(self, "delay_periods", _int(self.delay_periods, "delay_periods", lo=0))
        _set(self, "corrupt_crc_fraction",
             _fraction(self.corrupt_crc_fraction, "corrupt_crc_fraction"))
        _set(self, "repeat_counter_fraction",
             _fraction(self.repeat_counter_fraction, "repeat_counter_fraction"))
        at = self.silent_at_s
        _set(self, "silent_at_s", None if at is None else _nonneg(at, "silent_at_s"))
        _set(self, "silent_for_s", _nonneg(self.silent_for_s, "silent_for_s"))
        _set(self, "flood_rate_hz", _nonneg(self.flood_rate_hz, "flood_rate_hz"))
        _set(self, "flood_id", _int(self.flood_id, "flood_id", lo=0, hi=MAX_STD_ID))
        _set(self, "ignore_commands", _bool(self.ignore_commands, "ignore_commands"))


INTEGRATORS = ("zoh", "euler")


@dataclass(frozen=True)
class PlantConfig:
    """Everything ``otsm-plant`` (and the offline simulator) needs about the emulated axis."""

    node_id: int = 0
    mass: float = 0.1
    force_bound: float = 1.0
    initial_position: float = -1.0
    initial_velocity: float = 0.0
    integrator: str = "zoh"
    perturbations: tuple[PerturbationConfig, ...] = ()
    allow_unbounded_perturbation: bool = False
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    period_s: float = 1e-3
    seed: int | None = 0
    command_timeout_periods: float = 3.0
    status_rate_hz: float = 20.0
    debug_frames: bool = True
    faults: FaultConfig = field(default_factory=FaultConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    source: str | None = field(default=None, compare=False)

    _KEYS: ClassVar[Mapping[str, str]] = {
        "node_id": "axis.node_id",
        "period_s": "period_us",
        "initial_position": "initial.position",
        "initial_velocity": "initial.velocity",
        "perturbations": "perturbation",
    }

    def __post_init__(self) -> None:
        _set(self, "node_id", _check_node_id(self.node_id))
        _set(self, "mass", _positive(self.mass, "mass", " (the plant mass m)"))
        _set(self, "force_bound", _positive(self.force_bound, "force_bound",
                                            " (actuator saturation U)"))
        _set(self, "initial_position", _num(self.initial_position, "initial_position"))
        _set(self, "initial_velocity", _num(self.initial_velocity, "initial_velocity"))
        _set(self, "integrator", _choice(self.integrator, "integrator", INTEGRATORS))
        terms = self.perturbations
        if not isinstance(terms, list | tuple):
            _fail("perturbations", f"expected a tuple of perturbation terms, got {_desc(terms)}")
        order = {cls: i for i, cls in enumerate(PERTURBATION_TERMS.values())}
        for t in terms:
            if type(t) not in order:
                _fail("perturbations", f"not a perturbation term: {type(t).__name__}")
        kinds = [t.term for t in terms]
        if len(set(kinds)) != len(kinds):
            _fail("perturbations", f"at most one term of each kind, got {kinds}")
        # canonical order (friction, harmonic, binary, constant), as the YAML mapping gives it
        _set(self, "perturbations", tuple(sorted(terms, key=lambda t: order[type(t)])))
        _set(self, "allow_unbounded_perturbation",
             _bool(self.allow_unbounded_perturbation, "allow_unbounded_perturbation"))
        _sub(self, "encoder", EncoderConfig)
        _set(self, "period_s", _positive(self.period_s, "period_s"))
        _set(self, "seed", _int_opt(self.seed, "seed", lo=0))
        t = _num(self.command_timeout_periods, "command_timeout_periods")
        if t < 1.0:
            _fail("command_timeout_periods",
                  f"must be >= 1 (a command is due once per period), got {t:g}")
        _set(self, "command_timeout_periods", t)
        rate = _positive(self.status_rate_hz, "status_rate_hz")
        if rate > 1.0 / self.period_s:
            _fail("status_rate_hz",
                  f"{rate:g} Hz exceeds the tick rate ({1.0 / self.period_s:g} Hz)")
        _set(self, "status_rate_hz", rate)
        _set(self, "debug_frames", _bool(self.debug_frames, "debug_frames"))
        _sub(self, "faults", FaultConfig)
        _sub(self, "bus", BusConfig)
        _sub(self, "realtime", RealtimeConfig)
        if self.source is not None:
            _set(self, "source", str(self.source))
        if not self.allow_unbounded_perturbation:
            _check_bound(self, self.force_bound, "force_bound", "perturbations")

    @property
    def perturbation_bound(self) -> float:
        """Sum of the term bounds: a bound on |xi| (must be < force_bound)."""
        return sum(t.bound for t in self.perturbations)

    @property
    def command_timeout_s(self) -> float:
        return self.command_timeout_periods * self.period_s


def _check_bound(plant: PlantConfig, bound: float, bound_name: str, key: str) -> None:
    total = plant.perturbation_bound
    if total >= bound:
        terms = " + ".join(f"{t.term} {t.bound:g}" for t in plant.perturbations)
        if len(plant.perturbations) > 1:
            terms += f" = {total:g}"
        _fail(key, f"perturbation bound ({terms}) is not < {bound_name} ({bound:g}): "
                   "the law only rejects |xi| < U; set allow_unbounded_perturbation: true "
                   "to run it anyway")


@dataclass(frozen=True)
class Scenario:
    """A controller + plant pair for the simulator and the bench."""

    name: str
    description: str = ""
    duration_s: float = 2.0
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    source: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        _str(self.name, "name")
        _str(self.description, "description", allow_empty=True)
        _set(self, "duration_s", _positive(self.duration_s, "duration_s"))
        _sub(self, "controller", ControllerConfig)
        _sub(self, "plant", PlantConfig)
        c, p = self.controller, self.plant
        if p.node_id != c.node_id:
            _fail("plant.axis.node_id",
                  f"{p.node_id} differs from controller.axis.node_id ({c.node_id}); "
                  "they would not hear each other on the bus")
        if not p.allow_unbounded_perturbation:
            try:
                _check_bound(p, c.force_bound, "controller.force_bound", "perturbation")
            except _FieldError as e:
                raise _rekey(e, "plant") from None
        if self.source is not None:
            _set(self, "source", str(self.source))


# --------------------------------------------------------------------------------------------
# Schemas (YAML layout) -- one source of truth for unknown-key and --set path checks
# --------------------------------------------------------------------------------------------
LEAF = None  # a value


class _Any:
    """A free-form mapping (bus.options): any key below is accepted."""

    def __repr__(self) -> str:
        return "ANY"


ANY = _Any()


def _fields_schema(cls: type) -> dict[str, Any]:
    return {f.name: LEAF for f in fields(cls) if f.name != "source"}


_BUS_SCHEMA = {"interface": LEAF, "channel": LEAF, "bitrate": LEAF, "options": ANY}

CONTROLLER_SCHEMA: Mapping[str, Any] = {
    "axis": {"node_id": LEAF},
    "mass": LEAF,
    "force_bound": LEAF,
    "law": _fields_schema(LawConfig),
    "setpoint": _fields_schema(SetpointConfig),
    "limits": _fields_schema(LimitsConfig),
    "period_us": LEAF,
    "watchdog": _fields_schema(WatchdogConfig),
    "bus": _BUS_SCHEMA,
    "realtime": _fields_schema(RealtimeConfig),
}

PLANT_SCHEMA: Mapping[str, Any] = {
    "axis": {"node_id": LEAF},
    "mass": LEAF,
    "force_bound": LEAF,
    "initial": {"position": LEAF, "velocity": LEAF},
    "integrator": LEAF,
    "perturbation": {k: _fields_schema(c) for k, c in PERTURBATION_TERMS.items()},
    "allow_unbounded_perturbation": LEAF,
    "encoder": _fields_schema(EncoderConfig),
    "period_us": LEAF,
    "seed": LEAF,
    "command_timeout_periods": LEAF,
    "status_rate_hz": LEAF,
    "debug_frames": LEAF,
    "faults": _fields_schema(FaultConfig),
    "bus": _BUS_SCHEMA,
    "realtime": _fields_schema(RealtimeConfig),
}

SCENARIO_SCHEMA: Mapping[str, Any] = {
    "name": LEAF,
    "description": LEAF,
    "duration_s": LEAF,
    "controller": CONTROLLER_SCHEMA,
    "plant": PLANT_SCHEMA,
}

# Keys a deployed controller.yaml / plant.yaml must state: there is no safe default for the
# physics of a real axis. Dicts and scenarios default them to the reference example.
REQUIRED_IN_FILE = ("mass", "force_bound")


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _all_paths(schema: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Every dotted path of *schema*, sections and values, in schema order."""
    out: list[str] = []
    for k, sub in schema.items():
        p = _join(prefix, k)
        out.append(p)
        if isinstance(sub, Mapping):
            out.extend(_all_paths(sub, p))
    return out


def _leaf_paths(schema: Mapping[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for k, sub in schema.items():
        p = _join(prefix, k)
        if isinstance(sub, Mapping):
            out.extend(_leaf_paths(sub, p))
        else:
            out.append(p)
    return out


class _Ctx:
    """Where we are: the file, the root schema and the dotted prefix of that root."""

    __slots__ = ("file", "root", "root_prefix")

    def __init__(self, file: str | None, root: Mapping[str, Any], root_prefix: str) -> None:
        self.file = file
        self.root = root
        self.root_prefix = root_prefix

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.file, key, message)

    def suggestion(self, name: str, siblings: Iterable[str], tail: str = "") -> str:
        """Closest sibling; else the same key elsewhere in the schema ("alpha" -> law.alpha).

        *tail* is the rest of a dotted --set path below *name* (``law`` + ``alpha``).
        """
        close = difflib.get_close_matches(name, list(siblings), n=1, cutoff=0.6)
        if close:
            return f"; did you mean {close[0]!r}?"
        everywhere = _all_paths(self.root)
        want = _join(name, tail)
        same = [p for p in everywhere if p == want or p.endswith("." + want)]
        if not same:
            same = [p for p in everywhere if p.rsplit(".", 1)[-1] == name]
        if not same:
            lasts = {p.rsplit(".", 1)[-1]: p for p in _leaf_paths(self.root)}
            near = difflib.get_close_matches(name, list(lasts), n=1, cutoff=0.75)
            same = [lasts[near[0]]] if near else []
        if same:
            return f"; did you mean {_join(self.root_prefix, same[0])!r}?"
        return ""


def _mapping(v: Any, ctx: _Ctx, key: str) -> dict[str, Any]:
    """A section: a mapping with string keys; null / absent = empty (all defaults)."""
    if v is None:
        return {}
    if not isinstance(v, Mapping):
        raise ctx.error(key or "(top level)", f"expected a mapping (a section), got {_desc(v)}")
    for k in v:
        if not isinstance(k, str):
            raise ctx.error(_join(key, str(k)), f"keys must be strings, got {_desc(k)}")
    return dict(v)


def _check_keys(m: Mapping[str, Any], schema: Mapping[str, Any], ctx: _Ctx, key: str) -> None:
    for k in m:
        if k not in schema:
            hint = ctx.suggestion(k, schema)
            if not hint:
                hint = f"; known keys: {', '.join(schema)}"
            raise ctx.error(_join(key, k), f"unknown key{hint}")


def _section(v: Any, cls: type, ctx: _Ctx, key: str) -> Any:
    """Build a simple section whose YAML keys are the dataclass fields."""
    m = _mapping(v, ctx, key)
    _check_keys(m, _fields_schema(cls), ctx, key)
    for f in fields(cls):
        if f.default is MISSING and f.default_factory is MISSING and f.name not in m:
            raise ctx.error(_join(key, f.name), "required key is missing")
    return _construct(cls, m, ctx, key)


def _construct(cls: type, kwargs: Mapping[str, Any], ctx: _Ctx, key: str,
               rename: Mapping[str, str] | None = None) -> Any:
    try:
        return cls(**kwargs)
    except _FieldError as e:
        k = e.key
        head, _, rest = k.partition(".")
        if rename and head in rename:
            k = rename[head] + ("." + rest if rest else "")
        raise ctx.error(_join(key, k), e.message) from None


def _take(m: Mapping[str, Any], src: str, out: dict[str, Any], dst: str | None = None) -> None:
    if src in m:
        out[dst or src] = m[src]


def _period_s(m: Mapping[str, Any], ctx: _Ctx, key: str, out: dict[str, Any]) -> None:
    if "period_us" in m:
        k = _join(key, "period_us")
        try:
            us = _positive(m["period_us"], "period_us")
        except _FieldError as e:
            raise ctx.error(k, e.message) from None
        out["period_s"] = us / 1e6


def _axis(m: Mapping[str, Any], ctx: _Ctx, key: str, out: dict[str, Any]) -> None:
    axis = _mapping(m.get("axis"), ctx, _join(key, "axis"))
    _check_keys(axis, {"node_id": LEAF}, ctx, _join(key, "axis"))
    _take(axis, "node_id", out)


def _bus(v: Any, ctx: _Ctx, key: str) -> BusConfig:
    m = _mapping(v, ctx, key)
    _check_keys(m, _BUS_SCHEMA, ctx, key)
    if "options" in m and m["options"] is not None:
        _mapping(m["options"], ctx, _join(key, "options"))
    return _construct(BusConfig, m, ctx, key)


def _controller(d: Any, ctx: _Ctx, prefix: str) -> ControllerConfig:
    m = _mapping(d, ctx, prefix)
    _check_keys(m, CONTROLLER_SCHEMA, ctx, prefix)
    kw: dict[str, Any] = {}
    _axis(m, ctx, prefix, kw)
    _take(m, "mass", kw)
    _take(m, "force_bound", kw)
    _period_s(m, ctx, prefix, kw)
    for name, cls in (("law", LawConfig), ("setpoint", SetpointConfig), ("limits", LimitsConfig),
                      ("watchdog", WatchdogConfig), ("realtime", RealtimeConfig)):
        kw[name] = _section(m.get(name), cls, ctx, _join(prefix, name))
    kw["bus"] = _bus(m.get("bus"), ctx, _join(prefix, "bus"))
    kw["source"] = ctx.file
    return _construct(ControllerConfig, kw, ctx, prefix, ControllerConfig._KEYS)


def _plant(d: Any, ctx: _Ctx, prefix: str) -> PlantConfig:
    m = _mapping(d, ctx, prefix)
    _check_keys(m, PLANT_SCHEMA, ctx, prefix)
    kw: dict[str, Any] = {}
    _axis(m, ctx, prefix, kw)
    for k in ("mass", "force_bound", "integrator", "allow_unbounded_perturbation", "seed",
              "command_timeout_periods", "status_rate_hz", "debug_frames"):
        _take(m, k, kw)
    init_key = _join(prefix, "initial")
    init = _mapping(m.get("initial"), ctx, init_key)
    _check_keys(init, PLANT_SCHEMA["initial"], ctx, init_key)
    _take(init, "position", kw, "initial_position")
    _take(init, "velocity", kw, "initial_velocity")
    pkey = _join(prefix, "perturbation")
    pert = _mapping(m.get("perturbation"), ctx, pkey)
    _check_keys(pert, PLANT_SCHEMA["perturbation"], ctx, pkey)
    # A term set to null is absent: `--set plant.perturbation.binary=null` removes it.
    kw["perturbations"] = tuple(
        _section(pert[name], cls, ctx, _join(pkey, name))
        for name, cls in PERTURBATION_TERMS.items() if pert.get(name) is not None
    )
    _period_s(m, ctx, prefix, kw)
    kw["encoder"] = _section(m.get("encoder"), EncoderConfig, ctx, _join(prefix, "encoder"))
    kw["faults"] = _section(m.get("faults"), FaultConfig, ctx, _join(prefix, "faults"))
    kw["bus"] = _bus(m.get("bus"), ctx, _join(prefix, "bus"))
    kw["realtime"] = _section(m.get("realtime"), RealtimeConfig, ctx, _join(prefix, "realtime"))
    kw["source"] = ctx.file
    return _construct(PlantConfig, kw, ctx, prefix, PlantConfig._KEYS)


def controller_config_from_dict(d: Mapping[str, Any] | None, file: str | Path | None = None,
                                prefix: str = "") -> ControllerConfig:
    """Validate a controller.yaml-shaped dict; missing keys take the reference-example defaults.

    *prefix* is prepended to every error key (``"controller"`` inside a scenario).
    """
    ctx = _Ctx(None if file is None else str(file), CONTROLLER_SCHEMA, prefix)
    return _controller(d, ctx, prefix)


def plant_config_from_dict(d: Mapping[str, Any] | None, file: str | Path | None = None,
                           prefix: str = "") -> PlantConfig:
    """Validate a plant.yaml-shaped dict; missing keys take the reference-example defaults."""
    ctx = _Ctx(None if file is None else str(file), PLANT_SCHEMA, prefix)
    return _plant(d, ctx, prefix)


def scenario_from_dict(d: Mapping[str, Any] | None, file: str | Path | None = None,
                       default_name: str | None = None) -> Scenario:
    """Validate a scenario dict. ``name`` defaults to *default_name* (the file's stem)."""
    f = None if file is None else str(file)
    ctx = _Ctx(f, SCENARIO_SCHEMA, "")
    m = _mapping(d, ctx, "")
    _check_keys(m, SCENARIO_SCHEMA, ctx, "")
    kw: dict[str, Any] = {}
    for k in ("name", "description", "duration_s"):
        _take(m, k, kw)
    if "name" not in kw:
        if default_name is None:
            raise ctx.error("name", "required key is missing")
        kw["name"] = default_name
    kw["controller"] = _controller(m.get("controller"),
                                   _Ctx(f, CONTROLLER_SCHEMA, "controller"), "controller")
    kw["plant"] = _plant(m.get("plant"), _Ctx(f, PLANT_SCHEMA, "plant"), "plant")
    kw["source"] = f
    return _construct(Scenario, kw, ctx, "")


# --------------------------------------------------------------------------------------------
# YAML reading
# --------------------------------------------------------------------------------------------
class _Loader(yaml.SafeLoader):
    """SafeLoader + YAML 1.2 floats (``1e4``, ``-2.5E-3`` without a dot)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _walk(node: yaml.Node, file: str, path: str, lines: dict[str, int], seen: set[int]) -> None:
    """Record each key's line and refuse duplicate keys (PyYAML would keep the last one)."""
    if id(node) in seen:
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first: dict[str, int] = {}
        for knode, vnode in node.value:
            name = str(knode.value) if isinstance(knode, yaml.ScalarNode) else "?"
            p = _join(path, name)
            line = knode.start_mark.line + 1
            if name in first and name != "<<":
                raise ConfigError(file, p, f"duplicate key (line {line}; first at line "
                                           f"{first[name]})", line=line)
            first[name] = line
            lines.setdefault(p, line)
            _walk(vnode, file, p, lines, seen)
    elif isinstance(node, yaml.SequenceNode):
        for item in node.value:
            _walk(item, file, path, lines, seen)


def load_yaml(path: str | Path) -> tuple[Any, dict[str, int]]:
    """Read *path* -> (data, {dotted key: line}). Any problem is a ConfigError naming the file."""
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(file, "(file)", "no such file") from None
    except IsADirectoryError:
        raise ConfigError(file, "(file)", "is a directory, expected a YAML file") from None
    except OSError as e:
        raise ConfigError(file, "(file)", f"cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(file, "(file)", f"not UTF-8 text ({e.reason} at byte {e.start})") from None
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        lines: dict[str, int] = {}
        if node is None:
            return None, lines
        _walk(node, file, "", lines, set())
        return loader.construct_document(node), lines
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        what = " ".join(x for x in (e.context, e.problem) if x) or "syntax error"
        if mark is None:
            raise ConfigError(file, "(file)", f"invalid YAML: {what}") from None
        raise ConfigError(file, f"line {mark.line + 1}, column {mark.column + 1}",
                          f"invalid YAML: {what}", line=mark.line + 1) from None
    except yaml.YAMLError as e:
        raise ConfigError(file, "(file)", f"invalid YAML: {e}") from None
    finally:
        loader.dispose()


# --------------------------------------------------------------------------------------------
# --set overrides
# --------------------------------------------------------------------------------------------
def parse_override(text: str, file: str | Path | None = None) -> tuple[str, Any]:
    """``"a.b.c=value"`` -> ("a.b.c", yaml value). ``--set law.alpha=0.3``."""
    key, sep, raw = str(text).partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(file, key or str(text), f"--set {text!r}: expected KEY=VALUE")
    if any(not part for part in key.split(".")):
        raise ConfigError(file, key, f"--set {text!r}: empty component in the dotted key")
    try:
        value = yaml.load(raw, Loader=_Loader)  # _Loader is a SafeLoader
    except yaml.YAMLError as e:
        why = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(file, key, f"--set {text!r}: value is not valid YAML ({why})") from None
    return key, value


def apply_overrides(data: Mapping[str, Any] | None, overrides: Iterable[str],
                    file: str | Path | None, schema: Mapping[str, Any] | None = None
                    ) -> dict[str, Any]:
    """Return a deep copy of *data* with each ``"dotted.key=value"`` applied, in order.

    With *schema* (the loaders pass theirs) a path outside the schema is refused here, naming the
    key; without it the validation that follows refuses it. Intermediate sections are created.
    """
    if isinstance(overrides, str):
        overrides = (overrides,)
    f = None if file is None else str(file)
    out: dict[str, Any] = copy.deepcopy(dict(data)) if data else {}
    for text in overrides:
        key, value = parse_override(text, f)
        parts = key.split(".")
        node: Any = schema
        cur = out
        for i, part in enumerate(parts):
            here = ".".join(parts[: i + 1])
            if isinstance(node, Mapping):
                if part not in node:
                    ctx = _Ctx(f, schema or {}, "")
                    hint = (ctx.suggestion(part, node, ".".join(parts[i + 1:]))
                            or f"; known keys: {', '.join(node)}")
                    raise ConfigError(f, here, f"--set {text!r}: unknown key{hint}")
                node = node[part]
                if node is LEAF and i < len(parts) - 1:
                    raise ConfigError(f, here, f"--set {text!r}: {here} is a value, not a section")
            if i == len(parts) - 1:
                cur[part] = value
                break
            nxt = cur.get(part)
            if nxt is None:
                nxt = cur[part] = {}
            elif not isinstance(nxt, dict):
                raise ConfigError(f, here, f"--set {text!r}: {here} is {_desc(nxt)}, not a section")
            cur = nxt
    return out


def _override_keys(overrides: Iterable[str]) -> list[str]:
    if isinstance(overrides, str):
        overrides = (overrides,)
    return [str(o).partition("=")[0].strip() for o in overrides]


@contextlib.contextmanager
def _located(file: str, lines: Mapping[str, int], overridden: list[str]) -> Iterator[None]:
    """Add the YAML line (or 'value from --set') to errors raised while validating *file*."""
    try:
        yield
    except ConfigError as e:
        if isinstance(e, _FieldError) or e.line is not None or e.file != file:
            raise
        key = e.key
        if any(key == o or key.startswith(o + ".") or o.startswith(key + ".")
               for o in overridden):
            raise ConfigError(e.file, key, f"{e.message} (value from --set)") from None
        probe = key
        while probe and probe not in lines:
            probe = probe.rpartition(".")[0]
        if probe:
            raise ConfigError(e.file, key, f"{e.message} (line {lines[probe]})",
                              line=lines[probe]) from None
        raise


def _top(data: Any, file: str) -> dict[str, Any]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(file, "(top level)", f"expected a mapping of keys, got {_desc(data)}")
    return dict(data)


def _require(data: Mapping[str, Any], keys: Iterable[str], file: str, prefix: str = "") -> None:
    for k in keys:
        if k not in data:
            raise ConfigError(file, _join(prefix, k),
                              "required key is missing (a real axis has no default for it)")


def load_controller_config(path: str | Path, overrides: Iterable[str] = ()) -> ControllerConfig:
    """Read controller.yaml (``mass`` and ``force_bound`` must be stated) + ``--set`` overrides."""
    file = str(path)
    raw, lines = load_yaml(path)
    data = apply_overrides(_top(raw, file), overrides, file, CONTROLLER_SCHEMA)
    with _located(file, lines, _override_keys(overrides)):
        _require(data, REQUIRED_IN_FILE, file)
        return controller_config_from_dict(data, file)


def load_plant_config(path: str | Path, overrides: Iterable[str] = ()) -> PlantConfig:
    """Read plant.yaml (``mass`` and ``force_bound`` must be stated) + ``--set`` overrides."""
    file = str(path)
    raw, lines = load_yaml(path)
    data = apply_overrides(_top(raw, file), overrides, file, PLANT_SCHEMA)
    with _located(file, lines, _override_keys(overrides)):
        _require(data, REQUIRED_IN_FILE, file)
        return plant_config_from_dict(data, file)


_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def scenario_path(name_or_path: str | Path) -> Path:
    """A bare name -> <config>/scenarios/<name>.yaml; anything path-like is used as is."""
    if isinstance(name_or_path, Path):
        return name_or_path
    s = str(name_or_path)
    if "/" in s or "\\" in s or s.endswith((".yaml", ".yml")) or not _NAME_RE.match(s):
        return Path(s)
    p = paths.scenarios_dir() / f"{s}.yaml"
    if not p.is_file():
        known = list_scenarios()
        close = difflib.get_close_matches(s, known, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(str(p), "(file)",
                          f"no scenario named {s!r}{hint} (known: {', '.join(known) or 'none'})")
    return p


def load_scenario(name_or_path: str | Path, overrides: Iterable[str] = ()) -> Scenario:
    """Load a scenario by name (``"friction"``) or path; override keys start with
    ``controller.``, ``plant.`` or a top-level key (``duration_s=5``)."""
    path = scenario_path(name_or_path)
    file = str(path)
    raw, lines = load_yaml(path)
    data = apply_overrides(_top(raw, file), overrides, file, SCENARIO_SCHEMA)
    with _located(file, lines, _override_keys(overrides)):
        return scenario_from_dict(data, file, default_name=path.stem)


def list_scenarios() -> list[str]:
    """Sorted names of the shipped scenarios (the stems of scenarios/*.yaml)."""
    d = paths.scenarios_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.yaml") if p.is_file())


# --------------------------------------------------------------------------------------------
# Config -> plain dict (trace metadata); the result loads back to an equal config
# --------------------------------------------------------------------------------------------
def _plain(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return to_dict(v)
    return v


def _period_us(period_s: float) -> float | int:
    us = period_s * 1e6
    r = round(us)
    return r if abs(us - r) <= 1e-9 * max(1.0, abs(us)) else us


def _fields_dict(obj: Any) -> dict[str, Any]:
    return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj) if f.name != "source"}


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON/YAML-able dict in the YAML layout (``source`` left out).

    ``controller_config_from_dict(to_dict(c)) == c`` (likewise plant, scenario).
    """
    if isinstance(cfg, ControllerConfig):
        return {
            "axis": {"node_id": cfg.node_id},
            "mass": cfg.mass,
            "force_bound": cfg.force_bound,
            "law": _fields_dict(cfg.law),
            "setpoint": _fields_dict(cfg.setpoint),
            "limits": _fields_dict(cfg.limits),
            "period_us": _period_us(cfg.period_s),
            "watchdog": _fields_dict(cfg.watchdog),
            "bus": _fields_dict(cfg.bus),
            "realtime": _fields_dict(cfg.realtime),
        }
    if isinstance(cfg, PlantConfig):
        return {
            "axis": {"node_id": cfg.node_id},
            "mass": cfg.mass,
            "force_bound": cfg.force_bound,
            "initial": {"position": cfg.initial_position, "velocity": cfg.initial_velocity},
            "integrator": cfg.integrator,
            "perturbation": {t.term: _fields_dict(t) for t in cfg.perturbations},
            "allow_unbounded_perturbation": cfg.allow_unbounded_perturbation,
            "encoder": _fields_dict(cfg.encoder),
            "period_us": _period_us(cfg.period_s),
            "seed": cfg.seed,
            "command_timeout_periods": cfg.command_timeout_periods,
            "status_rate_hz": cfg.status_rate_hz,
            "debug_frames": cfg.debug_frames,
            "faults": _fields_dict(cfg.faults),
            "bus": _fields_dict(cfg.bus),
            "realtime": _fields_dict(cfg.realtime),
        }
    if isinstance(cfg, Scenario):
        return {
            "name": cfg.name,
            "description": cfg.description,
            "duration_s": cfg.duration_s,
            "controller": to_dict(cfg.controller),
            "plant": to_dict(cfg.plant),
        }
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return _fields_dict(cfg)
    raise TypeError(f"to_dict: not a config dataclass: {type(cfg).__name__}")

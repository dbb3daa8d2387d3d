"""The plant's config sections: perturbation terms, encoder, injected faults, the emulated axis."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import ClassVar

from otsm_rt.codec import ID_MASK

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
    _desc,
    _fail,
    _fraction,
    _int,
    _int_opt,
    _nonneg,
    _num,
    _positive,
    _set,
    _sub,
)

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

# How the emulated encoder reports velocity (plant_emulator.encoder implements them).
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
    flood_id: int = ID_MASK  # the highest (least urgent) standard id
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
        _set(self, "flood_id", _int(self.flood_id, "flood_id", lo=0, hi=ID_MASK))
        _set(self, "ignore_commands", _bool(self.ignore_commands, "ignore_commands"))


INTEGRATORS = ("zoh", "euler")


@dataclass(frozen=True)
class PlantConfig:
    """Everything ``otsm-plant`` (and the offline simulator) needs about the emulated axis."""

    node_id: int = 0
    mass: float = REFERENCE_MASS
    force_bound: float = REFERENCE_FORCE_BOUND
    initial_position: float = -1.0
    initial_velocity: float = 0.0
    integrator: str = "zoh"
    perturbations: tuple[PerturbationConfig, ...] = ()
    allow_unbounded_perturbation: bool = False
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    period_s: float = DEFAULT_PERIOD_S
    seed: int | None = 0
    command_timeout_periods: float = 3.0
    arm_commands: int = 3
    stale_command_periods: float = 3.0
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
        _set(self, "arm_commands", _int(self.arm_commands, "arm_commands", lo=1))
        age = _num(self.stale_command_periods, "stale_command_periods")
        if age < 1.0:
            _fail("stale_command_periods",
                  f"must be >= 1 (an answer arrives one period after its sample), got {age:g}")
        _set(self, "stale_command_periods", age)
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

"""Typed, validated configuration: YAML -> frozen dataclasses.

Why so strict: these files drive a moving axis. A mistyped key silently falling back to a default,
a boolean where a number belongs, or a perturbation the law cannot reject must stop the program at
start-up with the file and the dotted key -- not show up as odd behaviour at 1 kHz.

Every error is a :class:`ConfigError` ``"<file>: <dotted.key>: <message>"``. The dataclasses
validate themselves in ``__post_init__`` too, so a config built in code (``dataclasses.replace``
in a parameter sweep) obeys the same rules as one read from a file.

Modules, each importing only those on a lower floor: ``fields`` (ConfigError, validators) <- ``common``
(axis defaults, bus, realtime) <- ``controller`` / ``plant`` (their sections) <- ``scenario`` <-
``loader`` (YAML layout, files, ``--set``, to_dict). The public names are those listed here;
callers import them from the package.
"""

from otsm_rt.laws import LAW_KINDS

from .common import (
    DEFAULT_PERIOD_S,
    GC_MODES,
    REFERENCE_FORCE_BOUND,
    REFERENCE_MASS,
    BusConfig,
    RealtimeConfig,
)
from .controller import (
    ControllerConfig,
    LawConfig,
    LimitsConfig,
    SetpointConfig,
    WatchdogConfig,
)
from .fields import ConfigError, FrozenDict
from .loader import (
    ANY,
    CONTROLLER_SCHEMA,
    LEAF,
    PLANT_SCHEMA,
    REQUIRED_IN_FILE,
    SCENARIO_SCHEMA,
    apply_overrides,
    controller_config_from_dict,
    list_scenarios,
    load_controller_config,
    load_plant_config,
    load_scenario,
    load_yaml,
    parse_override,
    plant_config_from_dict,
    scenario_from_dict,
    scenario_path,
    to_dict,
)
from .plant import (
    DAHL_STIFFNESS,
    FRICTION_MODELS,
    INTEGRATORS,
    PERTURBATION_TERMS,
    SWITCHING,
    VELOCITY_SOURCES,
    BinaryConfig,
    ConstantConfig,
    EncoderConfig,
    FaultConfig,
    FrictionConfig,
    HarmonicConfig,
    PerturbationConfig,
    PlantConfig,
)
from .scenario import Scenario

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
    # choices, defaults and schema markers, importable as before
    "REFERENCE_MASS",
    "REFERENCE_FORCE_BOUND",
    "DEFAULT_PERIOD_S",
    "LAW_KINDS",
    "GC_MODES",
    "FRICTION_MODELS",
    "DAHL_STIFFNESS",
    "SWITCHING",
    "VELOCITY_SOURCES",
    "INTEGRATORS",
    "LEAF",
    "ANY",
    "REQUIRED_IN_FILE",
]

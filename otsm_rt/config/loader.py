"""The YAML layout: schemas, dict -> config, YAML reading with line numbers, ``--set``, to_dict.

YAML is read with two deliberate departures from PyYAML's YAML 1.1 defaults: ``1e4`` is a float
(YAML 1.1 reads it as a string) and duplicate keys are an error (PyYAML keeps the last one).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import difflib
import re
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

import yaml

from otsm_rt import paths

from .common import _BUS_RESERVED, BusConfig, RealtimeConfig
from .controller import (
    ControllerConfig,
    LawConfig,
    LimitsConfig,
    SetpointConfig,
    WatchdogConfig,
)
from .fields import ConfigError, _desc, _FieldError, _join, _positive
from .plant import PERTURBATION_TERMS, EncoderConfig, FaultConfig, PlantConfig
from .scenario import Scenario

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


_BUS_SCHEMA = {**{k: LEAF for k in _BUS_RESERVED}, "options": ANY}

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
    "arm_commands": LEAF,
    "stale_command_periods": LEAF,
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
              "command_timeout_periods", "arm_commands", "stale_command_periods",
              "status_rate_hz", "debug_frames"):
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
            "arm_commands": cfg.arm_commands,
            "stale_command_periods": cfg.stale_command_periods,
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

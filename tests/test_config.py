"""otsm_rt.config: every bad input is a ConfigError naming the file and the dotted key."""

from __future__ import annotations

import ast
import dataclasses
import json
import math
import pickle
import re
from pathlib import Path

import pytest

from otsm_rt import config as cfgmod
from otsm_rt import paths
from otsm_rt.config import (
    BinaryConfig,
    BusConfig,
    ConfigError,
    ConstantConfig,
    ControllerConfig,
    FrictionConfig,
    FrozenDict,
    HarmonicConfig,
    LawConfig,
    LimitsConfig,
    PlantConfig,
    RealtimeConfig,
    Scenario,
    apply_overrides,
    controller_config_from_dict,
    list_scenarios,
    load_controller_config,
    load_plant_config,
    load_scenario,
    plant_config_from_dict,
    scenario_from_dict,
    to_dict,
)
from otsm_rt.config import loader as cfgloader

FIXTURES = Path(__file__).parent / "files" / "config"
CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
CONTROLLER_YAML = CONFIG_DIR / "controller.yaml"
PLANT_YAML = CONFIG_DIR / "plant.yaml"
REFERENCE_SCENARIOS = ("none", "friction", "harmonic", "binary")

LOADERS = {
    "controller": load_controller_config,
    "plant": load_plant_config,
    "scenario": load_scenario,
}


@pytest.fixture(autouse=True)
def _checkout_config(monkeypatch):
    """Resolve scenario names against this checkout, whatever the caller's environment says."""
    monkeypatch.delenv(paths.ENV_CONFIG_DIR, raising=False)


def _fixture_cases() -> list:
    cases = []
    for p in sorted(FIXTURES.glob("*.yaml")):
        head = p.read_text().splitlines()[:2]
        key = re.match(r"# expect-key: (.*)$", head[0]).group(1)
        frag = re.match(r"# expect: (.*)$", head[1]).group(1)
        kind = p.name.split("_", 1)[0]
        cases.append(pytest.param(kind, p, key, frag, id=p.stem))
    return cases


def _raises(fn, *args, **kwargs) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)
    return info.value


# --------------------------------------------------------------------------------------------
# Bad files: one fixture per case, the expected key and message in the fixture's header
# --------------------------------------------------------------------------------------------
def test_fixture_directory_is_populated():
    kinds = {p.name.split("_", 1)[0] for p in FIXTURES.glob("*.yaml")}
    assert kinds == set(LOADERS)
    assert len(list(FIXTURES.glob("*.yaml"))) >= 60


@pytest.mark.parametrize(("kind", "path", "key", "fragment"), _fixture_cases())
def test_bad_config_names_file_and_key(kind, path, key, fragment):
    e = _raises(LOADERS[kind], path)
    assert e.file == str(path)
    if key.startswith("line "):
        assert e.key.startswith(key), e
    else:
        assert e.key == key, e
    assert fragment in e.message, e
    assert str(e) == f"{path}: {e.key}: {e.message}"
    assert isinstance(e, ValueError)


def test_yaml_syntax_error_reports_line():
    e = _raises(load_controller_config, FIXTURES / "controller_bad_indent.yaml")
    assert e.line is not None
    text = (FIXTURES / "controller_bad_indent.yaml").read_text().splitlines()
    assert "beta" in text[e.line - 1]


def test_value_error_reports_line_of_key():
    path = FIXTURES / "controller_alpha_zero.yaml"
    e = _raises(load_controller_config, path)
    assert e.line is not None
    assert "alpha" in path.read_text().splitlines()[e.line - 1]
    assert f"(line {e.line})" in e.message


def test_duplicate_key_is_refused_not_last_wins():
    e = _raises(load_controller_config, FIXTURES / "controller_duplicate_key.yaml")
    assert "first at line" in e.message


# --------------------------------------------------------------------------------------------
# Unreadable files
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("loader", [load_controller_config, load_plant_config, load_scenario])
def test_missing_file(tmp_path, loader):
    path = tmp_path / "nope.yaml"
    e = _raises(loader, path)
    assert e.file == str(path)
    assert "no such file" in e.message
    assert str(path) in str(e)


def test_directory_is_not_a_file(tmp_path):
    e = _raises(load_controller_config, tmp_path)
    assert e.file == str(tmp_path) and "directory" in e.message


def test_not_utf8(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(b"mass: 0.1\nforce_bound: 1.0\n# \xe9t\xe9\n")
    e = _raises(load_controller_config, p)
    assert e.file == str(p) and "UTF-8" in e.message


def test_multiple_documents_refused(tmp_path):
    p = tmp_path / "two.yaml"
    p.write_text("mass: 0.1\nforce_bound: 1.0\n---\nmass: 0.2\n")
    e = _raises(load_controller_config, p)
    assert e.file == str(p) and "invalid YAML" in e.message


# --------------------------------------------------------------------------------------------
# Shipped files
# --------------------------------------------------------------------------------------------
def test_shipped_controller_yaml_equals_documented_defaults():
    c = load_controller_config(CONTROLLER_YAML)
    assert c == ControllerConfig(bus=BusConfig(interface="socketcan", channel="vcan0"))
    assert c.source == str(CONTROLLER_YAML)
    assert (c.node_id, c.mass, c.force_bound, c.law.alpha, c.period_s) == (0, 0.1, 1.0, 0.6, 1e-3)
    assert c.watchdog.feedback_timeout_periods == 10.0
    assert math.isclose(c.feedback_timeout_s, 10e-3)
    assert c.watchdog.max_feedback_age_periods == 2.0 and c.watchdog.safe_state == "zero"
    assert math.isclose(c.max_feedback_age_s, 2e-3)


def test_shipped_plant_yaml_equals_documented_defaults():
    p = load_plant_config(PLANT_YAML)
    assert p == PlantConfig(perturbations=(FrictionConfig(),),
                            bus=BusConfig(interface="socketcan", channel="vcan0"))
    assert p.integrator == "zoh"
    assert (p.initial_position, p.initial_velocity) == (-1.0, 0.0)
    assert p.perturbation_bound == 0.5 < p.force_bound


@pytest.mark.parametrize(("path", "schema"), [(CONTROLLER_YAML, cfgmod.CONTROLLER_SCHEMA),
                                              (PLANT_YAML, cfgmod.PLANT_SCHEMA)])
def test_shipped_files_document_every_key(path, schema):
    """The templates users copy to /etc/otsm/ must mention every key (set or in a comment)."""
    text = path.read_text()
    for leaf in cfgloader._leaf_paths(schema):
        name = leaf.rsplit(".", 1)[-1]
        assert re.search(rf"^\s*#?\s*{re.escape(name)}:", text, re.M), f"{path}: {leaf} undocumented"
    assert text.count("#") > 40


def test_shipped_files_comment_every_set_key():
    """Every key line is explained: a comment on the line or within the lines just above."""
    for path in (CONTROLLER_YAML, PLANT_YAML):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if not re.match(r"^\s*[a-z_]+:", line):
                continue
            block = lines[max(0, i - 4): i + 1]
            assert any("#" in b for b in block), f"{path}:{i + 1}: {line.strip()} uncommented"


def test_list_scenarios_sorted_and_complete():
    names = list_scenarios()
    assert names == sorted(names)
    assert set(REFERENCE_SCENARIOS) <= set(names)
    for n in names:
        assert load_scenario(n).name == n


@pytest.mark.parametrize("name", REFERENCE_SCENARIOS)
def test_reference_scenarios_match_the_paper(name):
    s = load_scenario(name)
    c, p = s.controller, s.plant
    assert s.source == str(paths.scenarios_dir() / f"{name}.yaml")
    assert s.duration_s == 2.0
    assert (c.mass, c.force_bound, c.law.kind, c.law.alpha) == (0.1, 1.0, "otsm", 0.6)
    assert (p.mass, p.force_bound) == (0.1, 1.0)
    assert (p.initial_position, p.initial_velocity) == (-1.0, 0.0)
    assert c.period_s == p.period_s == 1e-3
    assert p.integrator == "euler"
    assert c.node_id == p.node_id
    assert p.perturbation_bound < c.force_bound
    kinds = [t.term for t in p.perturbations]
    assert kinds == ([] if name == "none" else [name])
    if name == "friction":
        (f,) = p.perturbations
        assert f.model == "dahl" and f.coulomb == 0.5
        assert f.coulomb / f.stiffness < 1e-3  # presliding short against the unit motion
    if name == "harmonic":
        assert p.perturbations == (HarmonicConfig(amplitude=0.5, omega=20.0),)
    if name == "binary":
        (b,) = p.perturbations
        assert b.amplitude == 0.5 and b.switching == "poisson" and b.hold_s == 0.1
        assert b.seed is not None and p.seed is not None  # reproducible


def test_twisting_scenario():
    s = load_scenario("twisting_alpha03")
    assert 0 < s.controller.law.alpha < 0.5


def test_scenario_by_path_and_by_name_agree(tmp_path):
    by_name = load_scenario("harmonic")
    by_path = load_scenario(str(paths.scenarios_dir() / "harmonic.yaml"))
    assert by_name == by_path
    assert load_scenario(paths.scenarios_dir() / "harmonic.yaml") == by_name


def test_unknown_scenario_name_suggests():
    e = _raises(load_scenario, "fricton")
    assert e.key == "(file)"
    assert "did you mean 'friction'" in e.message
    assert "fricton.yaml" in e.file


def test_scenario_dir_follows_env(tmp_path, monkeypatch):
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "mine.yaml").write_text("description: only defaults\n")
    monkeypatch.setenv(paths.ENV_CONFIG_DIR, str(tmp_path))
    assert list_scenarios() == ["mine"]
    s = load_scenario("mine")
    assert s.name == "mine"  # defaults to the file stem
    assert s.controller == ControllerConfig() and s.plant == PlantConfig()
    assert s.duration_s == 2.0


def test_scenario_defaults_are_the_reference_example():
    s = scenario_from_dict({"name": "x"})
    assert (s.controller.mass, s.controller.force_bound, s.controller.law.alpha) == (0.1, 1, 0.6)
    assert (s.plant.initial_position, s.plant.initial_velocity) == (-1.0, 0.0)
    assert s.controller.period_s == 1e-3 and s.controller.node_id == 0
    assert s.controller.watchdog.feedback_timeout_periods == 10.0
    assert FrictionConfig().coulomb == 0.5
    assert BinaryConfig() == BinaryConfig(amplitude=0.5, switching="poisson", hold_s=0.1)
    e = _raises(scenario_from_dict, {})
    assert e.key == "name"


# --------------------------------------------------------------------------------------------
# Perturbation bound (|xi| < U)
# --------------------------------------------------------------------------------------------
def _plant_file(tmp_path, extra: str = "") -> Path:
    p = tmp_path / "plant.yaml"
    p.write_text("mass: 0.1\nforce_bound: 1.0\nperturbation:\n  friction: {coulomb: 0.5}\n"
                 "  harmonic: {amplitude: 0.6, omega: 20.0}\n" + extra)
    return p


def test_perturbation_sum_at_or_above_bound_refused(tmp_path):
    path = _plant_file(tmp_path)
    e = _raises(load_plant_config, path)
    assert e.key == "perturbation" and e.file == str(path)
    assert "1.1" in e.message and "allow_unbounded_perturbation" in e.message


def test_perturbation_sum_accepted_with_allow_flag(tmp_path):
    p = load_plant_config(_plant_file(tmp_path, "allow_unbounded_perturbation: true\n"))
    assert math.isclose(p.perturbation_bound, 1.1)
    assert [t.term for t in p.perturbations] == ["friction", "harmonic"]
    p2 = load_plant_config(_plant_file(tmp_path), ["allow_unbounded_perturbation=true"])
    assert p2 == p


def test_bound_uses_absolute_values():
    d = {"perturbation": {"harmonic": {"amplitude": -0.6}, "constant": {"value": -0.5}}}
    e = _raises(plant_config_from_dict, d, "f.yaml")
    assert e.key == "perturbation"
    assert plant_config_from_dict({"perturbation": {"constant": {"value": -0.9}}}
                                  ).perturbation_bound == 0.9


def test_scenario_checks_plant_bound_against_controller_force_bound():
    d = {"name": "x", "controller": {"force_bound": 0.6},
         "plant": {"perturbation": {"harmonic": {"amplitude": 0.6}}}}
    e = _raises(scenario_from_dict, d, "s.yaml")
    assert e.key == "plant.perturbation" and "controller.force_bound" in e.message
    d["plant"]["allow_unbounded_perturbation"] = True
    assert scenario_from_dict(d).plant.perturbation_bound == 0.6
    # below the bound on both sides: fine
    d = {"name": "x", "controller": {"force_bound": 0.7},
         "plant": {"perturbation": {"harmonic": {"amplitude": 0.6}}}}
    assert scenario_from_dict(d).controller.force_bound == 0.7


# --------------------------------------------------------------------------------------------
# --set overrides
# --------------------------------------------------------------------------------------------
def test_override_applies_before_validation():
    c = load_controller_config(CONTROLLER_YAML, ["law.alpha=0.3", "axis.node_id=5",
                                                 "period_us=500", "realtime.cpus=[1, 0]"])
    assert (c.law.alpha, c.node_id, c.period_s, c.realtime.cpus) == (0.3, 5, 5e-4, (1, 0))


def test_override_later_wins():
    c = load_controller_config(CONTROLLER_YAML, ["law.alpha=0.3", "law.alpha=0.9"])
    assert c.law.alpha == 0.9


def test_override_invalid_value_names_key_and_origin():
    e = _raises(load_controller_config, CONTROLLER_YAML, ["law.alpha=-1"])
    assert e.key == "law.alpha" and e.file == str(CONTROLLER_YAML)
    assert "--set" in e.message


@pytest.mark.parametrize(("override", "key", "fragment"), [
    ("law.alpah=0.3", "law.alpah", "did you mean 'alpha'"),
    ("alpha=0.3", "alpha", "did you mean 'law.alpha'"),
    ("nosuch.thing=1", "nosuch", "known keys"),
    ("mass.value=1", "mass", "is a value, not a section"),
    ("law.alpha", "law.alpha", "expected KEY=VALUE"),
    ("=3", "=3", "expected KEY=VALUE"),
    ("law..alpha=1", "law..alpha", "empty component"),
    ("law.alpha=[1", "law.alpha", "not valid YAML"),
])
def test_bad_override(override, key, fragment):
    e = _raises(load_controller_config, CONTROLLER_YAML, [override])
    assert e.key == key, e
    assert fragment in e.message, e
    assert e.file == str(CONTROLLER_YAML)


def test_override_value_parsed_as_yaml():
    p = load_plant_config(PLANT_YAML, ["perturbation.friction.stiffness=2e4",
                                       "faults.flood_id=0x123", "seed=null",
                                       "perturbation.binary={amplitude: 0.2}"])
    assert p.perturbations[0].stiffness == 2e4
    assert p.faults.flood_id == 0x123 and p.seed is None
    assert p.perturbations[1] == BinaryConfig(amplitude=0.2)


def test_override_null_removes_a_term_and_creates_sections():
    p = load_plant_config(PLANT_YAML, ["perturbation.friction=null"])
    assert p.perturbations == ()
    p = load_plant_config(PLANT_YAML, ["perturbation.harmonic.amplitude=0.3"])
    assert HarmonicConfig(amplitude=0.3) in p.perturbations


def test_bus_options_are_free_form():
    c = load_controller_config(CONTROLLER_YAML, ["bus.options.receive_own_messages=true"])
    assert dict(c.bus.options) == {"receive_own_messages": True}
    assert {**c.bus.options} == {"receive_own_messages": True}


def test_scenario_overrides_use_section_prefixes():
    s = load_scenario("friction", ["controller.law.alpha=0.7", "plant.integrator=zoh",
                                   "duration_s=5", "description=changed"])
    assert (s.controller.law.alpha, s.plant.integrator, s.duration_s) == (0.7, "zoh", 5.0)
    e = _raises(load_scenario, "friction", ["law.alpha=0.7"])
    assert e.key == "law" and "controller.law.alpha" in e.message
    e = _raises(load_scenario, "friction", ["plant.perturbation.friction.coulomb=-1"])
    assert e.key == "plant.perturbation.friction.coulomb"


def test_apply_overrides_copies_and_creates():
    data = {"law": {"alpha": 0.6}}
    out = apply_overrides(data, ["law.alpha=0.3", "setpoint.position=1"], "f.yaml")
    assert data == {"law": {"alpha": 0.6}}
    assert out == {"law": {"alpha": 0.3}, "setpoint": {"position": 1}}
    # without a schema the validation that follows catches an unknown path, naming it
    out = apply_overrides({}, ["law.alpah=1"], "f.yaml")
    e = _raises(controller_config_from_dict, out, "f.yaml")
    assert e.key == "law.alpah"
    # through a non-mapping value
    e = _raises(apply_overrides, {"mass": 0.1}, ["mass.x=1"], "f.yaml")
    assert e.key == "mass" and e.file == "f.yaml"


# --------------------------------------------------------------------------------------------
# Types: every leaf of the shipped files is checked (bool is not a number, etc.)
# --------------------------------------------------------------------------------------------
def _leaves(d, prefix=""):
    for k, v in d.items():
        p = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and k != "options":
            yield from _leaves(v, p)
        elif k != "options":
            yield p, v


def _wrong_type_cases():
    cases = []
    for path, loader in ((CONTROLLER_YAML, load_controller_config),
                         (PLANT_YAML, load_plant_config)):
        data, _ = cfgmod.load_yaml(path)  # YAML 1.2 floats, as the loaders read them
        for key, value in _leaves(data):
            if isinstance(value, bool):
                bad = ["1", "'true'"]
            elif isinstance(value, int | float):
                bad = ["true", "'1'", ".nan", ".inf", "[1]"]
            elif isinstance(value, str):
                bad = ["[x]", "{a: 1}"] if key == "bus.channel" else ["5", "[x]"]
            else:  # null-valued optional keys
                bad = ["true", "{a: 1}"]
            for b in bad:
                if key == "realtime.cpus" and b in ("[1]",):
                    continue
                cases.append(pytest.param(loader, path, key, b, id=f"{path.stem}:{key}={b}"))
    return cases


@pytest.mark.parametrize(("loader", "path", "key", "bad"), _wrong_type_cases())
def test_every_key_is_type_checked(loader, path, key, bad):
    e = _raises(loader, path, [f"{key}={bad}"])
    assert e.key == key, e
    assert e.file == str(path)


def test_int_accepted_for_float_and_yaml12_floats(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("mass: 1\nforce_bound: 2\nlaw: {alpha: 1}\nperiod_us: 2.5e2\n")
    c = load_controller_config(p)
    assert type(c.mass) is float and type(c.law.alpha) is float
    assert c.period_s == 2.5e-4
    p.write_text("mass: 1\nforce_bound: 2\nperturbation: {friction: {stiffness: 1e4}}\n")
    assert load_plant_config(p).perturbations[0].stiffness == 1e4


def test_yaml11_off_and_true_enum_aliases():
    c = load_controller_config(CONTROLLER_YAML, ["realtime.gc=off"])
    assert c.realtime.gc == "off"
    p = load_plant_config(PLANT_YAML, ["encoder.velocity=true"])
    assert p.encoder.velocity == "true"


def test_single_cpu_int_accepted():
    c = load_controller_config(CONTROLLER_YAML, ["realtime.cpus=1"])
    assert c.realtime.cpus == (1,)


# --------------------------------------------------------------------------------------------
# Dataclasses: frozen, hashable, self-validating, round trip through to_dict
# --------------------------------------------------------------------------------------------
def test_frozen_and_hashable():
    c = load_controller_config(CONTROLLER_YAML, ["bus.options.fd=false"])
    p = load_plant_config(PLANT_YAML)
    s = load_scenario("binary")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.mass = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.law = None  # type: ignore[attr-defined]
    assert len({c, p, s, hash(c.bus.options)}) == 4
    assert {c: 1}[load_controller_config(CONTROLLER_YAML, ["bus.options.fd=false"])] == 1
    with pytest.raises(TypeError):
        c.bus.options["fd"] = True  # type: ignore[index]


def test_source_does_not_affect_equality(tmp_path):
    copy = tmp_path / "controller.yaml"
    copy.write_text(CONTROLLER_YAML.read_text())
    a, b = load_controller_config(CONTROLLER_YAML), load_controller_config(copy)
    assert a.source != b.source
    assert a == b and hash(a) == hash(b)


def test_direct_construction_is_validated():
    e = _raises(LawConfig, alpha=0.0)
    assert e.key == "alpha" and e.file is None and str(e).startswith("<config>: alpha:")
    law = LawConfig()
    e = _raises(dataclasses.replace, law, alpha=-1.0)
    assert e.key == "alpha"
    e = _raises(dataclasses.replace, ControllerConfig(), node_id=64)
    assert e.key == "node_id"
    e = _raises(PlantConfig, perturbations=(FrictionConfig(), HarmonicConfig(amplitude=0.6)))
    assert e.key == "perturbations"
    e = _raises(PlantConfig, perturbations=(FrictionConfig(), FrictionConfig(coulomb=0.1)))
    assert "one term of each kind" in e.message
    e = _raises(ControllerConfig, law={"alpha": 0.6})
    assert e.key == "law"
    assert PlantConfig(perturbations=[ConstantConfig(0.1), FrictionConfig()]).perturbations == (
        FrictionConfig(), ConstantConfig(0.1))  # canonical order, tuple
    assert RealtimeConfig(cpus=[2, 3]).cpus == (2, 3)


def test_scenario_direct_construction_is_validated():
    e = _raises(Scenario, name="x", plant=PlantConfig(node_id=1))
    assert e.key == "plant.axis.node_id"
    e = _raises(Scenario, name="x", controller=ControllerConfig(force_bound=0.5),
                plant=PlantConfig(perturbations=(FrictionConfig(),)))
    assert e.key == "plant.perturbation"
    ok = Scenario(name="x", controller=ControllerConfig(force_bound=0.5),
                  plant=PlantConfig(perturbations=(FrictionConfig(),),
                                    allow_unbounded_perturbation=True))
    assert ok.plant.perturbation_bound == 0.5


def test_numpy_scalars_become_plain_numbers():
    np = pytest.importorskip("numpy")
    law = LawConfig(alpha=np.float64(0.3), p=np.int64(7), q=np.int64(5))
    assert type(law.alpha) is float and type(law.p) is int


@pytest.mark.parametrize("make", [
    lambda: load_controller_config(CONTROLLER_YAML, ["limits.position_min=-2",
                                                     "bus.options.fd=false", "realtime.cpus=[1]"]),
    lambda: load_plant_config(PLANT_YAML, ["perturbation.binary={seed: 3, amplitude: 0.2}", "period_us=250",
                                           "encoder.counts_per_unit=1000"]),
    *[(lambda n=n: load_scenario(n)) for n in REFERENCE_SCENARIOS],
])
def test_to_dict_round_trips(make):
    cfg = make()
    d = to_dict(cfg)
    assert "source" not in json.dumps(d)
    json.dumps(d)  # plain data for trace metadata
    if isinstance(cfg, ControllerConfig):
        back = controller_config_from_dict(json.loads(json.dumps(d)))
    elif isinstance(cfg, PlantConfig):
        back = plant_config_from_dict(json.loads(json.dumps(d)))
    else:
        back = scenario_from_dict(json.loads(json.dumps(d)))
    assert back == cfg


def test_to_dict_layout():
    d = to_dict(load_scenario("friction"))
    assert d["controller"]["period_us"] == 1000 and d["controller"]["axis"] == {"node_id": 0}
    assert d["plant"]["perturbation"] == {"friction": {"model": "dahl", "coulomb": 0.5,
                                                       "stiffness": 1e4}}
    assert to_dict(LawConfig()) == {"kind": "otsm", "alpha": 0.6, "beta": 1.0, "p": 5, "q": 3}
    with pytest.raises(TypeError):
        to_dict({"a": 1})


def test_pickle_round_trip():
    s = load_scenario("binary")
    assert pickle.loads(pickle.dumps(s)) == s
    e = ConfigError("f.yaml", "law.alpha", "must be > 0", line=3)
    e2 = pickle.loads(pickle.dumps(e))
    assert (e2.file, e2.key, e2.message, e2.line, str(e2)) == (
        "f.yaml", "law.alpha", "must be > 0", 3, "f.yaml: law.alpha: must be > 0")


def test_frozendict():
    fd = FrozenDict({"a": [1, {"b": 2}]})
    assert fd["a"] == (1, FrozenDict({"b": 2}))
    assert fd == {"a": (1, {"b": 2})} and hash(fd) == hash(FrozenDict({"a": [1, {"b": 2}]}))


def test_dict_errors_use_prefix():
    e = _raises(controller_config_from_dict, {"law": {"alpha": 0}}, "s.yaml", "controller")
    assert e.key == "controller.law.alpha" and e.file == "s.yaml"
    e = _raises(plant_config_from_dict, {"axis": {"node_id": 99}}, None, "plant")
    assert e.key == "plant.axis.node_id" and e.file is None


# --------------------------------------------------------------------------------------------
# LimitsConfig.violation: the one limits check (config set point, controller at run time)
# --------------------------------------------------------------------------------------------
LIMITS = LimitsConfig(position_min=-2.0, position_max=1.0, velocity_max=4.0)


@pytest.mark.parametrize(("position", "velocity"), [
    (0.0, 0.0), (-2.0, 4.0), (1.0, -4.0), (0.5, 3.99),  # the bounds themselves are inside
])
def test_limits_violation_none_inside(position, velocity):
    assert LIMITS.violation(position, velocity) is None


@pytest.mark.parametrize(("position", "velocity", "message"), [
    (1.2, 0.0, "position 1.2 above limits.position_max 1"),
    (-3.0, 0.0, "position -3 below limits.position_min -2"),
    (0.0, 5.0, "|velocity| 5 above limits.velocity_max 4"),
    (0.0, -5.0, "|velocity| 5 above limits.velocity_max 4"),
    (-3.0, 5.0, "position -3 below limits.position_min -2"),  # position is reported first
])
def test_limits_violation_names_value_and_limit(position, velocity, message):
    assert LIMITS.violation(position, velocity) == message


def test_limits_violation_nan_violates_nothing_of_its_own():
    nan = math.nan
    assert LIMITS.violation(nan, 0.0) is None
    assert LIMITS.violation(0.0, nan) is None
    assert LIMITS.violation(nan, nan) is None
    assert LIMITS.violation(nan, 5.0) == "|velocity| 5 above limits.velocity_max 4"
    assert LIMITS.violation(1.2, nan) == "position 1.2 above limits.position_max 1"


def test_limits_violation_unset_limits_never_trip():
    assert LimitsConfig().violation(1e9, -1e9) is None
    assert LimitsConfig(position_max=1.0).violation(-1e9, 1e9) is None
    assert LimitsConfig(velocity_max=1.0).violation(1e9, 0.5) is None


@pytest.mark.parametrize(("limits", "setpoint", "key", "message"), [
    ({"position_min": -1.0}, {"position": -1.5}, "setpoint.position",
     "set point position -1.5 below limits.position_min -1"),
    ({"position_max": 1.0}, {"position": 2.0}, "setpoint.position",
     "set point position 2 above limits.position_max 1"),
    ({"velocity_max": 0.5}, {"velocity": -0.75}, "setpoint.velocity",
     "set point |velocity| 0.75 above limits.velocity_max 0.5"),
    ({"position_max": 1.0, "velocity_max": 0.5}, {"position": 0.0, "velocity": 1.0},
     "setpoint.velocity", "set point |velocity| 1 above limits.velocity_max 0.5"),
])
def test_setpoint_outside_limits_is_a_config_error(limits, setpoint, key, message):
    e = _raises(controller_config_from_dict, {"limits": limits, "setpoint": setpoint}, "c.yaml")
    assert (e.file, e.key, e.message) == ("c.yaml", key, message)
    e = _raises(ControllerConfig, limits=LimitsConfig(**limits),
                setpoint=cfgmod.SetpointConfig(**setpoint))
    assert (e.key, e.message) == (key, message)


# --------------------------------------------------------------------------------------------
# The package: one source per constant, one-way imports between its modules
# --------------------------------------------------------------------------------------------
def test_choices_and_ranges_have_one_definition():
    """A choice list or range is defined where its meaning lives; config and the emulator reuse it."""
    from otsm_rt import codec, laws, rt
    from plant_emulator import encoder

    assert cfgmod.LAW_KINDS is laws.LAW_KINDS
    assert cfgmod.GC_MODES is rt.GC_MODES
    assert encoder.VELOCITY_SOURCES is cfgmod.VELOCITY_SOURCES
    assert PlantConfig(node_id=codec.NODE_MAX).node_id == codec.NODE_MAX
    e = _raises(ControllerConfig, node_id=codec.NODE_MAX + 1)
    assert e.key == "node_id" and f"0..{codec.NODE_MAX}" in e.message
    assert cfgmod.FaultConfig().flood_id == codec.ID_MASK
    assert _raises(cfgmod.FaultConfig, flood_id=codec.ID_MASK + 1).key == "flood_id"


def test_controller_and_plant_default_to_the_same_reference_axis():
    c, p = ControllerConfig(), PlantConfig()
    assert (c.mass, c.force_bound, c.period_s) == (p.mass, p.force_bound, p.period_s) == (
        cfgmod.REFERENCE_MASS, cfgmod.REFERENCE_FORCE_BOUND, cfgmod.DEFAULT_PERIOD_S)


def test_every_exported_name_resolves_on_the_package():
    assert [name for name in cfgmod.__all__ if not hasattr(cfgmod, name)] == []
    assert len(set(cfgmod.__all__)) == len(cfgmod.__all__)


CONFIG_FLOORS = {"fields": 0, "common": 1, "controller": 2, "plant": 2, "scenario": 3, "loader": 4}


def test_config_modules_import_one_way():
    """fields <- common <- controller / plant <- scenario <- loader; nothing from above otsm_rt."""
    pkg = Path(cfgmod.__file__).parent
    assert {p.stem for p in pkg.glob("*.py")} == set(CONFIG_FLOORS) | {"__init__"}
    for name, floor in CONFIG_FLOORS.items():
        tree = ast.parse((pkg / f"{name}.py").read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                assert CONFIG_FLOORS[node.module] < floor, f"{name} imports .{node.module}"
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                assert node.module.split(".")[0] not in ("plant_emulator", "otsm_tools"), name
                assert not node.module.startswith("otsm_rt.config"), name


def test_cpu_dma_latency_us_defaults_to_0_takes_null_and_rejects_a_negative():
    c = load_controller_config(CONTROLLER_YAML)
    p = load_plant_config(PLANT_YAML)
    assert c.realtime.cpu_dma_latency_us == 0 and p.realtime.cpu_dma_latency_us == 0
    c = load_controller_config(CONTROLLER_YAML, ["realtime.cpu_dma_latency_us=null"])
    assert c.realtime.cpu_dma_latency_us is None
    with pytest.raises(ConfigError, match="realtime.cpu_dma_latency_us"):
        load_controller_config(CONTROLLER_YAML, ["realtime.cpu_dma_latency_us=-1"])

"""``otsm-tune``: the plant identified from simulated runs, the recommendations checked in
``otsm-sim``, and the CLI end to end on a recorded MCAP.

The estimator only sees what a real axis records (encoder position/velocity, commanded force);
the simulator's xi (and, in the trace, the EmulatorDebug channel) is used here to check it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.sim_trace import write_sim_trace

from otsm_rt import codec
from otsm_rt.config import list_scenarios, load_controller_config, load_scenario, to_dict
from otsm_tools.sim import cli as sim_cli
from otsm_tools.sim.engine import simulate
from otsm_tools.trace.plot import load_run
from otsm_tools.tune import cli as tune_cli
from otsm_tools.tune.identify import (
    MIN_SPEED_FRACTION,
    IdentificationError,
    applied_force,
    identify,
)
from otsm_tools.tune.recommend import config_mass, recommend

REPO = Path(__file__).resolve().parent.parent
TRACES = REPO / "tests" / "files" / "traces"
SCENARIOS = list_scenarios()  # every shipped perturbation (none, friction, harmonic, binary...)
MASSES = (0.05, 0.1, 0.2)
DETERMINISTIC = ("none", "friction", "harmonic", "twisting_alpha03")


def wire(a: np.ndarray, scale: float) -> np.ndarray:
    """What the Encoder frame carries: the codec's fixed-point step."""
    return np.round(a / scale) * scale


def run_of(name: str, mass: float, *overrides: str):
    sc = load_scenario(name, [f"plant.mass={mass}", *overrides])
    return sc, simulate(sc)


def identify_run(r, **kw):
    x = wire(r.x1_meas + (r.x - r.x1), codec.POSITION_SCALE)
    v = wire(r.x2_meas + (r.v - r.x2), codec.VELOCITY_SCALE)
    return identify(r.t, x, v, r.u[:-1], force_bound=r.force_bound, period_s=r.dt, **kw)


def moving(r) -> np.ndarray:
    return np.abs(r.v) >= MIN_SPEED_FRACTION * np.max(np.abs(r.v))


_CACHE: dict = {}


def identified(name: str, mass: float):
    key = (name, mass)
    if key not in _CACHE:
        sc, r = run_of(name, mass)
        _CACHE[key] = (sc, r, identify_run(r))
    return _CACHE[key]


# ------------------------------------------------------------------------------- the mass


@pytest.mark.parametrize("mass", MASSES)
@pytest.mark.parametrize("name", SCENARIOS)
def test_mass_within_5_percent_and_the_perturbation_seen(name, mass):
    sc, r, ident = identified(name, mass)
    assert abs(ident.mass / mass - 1.0) < 0.05, ident.to_dict()
    lo, hi = ident.mass_ci95
    assert lo <= ident.mass <= hi
    p = ident.perturbation
    mv = moving(r)
    xi = r.xi[mv]
    # the push along x2 and the bound, against the simulator's own xi while moving
    assert abs(p.push - float(np.max(xi * np.sign(r.x2[mv])))) < 0.05
    assert abs(p.bound - float(np.max(np.abs(xi)))) < 0.05
    terms = {t.term for t in sc.plant.perturbations}
    if terms == {"friction"}:
        assert p.dissipative and "friction" in p.model
        assert p.model["friction"]["coulomb"] == pytest.approx(0.5, abs=0.02)
    elif terms == {"harmonic"}:
        assert p.character == "harmonic" and not p.dissipative
        assert p.model["harmonic"]["omega"] == pytest.approx(20.0, rel=0.02)
        assert p.model["harmonic"]["amplitude"] == pytest.approx(0.5, abs=0.02)
    elif not terms:
        assert p.character == "none" and p.model == {}
    else:
        assert not p.dissipative and p.bound == pytest.approx(0.5, abs=0.02)


@pytest.mark.parametrize("mass", MASSES)
@pytest.mark.parametrize("name", ["none", "friction", "harmonic", "binary"])
def test_mass_from_a_difference_velocity(name, mass):
    _, r = run_of(name, mass, "plant.encoder.velocity=difference")
    ident = identify_run(r)
    assert ident.source == "velocity" and ident.velocity_model.name in ("delay", "average")
    assert abs(ident.mass / mass - 1.0) < 0.05


@pytest.mark.parametrize("mass", (0.05, 0.1))
@pytest.mark.parametrize("name", ["none", "friction", "binary"])
def test_mass_from_a_filtered_velocity_comes_from_the_position(name, mass):
    _, r = run_of(name, mass, "plant.encoder.velocity=filtered")
    ident = identify_run(r)
    assert ident.source == "position"
    assert abs(ident.mass / mass - 1.0) < 0.05


def test_a_run_that_never_switches_is_refused():
    _, r = run_of("friction", 0.1, "duration_s=0.25")  # full force, before the switch
    with pytest.raises(IdentificationError, match="switch"):
        identify_run(r)


def test_a_perturbation_resting_on_a_few_stretches_is_refused_with_the_count():
    """A loaded UML guest broke the grid so that 2-3 stretches of 20 ms were left, which read as
    "no perturbation" on a friction axis. A sample lost every 15 periods leaves no 20 ms stretch
    but one clean 100 ms window (5 stretches): the mass is still read, the perturbation is not
    guessed from 5."""
    _, r = run_of("friction", 0.1)
    x = wire(r.x1_meas + (r.x - r.x1), codec.POSITION_SCALE)
    v = wire(r.x2_meas + (r.v - r.x2), codec.VELOCITY_SCALE)
    clean = v[50:151].copy()
    v[::15] = np.nan
    v[50:151] = clean
    with pytest.raises(IdentificationError, match=r"only 5 stretches of 20 ms .*at least 10"):
        identify(r.t, x, v, r.u[:-1], force_bound=r.force_bound, period_s=r.dt)


def test_friction_is_told_from_two_braking_blocks_not_read_as_a_random_load():
    """The flaky guest run: a move from rest overshoots briefly, so only 2 of ~54 blocks move
    backwards. xi = -Fc*sign(v) on all of them is Coulomb friction, not a random binary load."""
    from otsm_tools.tune.identify import _characterise

    v = np.r_[np.full(50, 0.5), np.full(2, -0.05)]
    xi = -0.5 * np.sign(v)
    t = np.arange(v.size) * 0.02
    est = _characterise(t, xi, v, v, 1e-6, 1.0)
    assert est.model == {"friction": {"coulomb": pytest.approx(0.5)}}
    assert est.directions == 2 and est.dissipative
    one_way = _characterise(t[:50], xi[:50], v[:50], v[:50], 1e-6, 1.0)
    assert one_way.directions == 1 and "one way" in one_way.character


def test_applied_force_is_the_last_command_before_the_next_sample():
    enc = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 8.0]) * 1e-3
    cmd = np.array([0.3, 1.2, 1.9, 2.5]) * 1e-3  # two for interval 1, none for interval 3
    force = np.array([1.0, -1.0, 1.0, -1.0])
    u, known = applied_force(enc, cmd, force, 1e-3)
    assert u.tolist() == [1.0, 1.0, -1.0, -1.0, -1.0]
    assert known.tolist() == [True, True, True, True, False]  # 5.5 ms old at 8 ms: unknown
    u, known = applied_force(enc, np.zeros(0), np.zeros(0), 1e-3)
    assert not known.any()


# ------------------------------------------------------------------------------- alpha


def sim_json(name: str, *sets: str) -> dict:
    args = ["--scenario", name, "--json"]
    for s in sets:
        args += ["--set", s]
    out = __import__("io").StringIO()
    import contextlib

    with contextlib.redirect_stdout(out):
        assert sim_cli.main(args) == 0
    return json.loads(out.getvalue())


@pytest.mark.parametrize("mass", MASSES)
@pytest.mark.parametrize("name", SCENARIOS)
def test_recommended_alpha_yields_the_predicted_regime_in_otsm_sim(name, mass):
    sc, r, ident = identified(name, mass)
    rec = recommend(ident, sc.controller, sc.plant)
    assert rec.sliding is not None and rec.sliding.regime == "sliding"
    model = f"controller.mass={config_mass(ident.mass)}"
    got = sim_json(name, f"plant.mass={mass}", model,
                   f"controller.law.alpha={rec.sliding.alpha}")
    assert got["regime"] == rec.sliding.regime
    # the condition the recommendation promises holds on the true plant, up to the push
    # estimate (<= 0.01 U here)
    assert got["sliding_condition"]["margin"] >= rec.margin - 0.01
    if name in DETERMINISTIC:
        assert got["settling_time_s"] == pytest.approx(rec.sliding.settling_time_s, rel=0.05)
        fast = sim_json(name, f"plant.mass={mass}", model,
                        f"controller.law.alpha={rec.fastest.alpha}")
        assert fast["regime"] == rec.fastest.regime
        assert rec.fastest.settling_time_s <= rec.sliding.settling_time_s


def test_no_alpha_keeps_sliding_against_a_push_near_u():
    sc, r, ident = identified("none", 0.1)
    from dataclasses import replace

    heavy = replace(ident, perturbation=replace(ident.perturbation, push=0.95))
    rec = recommend(heavy, sc.controller, sc.plant, alphas=(0.5, 1.0))
    assert rec.sliding is None and "no alpha keeps sliding" in rec.sliding_note
    assert rec.chosen is rec.fastest


# ------------------------------------------------------------------------------- the CLI


@pytest.fixture(scope="module")
def friction_trace(tmp_path_factory) -> tuple[Path, object, object]:
    """A recorded run: the friction scenario on a plant twice the controller's mass."""
    path = tmp_path_factory.mktemp("tune") / "run.mcap"
    sc = load_scenario("friction", ["plant.mass=0.2"])
    return path, sc, write_sim_trace(path, sc)


def test_cli_json_on_a_recorded_mcap_and_the_written_config(friction_trace, tmp_path,
                                                             capsys):
    path, sc, r = friction_trace
    out_cfg = tmp_path / "tuned" / "axis0.yaml"
    assert tune_cli.main([str(path), "--json", "--write-config", str(out_cfg)]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("mass", "perturbation_bound", "alpha", "predicted_settling_time_s", "regime"):
        assert res[key] is not None, key
    assert abs(res["mass"] / 0.2 - 1.0) < 0.05
    assert res["recorded"]["mass"] == 0.1 and not res["recorded"]["sliding_condition"]["holds"]
    # checked against the trace's EmulatorDebug channel (not used by the estimator)
    run = load_run(path)
    mv = np.abs(run["velocity"]) >= MIN_SPEED_FRACTION * np.max(np.abs(run["velocity"]))
    xi = run["xi"][: mv.size][mv]
    push = float(np.max(xi * np.sign(run["velocity"][mv])))
    assert abs(res["perturbation"]["push"] - push) < 0.05
    assert abs(res["perturbation_bound"] - float(np.max(np.abs(xi)))) < 0.05
    assert res["perturbation"]["dissipative"]
    # the config: the recorded one with the identified mass and the picked alpha
    cfg = load_controller_config(out_cfg)
    assert cfg.mass == config_mass(res["mass"]) and cfg.law.kind == "otsm"
    assert cfg.law.alpha == res["alpha"] and res["pick"] == "sliding"
    want = to_dict(sc.controller)
    got = to_dict(cfg)
    for k in ("axis", "force_bound", "setpoint", "limits", "period_us", "watchdog"):
        assert got[k] == want[k], k
    text = out_cfg.read_text()
    assert text.startswith("# otsm-controller configuration written by otsm-tune")
    assert str(path) in text and f"{res['alpha']:g}" in text
    # the written config on the true plant: the regime and settling time otsm-tune predicted
    body = yaml.safe_load(text)
    truth = sim_json("friction", "plant.mass=0.2", f"controller.mass={body['mass']}",
                     f"controller.law.alpha={body['law']['alpha']}")
    assert truth["regime"] == res["regime"]
    assert truth["settling_time_s"] == pytest.approx(res["predicted_settling_time_s"],
                                                     rel=0.05)


def test_cli_table(friction_trace, capsys):
    path, _, _ = friction_trace
    assert tune_cli.main([str(path), "--pick", "fastest"]) == 0
    out = capsys.readouterr().out
    for needle in ("mass", "perturbation", "coulomb friction", "alpha (sliding)",
                   "alpha (fastest)", "<- picked", "U(1 - 1/(2 alpha_eff))", "violated"):
        assert needle in out, needle
    assert out.index("<- picked") > out.index("alpha (fastest)")


def test_cli_refusals(tmp_path, capsys):
    assert tune_cli.main([str(TRACES / "reference_run.mcap")]) == tune_cli.EXIT_NOT_IDENTIFIED
    assert "cannot identify the plant" in capsys.readouterr().err
    assert tune_cli.main([str(TRACES / "not_mcap.mcap")]) == tune_cli.EXIT_USAGE
    assert "not_mcap.mcap" in capsys.readouterr().err
    assert tune_cli.main([str(tmp_path / "missing.mcap")]) == tune_cli.EXIT_USAGE
    assert tune_cli.main([str(TRACES / "not_mcap.mcap"), "--margin", "1.5"]) == \
        tune_cli.EXIT_USAGE
    assert "--margin" in capsys.readouterr().err
    assert tune_cli.main(["--no-such-option"]) == tune_cli.EXIT_USAGE

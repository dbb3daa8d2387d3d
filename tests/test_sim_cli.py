"""`otsm-sim` end to end with the shipped config/scenarios/*.yaml."""

from __future__ import annotations

import json
import math

import pytest

from otsm_rt.config import list_scenarios
from otsm_tools.sim.cli import main
from otsm_tools.sim.engine import METRIC_KEYS

T_OPT = 2 * math.sqrt(0.1 * 1.0 / 1.0)


def run_cli(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def json_lines(text):
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_json_keys_and_values_are_sane(capsys):
    rc, out, err = run_cli(capsys, "--scenario", "none", "--json")
    assert rc == 0, err
    (row,) = json_lines(out)
    assert set(METRIC_KEYS) <= set(row)
    assert row["scenario"] == "none" and row["law"] == "otsm" and row["alpha"] == 0.6
    assert row["time_optimal_s"] == pytest.approx(T_OPT)
    assert 0.5 * T_OPT < row["settling_time_s"] < 1.1 * T_OPT
    assert row["switches"] > 0 and row["max_abs_u"] == 1.0
    assert 0.0 <= row["final_abs_x1"] < 1e-3
    assert row["regime"] == "sliding"


def test_all_scenarios_one_line_each(capsys):
    rc, out, err = run_cli(capsys, "--json")  # default: all
    assert rc == 0, err
    rows = json_lines(out)
    assert [r["scenario"] for r in rows] == list_scenarios()
    assert {"none", "friction", "harmonic", "binary"} <= {r["scenario"] for r in rows}
    for r in rows:
        assert r["settling_time_s"] is not None, r
        assert r["max_abs_u"] <= 1.0
        assert r["regime"] in ("reaching", "sliding", "twisting", "unknown")


def test_human_table(capsys):
    rc, out, _ = run_cli(capsys, "--scenario", "friction", "--scenario", "harmonic")
    assert rc == 0
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["scenario", "law", "alpha"]
    assert lines[2].startswith("friction") and lines[3].startswith("harmonic")


def test_alpha_and_duration_and_tol_options(capsys):
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--alpha", "0.3", "--json")
    assert rc == 0
    (row,) = json_lines(out)
    assert row["alpha"] == 0.3 and row["regime"] == "twisting"
    assert row["settling_time_s"] > 1.5 * T_OPT
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--duration", "0.2", "--json")
    (row,) = json_lines(out)
    assert row["settling_time_s"] is None and row["settling_ratio"] is None
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--tol", "1e-4", "--json")
    (tight,) = json_lines(out)
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--tol", "1e-1", "--json")
    (loose,) = json_lines(out)
    assert loose["settling_time_s"] < tight["settling_time_s"]


def test_set_override_reaches_the_plant(capsys):
    rc, out, _ = run_cli(capsys, "--scenario", "harmonic", "--json",
                         "--set", "plant.perturbation.harmonic.amplitude=0.0")
    (quiet,) = json_lines(out)
    rc, out, _ = run_cli(capsys, "--scenario", "harmonic", "--json")
    (loud,) = json_lines(out)
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--json")
    (none,) = json_lines(out)
    assert quiet["settling_time_s"] == none["settling_time_s"]
    assert loud["settling_time_s"] != none["settling_time_s"]


@pytest.mark.parametrize(
    "argv, key",
    [
        (["--set", "controller.law.alpah=0.3"], "controller.law.alpah"),
        (["--set", "controller.law.alpha=-1"], "controller.law.alpha"),
        (["--set", "plant.perturbation.harmonic.amplitude=2.0"], "plant.perturbation"),
        (["--set", "controller.law.alpha"], "controller.law.alpha"),
        (["--duration", "-1"], "duration_s"),
    ],
)
def test_bad_set_exits_2_naming_the_key(capsys, argv, key):
    rc, out, err = run_cli(capsys, "--scenario", "harmonic", *argv)
    assert rc == 2
    assert key in err
    assert "harmonic.yaml" in err
    assert out == ""


def test_unknown_scenario_and_bad_file(capsys, tmp_path):
    rc, _, err = run_cli(capsys, "--scenario", "frictoin")
    assert rc == 2 and "frictoin" in err and "friction" in err  # did you mean
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ncontroller: {law: {kind: pid}}\n")
    rc, _, err = run_cli(capsys, "--scenario", str(bad))
    assert rc == 2 and "controller.law.kind" in err and str(bad) in err


def test_scenario_from_a_path(capsys, tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("name: mine\nduration_s: 1.5\ncontroller: {law: {kind: otsm, alpha: 1.0}}\n"
                 "plant: {integrator: euler}\n")
    rc, out, err = run_cli(capsys, "--scenario", str(p), "--json")
    assert rc == 0, err
    (row,) = json_lines(out)
    assert row["scenario"] == "mine" and row["alpha"] == 1.0 and row["regime"] == "sliding"


def test_bad_tol_is_a_usage_error(capsys):
    rc, _, err = run_cli(capsys, "--scenario", "none", "--tol", "0")
    assert rc == 2 and "--tol" in err
    rc, _, err = run_cli(capsys, "--no-such-option")
    assert rc == 2


def test_sweep_alpha_json(capsys):
    rc, out, err = run_cli(capsys, "sweep", "--alpha", "0.3,0.5,0.6,1.0", "--json")
    assert rc == 0, err
    rows = json_lines(out)
    assert [r["alpha"] for r in rows] == [0.3, 0.5, 0.6, 1.0]
    assert rows[0]["regime"] == "twisting"
    assert rows[2]["regime"] == rows[3]["regime"] == "sliding"
    assert rows[2]["settling_time_s"] < 1.1 * T_OPT < rows[0]["settling_time_s"]
    # the same figures as single runs
    rc, out, _ = run_cli(capsys, "--scenario", "none", "--alpha", "0.3", "--json")
    (single,) = json_lines(out)
    keys = (*METRIC_KEYS, "sliding_condition")
    assert set(single) == set(keys)
    assert {k: rows[0][k] for k in keys} == single


def test_sweep_without_regime(capsys):
    rc, out, err = run_cli(capsys, "sweep", "--alpha", "0.3,0.6", "--json", "--no-regime")
    assert rc == 0, err
    rows = json_lines(out)
    assert [r["regime"] for r in rows] == [None, None]
    assert rows[1]["settling_time_s"] < 1.1 * T_OPT


def test_sweep_x0_table_and_range_syntax(capsys):
    rc, out, err = run_cli(capsys, "sweep", "--x0", "-1:1:5")
    assert rc == 0, err
    lines = out.splitlines()
    assert "x0" in lines[0].split()
    assert len(lines) == 2 + 5
    rc, _, err = run_cli(capsys, "sweep", "--x0", "1:2")
    assert rc == 2 and "--x0" in err
    rc, _, err = run_cli(capsys, "sweep", "--alpha", "0.3,0.6", "--x0", "-1:1:3")
    assert rc == 2 and "count" in err
    rc, _, err = run_cli(capsys, "sweep")
    assert rc == 2
    rc, _, err = run_cli(capsys, "sweep", "--alpha", "0.5", "--set", "controller.law.kind=tsm")
    assert rc == 2 and "controller.law.kind" in err


def test_plot_writes_pngs(capsys, tmp_path):
    rc, out, err = run_cli(capsys, "--scenario", "friction", "--plot", str(tmp_path / "fig"))
    assert rc == 0, err
    for name in ("phase_alpha.png", "friction.png"):
        p = tmp_path / "fig" / name
        assert p.is_file() and p.stat().st_size > 10_000
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert str(p) in out
    rc, out, err = run_cli(capsys, "sweep", "--alpha", "0.3,0.6", "--json",
                           "--plot", str(tmp_path / "sw"))
    assert rc == 0, err
    assert (tmp_path / "sw" / "sweep_alpha.png").is_file()
    assert len(json_lines(out)) == 2  # the "wrote" line went to stderr
    assert "sweep_alpha.png" in err

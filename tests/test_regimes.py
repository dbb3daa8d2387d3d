"""Regime labels of the paper's cases, offline (``otsm-sim``) and live (the daemon's tracker).

alpha = 0.3 twists, 0.5 and the bang-bang law ride the time-optimal curve, 0.6 and 1.0 slide
(unperturbed, m = 0.1, U = 1, 1 kHz from (-1, 0)).  Offline is the label ``otsm-sim`` reports
(the convergence phase); live is what ``ControllerStatus.Regime`` would carry: the majority of
a :class:`RegimeTracker` with the controller's window, fed the same (s, u) the daemon computes.
The steady state is a limit cycle at the sampling limit; alpha = 0.3's is a twisting one and
must not read SLIDING, alpha = 0.6's is a quasi-sliding chatter.  Plus the perturbed sliding
condition as ``otsm-sim --json`` reports it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from otsm_rt.config import list_scenarios, load_scenario
from otsm_rt.controller import REGIME_WINDOW_S
from otsm_rt.regime import Regime, RegimeTracker, RegimeTrackerBatch, regime_series
from otsm_tools.sim import cli as sim_cli
from otsm_tools.sim.condition import alpha_for, condition, scenario_condition, threshold
from otsm_tools.sim.engine import metrics, simulate, simulate_batch

CASES = {  # law overrides -> (offline label, live label while converging, live steady state)
    "0.3": (("controller.law.alpha=0.3",), "twisting", Regime.TWISTING, Regime.TWISTING),
    "0.5": (("controller.law.alpha=0.5",), "time_optimal", Regime.TIME_OPTIMAL, None),
    "0.6": (("controller.law.alpha=0.6",), "sliding", Regime.SLIDING, Regime.SLIDING),
    "1.0": (("controller.law.alpha=1.0",), "sliding", Regime.SLIDING, Regime.SLIDING),
    "bang_bang": (("controller.law.kind=bang_bang",), "time_optimal", Regime.TIME_OPTIMAL,
                  None),
}


def live(r, window_s: float = REGIME_WINDOW_S) -> np.ndarray:
    """The status-frame regime after every sample, as the controller's tracker reports it."""
    tr = RegimeTracker(max(2, int(round(window_s / r.dt))))
    out = np.empty(r.t.size, dtype=np.int8)
    for k, (s, u) in enumerate(zip(r.s.tolist(), r.u.tolist(), strict=True)):
        tr.update(s, u)
        out[k] = tr.regime
    return out


@pytest.mark.parametrize("case", list(CASES))
def test_offline_label(case, capsys):
    overrides, offline, _, _ = CASES[case]
    args = ["--scenario", "none", "--json"]
    for o in overrides:
        args += ["--set", o]
    assert sim_cli.main(args) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["regime"] == offline


@pytest.mark.parametrize("case", list(CASES))
def test_live_label_while_converging_and_in_steady_state(case):
    overrides, offline, converging, steady = CASES[case]
    r = simulate(load_scenario("none", [*overrides, "duration_s=4"]))
    m = metrics(r)
    settle = int(round(m["settling_time_s"] / r.dt))
    reg = live(r)
    first = int(np.flatnonzero(r.regime >= Regime.SLIDING)[0])  # the first crossing of s
    window = int(round(REGIME_WINDOW_S / r.dt))
    phase = reg[min(first + window, settle - 1): settle]  # a full window after reaching
    assert phase.size > 0
    assert np.count_nonzero(phase == converging) > phase.size / 2, np.bincount(phase)
    tail = reg[3000:]  # after 3 s, well past settling: the limit cycle
    if steady is not None:
        assert np.all(tail == steady), np.bincount(tail)
    assert not np.any(tail[: settle] == Regime.UNKNOWN) or steady is None


@pytest.mark.parametrize("integrator", ["euler", "zoh"])
@pytest.mark.parametrize("name", ["none", "friction"])
def test_the_twisting_limit_cycle_is_not_sliding_live(name, integrator):
    """The issue's case: after 3 s at alpha = 0.3 the tracker read 100 % SLIDING."""
    for alpha, want in ((0.3, Regime.TWISTING), (0.6, Regime.SLIDING)):
        r = simulate(load_scenario(name, [f"controller.law.alpha={alpha}", "duration_s=4",
                                          f"plant.integrator={integrator}"]))
        tail = live(r)[3000:]
        assert np.all(tail == want), (alpha, np.bincount(tail, minlength=5))


@pytest.mark.parametrize("integrator", ["euler", "zoh"])
def test_time_optimal_tolerance_is_the_stated_one(integrator):
    """otsm_rt.regime states: from (-1, 0), alpha in [0.5, 0.52] rides the curve; 0.4975
    overshoots (twisting), 0.53 corrects often enough (sliding)."""
    from otsm_tools.sim.engine import batch_metrics

    sc = load_scenario("none", [f"plant.integrator={integrator}"])
    rows = batch_metrics(simulate_batch(sc, alphas=[0.4975, 0.5, 0.51, 0.52, 0.53],
                                        record=False))
    got = [r["regime"] for r in rows]
    assert got == ["twisting", "time_optimal", "time_optimal", "time_optimal", "sliding"]
    settle = [r["settling_time_s"] for r in rows]
    assert settle[3] <= 1.02 * settle[1]


def test_batch_tracker_matches_the_scalar_one_on_every_regime():
    """The batch tracker (otsm-sim sweep) and the scalar one (the daemon) agree sample for
    sample on the paper's cases, where all five regimes occur."""
    sc = load_scenario("none", ["duration_s=3"])
    alphas = [0.3, 0.5, 0.6, 1.0]
    b = simulate_batch(sc, alphas=alphas, record=True)
    seen = set()
    for i in range(len(alphas)):
        want = regime_series(b.arrays["s"][i], b.arrays["u"][i])
        np.testing.assert_array_equal(b.regime[:, i], want)
        seen |= set(want.tolist())
    bb = simulate(load_scenario("none", ["controller.law.kind=bang_bang", "duration_s=3"]))
    batch = RegimeTrackerBatch(1)
    got = np.array([batch.update(np.array([s]), np.array([u]))[0]
                    for s, u in zip(bb.s, bb.u, strict=True)])
    np.testing.assert_array_equal(got, regime_series(bb.s, bb.u))
    seen |= set(got.tolist())
    assert seen >= {Regime.REACHING, Regime.SLIDING, Regime.TWISTING, Regime.TIME_OPTIMAL}


def test_a_safe_command_on_the_curve_is_not_time_optimal():
    s = np.r_[np.linspace(-0.1, -1e-3, 50), np.full(300, 1e-4)]
    u = -np.sign(s)
    u[60:] = 0.0
    assert regime_series(s, u)[-1] == Regime.UNKNOWN
    batch = RegimeTrackerBatch(1)
    got = [batch.update(np.array([a]), np.array([b]))[0] for a, b in zip(s, u, strict=True)]
    assert got[-1] == Regime.UNKNOWN


# ------------------------------------------------------------------------------- condition


def test_the_perturbed_sliding_condition():
    # matched model: U(1 - 1/(2 alpha))
    assert threshold(0.6, model_mass=0.1, force_bound=1.0) == pytest.approx(1.0 / 6.0)
    assert threshold(0.5, model_mass=0.1, force_bound=1.0) == pytest.approx(0.0)
    # |xi| = U/2 in the worst case: alpha > 1; Coulomb friction Fc = U/2: alpha > 1/3
    assert condition(0.6, 0.5, model_mass=0.1, force_bound=1.0).alpha_min == pytest.approx(1.0)
    assert condition(0.6, -0.5, model_mass=0.1, force_bound=1.0).alpha_min == pytest.approx(
        1.0 / 3.0)
    # a plant twice as heavy halves alpha: bit for bit the matched run with alpha/2
    c = condition(0.6, -0.5, model_mass=0.1, plant_mass=0.2, force_bound=1.0)
    assert c.alpha_eff == pytest.approx(0.3) and not c.holds
    assert c.threshold == pytest.approx(threshold(0.3, model_mass=0.1, force_bound=1.0))
    # alpha_for inverts the threshold, margin and mass ratio included
    for push, margin, ratio in ((0.0, 0.1, 1.0), (0.5, 0.1, 1.2), (-0.5, 0.05, 2.0)):
        a = alpha_for(push, force_bound=1.0, margin=margin, mass_ratio=ratio)
        assert threshold(a, model_mass=1.0, plant_mass=ratio, force_bound=1.0) == \
            pytest.approx(push + margin)
    assert alpha_for(0.95, force_bound=1.0, margin=0.1) is None


@pytest.mark.parametrize("name", list_scenarios())
def test_sim_json_reports_the_margin_of_the_condition(name, capsys):
    assert sim_cli.main(["--scenario", name, "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    cond = row["sliding_condition"]
    sc = load_scenario(name)
    want = {"none": 1 / 6, "friction": 1 / 6 + 0.5, "harmonic": 1 / 6 - 0.5,
            "binary": 1 / 6 - 0.5, "twisting_alpha03": 1 - 1 / 0.6}.get(name)
    if want is not None:
        assert cond["margin"] == pytest.approx(want)
    assert cond == scenario_condition(sc).to_dict()
    assert cond["holds"] == (cond["margin"] > 0)
    # the offline label agrees with the condition where it is decisive
    if cond["margin"] > 0.1:
        assert row["regime"] == "sliding"
    if cond["margin"] < -0.5:
        assert row["regime"] == "twisting"


def test_the_bench_report_states_the_condition():
    from otsm_tools.bench import cli as bench_cli

    cond = bench_cli._sliding_condition(load_scenario("friction", ["plant.mass=0.2"]))
    assert cond["alpha_eff"] == pytest.approx(0.3) and cond["margin"] == pytest.approx(-1 / 6)
    (line,) = bench_cli._condition_line(cond)
    assert "U(1 - 1/(2 alpha_eff))" in line and "violated" in line and "-0.167" in line
    assert bench_cli._sliding_condition(load_scenario(
        "none", ["controller.law.kind=bang_bang"])) is None
    assert bench_cli._condition_line(None) == []

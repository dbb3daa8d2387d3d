"""One reference model for the axis error (otsm_rt.reference) and its rebuild from the wire
(otsm_tools.trace.reference): the controller, the recorder's derived channels, the trace
loader and the bench report must agree on x_ref(t) for a velocity set point (a ramp)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from support.traces import NS, T0_NS, controller_run, scenario_config, write_trace

from otsm_rt import codec
from otsm_rt.codec import ControlCmd, Target
from otsm_rt.config import LimitsConfig, load_scenario
from otsm_rt.reference import Reference
from otsm_tools.bench import report as bench_report
from otsm_tools.sim.engine import metrics, simulate
from otsm_tools.trace import plot as trace_plot
from otsm_tools.trace.mcap_io import TraceReader
from otsm_tools.trace.reference import ReferenceFollower

V = 0.1  # the velocity set point
TOL = 1e-2  # the bench's default settling band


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


# ------------------------------------------------------------------------------ follower
MS = 1_000_000


def test_follower_runs_from_the_first_active_answer_and_halts_on_any_safe_command() -> None:
    f = ReferenceFollower(0.0, V)
    f.encoder(0, T0_NS)
    assert f.command(0, True, T0_NS + 200_000) == T0_NS  # READY: safe, still held
    f.encoder(1, T0_NS + MS)
    assert f.at(T0_NS + MS) == 0.0
    assert f.command(1, False, T0_NS + MS + 200_000) == T0_NS + MS  # ACTIVE from this frame
    for k in range(2, 101):
        f.encoder(k % 16, T0_NS + k * MS)
        f.command(k % 16, False, T0_NS + k * MS + 200_000)
    assert f.at(T0_NS + 101 * MS) == pytest.approx(V * 0.1)
    # DISABLE: the controller's safe command at once, repeating the last answered counter
    assert f.command(100 % 16, True, T0_NS + 100 * MS + 500_000) is None  # pairs with nothing
    assert not f.reference.running
    assert f.at(T0_NS + 500 * MS) == pytest.approx(V * 0.099)  # halted at the last active frame


def test_pairing_is_first_answer_only_and_says_why_not() -> None:
    """The one pairing rule (recorder and report): each Encoder frame pairs with its first
    answer; a later one repeats, one before any such frame is unanswered, and a command the
    receive gate drops for its sequence pairs with nothing."""
    f = ReferenceFollower()
    assert f.pair(5, 1_000) == (None, "unanswered")
    f.encoder(5, 2_000)
    assert f.pair(5, 1_500) == (None, "unanswered")  # the frame came after the command
    assert f.pair(5, 3_000, accepted=False) == (None, "repeated")
    assert f.pair(5, 3_100) == (2_000, "paired")
    assert f.pair(5, 3_200) == (None, "repeated")
    f.encoder(5, 4_000)  # the counter comes round again: a new frame to answer
    assert f.command(5, False, 4_100) == 4_000


def test_follower_applies_the_controllers_limits_to_set_points() -> None:
    f = ReferenceFollower(0.0, 0.0, LimitsConfig(position_max=1.0))
    assert not f.setpoint(1.5, 0.0, T0_NS)
    assert f.refused == "position 1.5 above limits.position_max 1"
    assert f.reference.position == 0.0
    assert f.setpoint(0.5, V, T0_NS + MS) and f.refused is None
    assert not f.setpoint(0.5, V, T0_NS + 2 * MS)  # the same again


def test_follower_is_within_one_period_of_ramp_at_a_limit_fault() -> None:
    """The documented bound: a fault *at* an Encoder frame is known only from its answer, so
    that one frame is derived with the ramp still running -- |v| x one period off; the frames
    after are exact."""
    scn = load_scenario("none", ["controller.setpoint.velocity=0.1",
                                 "controller.limits.position_max=0.05"])
    frames, ctrl_ref = controller_run(scn, 1.0)
    follow = ReferenceFollower.from_config(scn.controller)
    derived, cmds = [], []
    for t_ns, msg in frames:
        fr = codec.decode(msg)
        if isinstance(fr, codec.Encoder):
            derived.append(follow.at(t_ns))
            follow.encoder(fr.counter, t_ns)
        elif isinstance(fr, codec.ForceCommand):
            follow.command(fr.answers, fr.safe, t_ns)
            cmds.append(fr)
    first_safe = next(i for i, c in enumerate(cmds) if c.safe and c.fault)
    diff = [abs(a - b) for a, b in zip(derived, ctrl_ref, strict=True)]
    assert 0.0 < diff[first_safe] <= V * scn.plant.period_s + 1e-12
    assert max(diff[:first_safe] + diff[first_safe + 1:]) < 1e-9


# ------------------------------------------------------------------------------ end to end
SCRIPT = (
    (0.9005, codec.Control(ControlCmd.DISABLE, Target.CONTROLLER)),  # halt mid-ramp
    (1.0005, codec.Setpoint(0.5, V)),                                 # while READY: held
    (1.2005, codec.Control(ControlCmd.ENABLE, Target.CONTROLLER)),   # resume from 0.5
    (1.6005, codec.Setpoint(0.2, -V)),                                # while ACTIVE: restart
)


def _ramp_scenario() -> object:
    return load_scenario("none", [f"controller.setpoint.velocity={V}"])


def _encoder_topic(path: Path, node: int) -> list[dict]:
    reader = TraceReader(path)
    return [d for topic, _t, d in reader.json_messages() if topic == f"/axis{node}/encoder"]


def test_recorder_plots_and_controller_agree_on_the_ramp_through_halt_and_resume(
        tmp_path: Path) -> None:
    scn = _ramp_scenario()
    frames, ctrl_ref = controller_run(scn, 2.0, SCRIPT)
    mcap = tmp_path / "run.mcap"
    write_trace(mcap, frames, configs=[scenario_config(scn)])
    node = scn.controller.node_id
    enc = _encoder_topic(mcap, node)
    assert len(enc) == len(ctrl_ref) == 2000
    # the recorder's derived x1 is the controller's error, frame by frame
    rec_ref = [d["position"] - d["x1"] for d in enc]
    assert max(abs(a - b) for a, b in zip(rec_ref, ctrl_ref, strict=True)) < 1e-9
    assert all(d["x2"] == pytest.approx(d["velocity"] - v)
               for d, v in zip(enc, [V] * 1601 + [-V] * 399, strict=True))
    # and a constant set point would not be: the reference really ramped, halted, resumed
    assert max(abs(r - 0.0) for r in ctrl_ref[:1000]) > 0.05
    t = [k * 1e-3 for k in range(2000)]
    assert ctrl_ref[900] == pytest.approx(V * 0.9)            # ramp from the first frame
    assert ctrl_ref[1100] == pytest.approx(0.5)               # READY: held at the new p
    assert ctrl_ref[1500] == pytest.approx(0.5 + V * (t[1500] - 1.201))  # resumed at 1.201
    assert ctrl_ref[1999] == pytest.approx(0.2 - V * (t[1999] - 1.6005))  # restarted
    # the plot loader rebuilds the same reference from the raw frames (recorded config)
    run = trace_plot.load_run(mcap)
    assert run["config"] is not None and run["config"].setpoint.velocity == V
    assert max(abs(a - b) for a, b in zip(run["x_ref"], ctrl_ref, strict=True)) < 1e-9
    x1, x2 = trace_plot.axis_errors(run)
    assert x1 == pytest.approx([d["x1"] for d in enc], abs=1e-12)
    assert x2 == pytest.approx([d["x2"] for d in enc], abs=1e-12)


def test_bench_report_of_a_ramp_trace_settles_as_the_simulator_does(tmp_path: Path) -> None:
    """The issue's case: v_ref = 0.1 from (-1, 0). The old report subtracted a constant set
    point and said 'not settled, final |x1| 0.30' for an axis tracking the ramp."""
    scn = _ramp_scenario()
    frames, _ = controller_run(scn, 3.0)
    mcap = tmp_path / "run.mcap"
    write_trace(mcap, frames, configs=[scenario_config(scn)])
    m = bench_report.trace_metrics(mcap, scn, tol=TOL, plot_dir=None)
    sim = metrics(simulate(scn, 3.0), tol=TOL)
    assert m["settling_time_s"] is not None and m["final_abs_x1"] < 1e-3
    assert m["settling_time_s"] == pytest.approx(sim["settling_time_s"], rel=0.05)
    # the axis itself moved on with the ramp: x = p + v t at the end, not the set point p
    run = trace_plot.load_run(mcap, progress=False)
    t_end = (run["enc_t"][-1] - run["enc_t"][0]) / NS
    assert run["position"][-1] == pytest.approx(V * t_end, abs=1e-3)
    assert run["position"][-1] > 0.25


def test_a_set_point_the_controller_refuses_moves_nothing_in_the_trace(tmp_path: Path) -> None:
    scn = load_scenario("none", [f"controller.setpoint.velocity={V}",
                                 "controller.limits.position_max=2"])
    frames, ctrl_ref = controller_run(scn, 1.0, [(0.5005, codec.Setpoint(3.0, 0.0))])
    mcap = tmp_path / "run.mcap"
    write_trace(mcap, frames, configs=[scenario_config(scn)])
    rec_ref = [d["position"] - d["x1"] for d in _encoder_topic(mcap, scn.controller.node_id)]
    assert max(abs(a - b) for a, b in zip(rec_ref, ctrl_ref, strict=True)) < 1e-9
    assert ctrl_ref[-1] == pytest.approx(V * 0.999)  # the ramp went on
    logs = [d["message"] for topic, _t, d in TraceReader(mcap).json_messages() if topic == "/log"]
    assert any("refused" in m and "above limits.position_max 2" in m for m in logs), logs

"""Integration tests on a real SocketCAN vcan0 (issue #7): controller and plant emulator as
separate processes exchanging frames over the kernel, the MCAP recorder as a third.

Runs natively on a machine with vcan0, else inside the user-mode-Linux guest
(``tools/uml_run.py -- .venv/bin/python -m pytest -m vcan tests/test_integration_vcan.py``).
Every assertion is an invariant, a count or a relation read from the recorded trace and the
processes' final stats lines -- never a wall-clock threshold (the guest's single CPU is slow and
shared): see tests/integration_helpers.py for the guest watchdog widths and the final-error bound.
"""

from __future__ import annotations

import math
import os
import signal
import statistics
from collections.abc import Callable

import pytest
from integration_helpers import (
    NODE,
    Bench,
    CleanRun,
    Probe,
    Rec,
    Trace,
    by_reason,
    chatter_bound,
    clean_run,
    first,
    fmt,
    hold_ages,
    last,
    log_events,
    pair_commands,
    plant_ticks,
    scenario,
    send_frame,
    stats,
)

from otsm_rt import codec
from otsm_rt import supervision as sv
from otsm_rt.codec import EmuFlag, EmuState, Fault, FaultKind, LinkState, MsgType, Reject, State
from otsm_rt.validate import RxValidator

pytestmark = pytest.mark.vcan

NS = 1_000_000_000
WHERE = "UML guest" if os.environ.get("OTSM_UML_GUEST") == "1" else "native vcan"
SCENARIOS = ["friction", "harmonic", "binary", "none"]
#: Closed-loop seconds of a clean run (plant time = wall time: the emulator integrates missed
#: periods). The reference settling time is ~0.6-1 s, so the last second is the converged loop.
CLEAN_DURATION_S = 2.5
FINAL_WINDOW_S = 0.3   # |x1| is judged over the last 0.3 s before the controller stopped
HOLD_WINDOW_S = 0.6    # ... against the longest command hold over the last 0.6 s


def _final_error_check(tr: Trace, scn, setpoint: float, t_end_ns: int, step: float,
                       what: str) -> tuple[float, float, float]:
    """max |x - setpoint| over the final window vs. chatter_bound() of the achieved hold time,
    and in any case below half the step (*step* = |start - setpoint|): a loop that did not
    work (wrong sign, never ACTIVE) fails even when the guest stalled so long that the
    sampled-data bound says little.

    Returns (max |x1|, bound, tau). tau = longest time one sample's command acted on the plant
    over the hold window, read from the trace (+ one nominal period, see hold_ages)."""
    pairing = pair_commands(tr)
    T = scn.plant.period_s
    ages = hold_ages(tr, pairing, t_end_ns - int(HOLD_WINDOW_S * NS), t_end_ns)
    assert ages, f"{what}: no plant tick with a command in the last {HOLD_WINDOW_S} s"
    tau = max(ages) + T
    final = [r for r in tr.of(MsgType.ENCODER)
             if t_end_ns - FINAL_WINDOW_S * NS <= r.t_ns <= t_end_ns]
    assert len(final) >= 10, f"{what}: only {len(final)} encoder frames in the final window"
    x1 = max(abs(r.frame.position - setpoint) for r in final)
    c = scn.controller
    bound = chatter_bound(c.mass, c.force_bound, scn.plant.perturbation_bound, tau)
    assert x1 <= bound, (
        f"{what}: max |x1| = {x1:.3g} over the last {FINAL_WINDOW_S} s exceeds the sampled-data "
        f"bound {bound:.3g} = K*(U+|xi|)/m*tau^2 for the longest command hold tau = "
        f"{tau * 1e3:.1f} ms measured on the trace (nominal {T * 1e3:g} ms)")
    assert x1 <= 0.5 * step, f"{what}: max |x1| = {x1:.3g}, not even half the step {step:g}"
    return x1, bound, tau


@pytest.fixture
def figures(request, record_testsuite_property, capsys) -> Callable[[str, object], None]:
    """figures(name, value): a measured figure of this run -- printed (so the guest's log shows
    what timing the assertions met) and stored as a junit suite property. Never asserted on."""
    test = request.node.name

    def record(name: str, value: object) -> None:
        record_testsuite_property(f"{test}.{name}", value)
        with capsys.disabled():
            print(f"\n[{WHERE}] {test}: {name} = {value}", end="")

    return record


# ======================================================================== clean closed loop


@pytest.fixture(scope="module", params=SCENARIOS)
def clean(request, tmp_path_factory) -> CleanRun:
    """One fault-free run per scenario through otsm_tools.bench.run_processes (shared by the
    convergence, bounds, shutdown and trace tests)."""
    name = request.param
    return clean_run(name, tmp_path_factory.mktemp(f"clean-{name}"), CLEAN_DURATION_S)


def _last_answer_ns(run: CleanRun) -> int:
    pairing = pair_commands(run.trace)
    assert pairing.pairs, f"{run.name}: no ForceCommand answered an Encoder frame"
    return pairing.pairs[-1][0].t_ns


def test_reference_scenario_converges_from_minus_one(clean: CleanRun, figures) -> None:
    assert not clean.errors, "\n".join(clean.errors)
    tr = clean.trace
    enc = tr.of(MsgType.ENCODER)
    assert enc, f"{clean.name}: no Encoder frame in the trace"
    # the run started at the scenario's initial state (-1, 0) ...
    assert enc[0].frame.position == pytest.approx(-1.0, abs=1e-6)
    assert enc[0].frame.velocity == pytest.approx(0.0, abs=1e-3)
    t_end = _last_answer_ns(clean)
    span = (t_end - enc[0].t_ns) / NS
    assert span >= CLEAN_DURATION_S - 0.5, f"only {span:.2f} s of closed loop were recorded"
    # ... and ended in the converged loop, within the sampled-data bound of the achieved timing
    x1, bound, tau = _final_error_check(tr, clean.scenario, 0.0, t_end, 1.0, clean.name)
    gaps = [(b.t_ns - a.t_ns) / NS for a, b in zip(enc, enc[1:], strict=False)]
    figures("final_abs_x1", x1)
    figures("x1_bound", bound)
    figures("tau_ms", round(tau * 1e3, 3))
    figures("encoder_period_median_ms", round(statistics.median(gaps) * 1e3, 3))
    figures("plant_missed_periods", clean.stats("plant").get("missed_periods"))
    # the controller was ACTIVE from its first answer to its stop: no fault on the way
    cst = [r.frame for r in tr.of(MsgType.CONTROLLER_STATUS)]
    active = [f for f in cst if f.state == State.ACTIVE]
    assert active, "no ControllerStatus frame reported ACTIVE"
    assert all(f.faults == 0 for f in cst), sorted({Fault(f.faults).name for f in cst})
    assert clean.stats("controller").get("faults") == "none"


def test_clean_run_commands_within_bound_and_nothing_rejected(clean: CleanRun) -> None:
    tr = clean.trace
    U = clean.scenario.controller.force_bound
    assert not tr.undecodable(), [(r.msg, r.error) for r in tr.undecodable()[:5]]
    cmds = tr.of(MsgType.FORCE_COMMAND)
    assert len(cmds) > 1000
    over = [r.frame.force for r in cmds if not abs(r.frame.force) <= U]
    assert not over, f"{len(over)} ForceCommands outside +-{U}: {over[:5]}"
    assert {r.frame.force for r in cmds if not r.frame.safe} <= {-U, 0.0, U}  # -U sign(s)
    # the controller's own counters: final stats line and every status frame
    cs = clean.stats("controller")
    assert cs, f"controller printed no stats line:\n{clean.children['controller'].log_tail()}"
    assert (cs["rejected"], cs["rejected_by_reason"], cs["lost_frames"]) == ("0", "none", "0")
    assert cs["error_frames"] == "0" and cs["send_failures"] == "0"
    assert all(r.frame.rejected_total == 0 for r in tr.of(MsgType.CONTROLLER_STATUS))
    assert all(r.frame.count == 0 for r in tr.of(MsgType.CONTROLLER_REJECTS))
    # the emulator rejected no command either
    ps = clean.stats("plant")
    assert ps["rejected"] == "0", ps
    # a receiver replaying the whole trace rejects nothing and loses nothing, on any id
    v = RxValidator(NODE, tuple(MsgType))
    for r in tr.records:
        v.check(r.msg)
    assert (v.total_rejected, v.lost_frames) == (0, 0), (v.counts_by_reason(), v.last_detail)
    end = tr.metadata.get("recording_end", {})
    assert end.get("rejected_json") == "{}", end
    assert (end.get("dropped_queue"), end.get("dropped_kernel")) == ("0", "0"), end


def test_sigterm_both_exit_0_safe_command_last_mcap_readable(clean: CleanRun) -> None:
    # run_processes SIGTERMs the controller, then the plant, then the recorder
    codes = {n: c.returncode for n, c in clean.children.items()}
    assert codes == {"recorder": 0, "controller": 0, "plant": 0}, clean.errors
    tr = clean.trace
    assert tr.status.complete and tr.status.footer and not tr.status.truncated, tr.status
    assert tr.channels["/can/raw"] == len(tr.records)
    ctrl_ids = {codec.frame_id(NODE, t) for t in (
        MsgType.FORCE_COMMAND, MsgType.CONTROLLER_STATUS, MsgType.CONTROLLER_REJECTS)}
    from_ctrl = [r for r in tr.records if r.msg.arbitration_id in ctrl_ids]
    # the controller's last two frames: ControllerStatus(STOPPED), then the safe command
    *_, st, cmd = from_ctrl
    assert st.mtype == MsgType.CONTROLLER_STATUS and st.frame.state == State.STOPPED
    assert st.frame.safe
    assert cmd.mtype == MsgType.FORCE_COMMAND
    assert (cmd.frame.force, cmd.frame.safe, cmd.frame.fault) == (0.0, True, False)
    assert last(tr.of(MsgType.FORCE_COMMAND)) is cmd
    stopped = log_events(clean.children["controller"], "stopped")
    assert len(stopped) == 1 and "safe_command_confirmed=true" in stopped[0], stopped
    # the plant applied u = 0 from the tick after the safe command to its own stop
    i = tr.index_of(cmd)
    after = [r for r in tr.records[i:] if r.mtype == MsgType.EMULATOR_DEBUG and r.frame]
    assert after, "the plant sent nothing after the controller's safe command"
    assert all(r.frame.applied_force == 0.0 for r in after[1:])
    # ... and ended with EmulatorStatus(STOPPED) and the injected totals (all zero here)
    plant_last = [r for r in tr.records if r.mtype in (MsgType.EMULATOR_STATUS,
                                                        MsgType.EMULATOR_FAULTS)]
    tail = plant_last[-(1 + len(FaultKind)):]
    assert tail[0].mtype == MsgType.EMULATOR_STATUS and tail[0].frame.state == EmuState.STOPPED
    assert sorted(r.frame.kind for r in tail[1:]) == sorted(int(k) for k in FaultKind)
    assert all(r.frame.count == 0 for r in tail[1:])


def test_trace_decodes_and_holds_every_encoder_command_pair(clean: CleanRun, figures) -> None:
    tr = clean.trace
    assert not tr.undecodable()
    enc = tr.of(MsgType.ENCODER)
    cmds = tr.of(MsgType.FORCE_COMMAND)
    # the recorder's own decoded channels hold the same frames as its raw channel
    assert tr.channels.get(f"/axis{NODE}/encoder") == len(enc)
    assert tr.channels.get(f"/axis{NODE}/command") == len(cmds)
    p = pair_commands(tr)
    cs = clean.stats("controller")
    assert not p.orphans, f"commands answering no waiting encoder: {p.orphans[:3]}"
    # drain to newest: a frame goes unanswered only when a newer one was queued behind it (or
    # it was too old to act on), and the controller counted exactly those
    assert len(p.skipped) == int(cs["superseded"]) + int(cs["stale"]), (
        len(p.skipped), cs["superseded"], cs["stale"])
    # in order: the answered counters are exactly the counters of the frames not skipped,
    # frame for frame
    fresh = [c for _, c in p.pairs]
    skipped = {id(e) for e in p.skipped}
    kept = [e for e in enc if id(e) not in skipped]
    assert [c.frame.answers for c in fresh] == [e.frame.counter for e in kept[:len(fresh)]]
    figures("max_encoders_waiting", p.max_depth)
    # the only command that answers nothing new is the shutdown safe command, the last one
    assert p.repeats == [cmds[-1]] and cmds[-1].frame.safe
    # the controller was listening before the plant's first frame: every frame before the one
    # its first answer is to was queued behind a newer one at the first wake-up (drain to
    # newest) and counted superseded, none went missing
    first = next(i for i, e in enumerate(enc) if e is p.pairs[0][0])
    assert all(id(e) in skipped for e in enc[:first]), "an early Encoder frame went missing"
    # every answer is active (ACTIVE from the first valid frame on, --auto-enable), answers
    # the frame just before it, and the counts agree with the controller's own
    assert all(not c.frame.safe for _, c in p.pairs)
    assert all(e.t_ns <= c.t_ns for e, c in p.pairs)
    assert int(cs["cycles"]) == len(p.pairs)
    assert int(cs["commands"]) == len(cmds) == len(p.pairs) + 1
    # unanswered: only the frames after the last answer -- those the plant sent after the
    # controller's final frame, and those still in its socket when SIGTERM ended the loop
    # after the frame in hand (reported, not asserted: it depends on where the signal fell)
    final_cmd = cmds[-1]
    assert len(enc) == len(p.pairs) + len(p.skipped) + len(p.tail)
    figures("unanswered_at_stop", sum(e.t_ns < final_cmd.t_ns for e in p.tail))


# =============================================================================== watchdogs


def test_emulator_killed_controller_faults_and_commands_safe(tmp_path, figures) -> None:
    scn = scenario("friction")
    T = scn.controller.period_s
    N = scn.controller.watchdog.feedback_timeout_periods
    with Bench(tmp_path, scn) as b:
        b.start()
        b.run_for(1.5)
        with Probe([MsgType.CONTROLLER_STATUS]) as probe:
            b.kill(b.plant, signal.SIGKILL)
            probe.wait_for(lambda f: f.faults & Fault.FEEDBACK_TIMEOUT,
                           "ControllerStatus with FEEDBACK_TIMEOUT after the plant was killed")
            probe.count(lambda f: f.state == State.FAULT, 5, "ControllerStatus in FAULT")
        assert b.controller.alive(), b.controller.log_tail()
        assert b.stop(b.controller) == 0, b.controller.log_tail()
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        cstats = stats(b.controller)
        faults_logged = log_events(b.controller, "fault")
    assert b.plant.returncode == -signal.SIGKILL
    enc = tr.of(MsgType.ENCODER)
    last_enc = enc[-1]
    p = pair_commands(tr)
    assert not p.orphans and len(p.skipped) == int(cstats["superseded"]) + int(cstats["stale"])
    e_ans, answer = p.pairs[-1]
    assert e_ans is last_enc, "the last Encoder frame before the kill was not answered"
    assert not answer.frame.safe, "the loop was not ACTIVE when the plant died"
    i = tr.index_of(answer)
    cmds_after = [r for r in tr.records[i + 1:] if r.mtype == MsgType.FORCE_COMMAND]
    # every command after the answer to the last encoder frame: u = 0, safe, fault flag, and
    # it answers nothing new (it names the last frame it had)
    assert len(cmds_after) >= 10
    assert all((r.frame.force, r.frame.safe, r.frame.fault) == (0.0, True, True)
               for r in cmds_after)
    assert all(r.frame.answers == last_enc.frame.counter for r in cmds_after)
    first_safe = cmds_after[0]
    # within its timeout. Not early: N periods of silence at least, on the trace's clock ...
    silent = (first_safe.t_ns - last_enc.t_ns) / NS / T
    assert silent >= N * (1 - 1e-3), f"FEEDBACK_TIMEOUT after {silent:.1f} periods < {N}"
    # ... and not late, counted in the controller's own frames: its status frames are due
    # every P seconds on the same timer that checks the watchdog, which is checked first. So
    # between the answer to the last frame and the safe command it emits the ceil(N*T/P) due
    # in the timeout, plus at most one that fell due just before it took that frame -- however
    # late the guest wakes it (a late wake-up delays both alike).
    P = 1.0 / scn.controller.watchdog.status_rate_hz
    status_after = [r for r in tr.records[i + 1:] if r.mtype == MsgType.CONTROLLER_STATUS]
    before_safe = [r.frame for r in status_after if r.t_ns < first_safe.t_ns]
    assert len(before_safe) <= math.ceil(N * T / P - 1e-9) + 1, (
        f"{len(before_safe)} ControllerStatus frames before the FEEDBACK_TIMEOUT safe command: "
        f"the watchdog of {N} periods fired more than {N * T:g} s late on its own clock")
    assert all(f.state == State.ACTIVE and f.faults == 0 for f in before_safe), before_safe
    figures("feedback_timeout_periods_on_trace", round(silent, 2))
    figures("status_frames_before_safe", len(before_safe))
    # ControllerStatus after it: FAULT(FEEDBACK_TIMEOUT), safe, until the stop
    late = [r.frame for r in status_after if r.t_ns > first_safe.t_ns]
    assert late[-1].state == State.STOPPED and len(late) >= 6
    assert all(f.state == State.FAULT and f.faults == Fault.FEEDBACK_TIMEOUT and f.safe
               for f in late[:-1])
    assert all(r.frame.state == State.ACTIVE for r in tr.of(MsgType.CONTROLLER_STATUS)
               if r.t_ns < last_enc.t_ns and r.frame.state != State.INIT)
    # it stayed alive in FAULT, commanding u = 0 every period, and said why in its log
    assert any("cause=FEEDBACK_TIMEOUT" in ln for ln in faults_logged), faults_logged
    assert cstats["faults"] == "FEEDBACK_TIMEOUT" and int(cstats["safe_commands"]) >= 10


def test_controller_killed_plant_applies_zero_and_keeps_its_schedule(tmp_path, figures
                                                                      ) -> None:
    scn = scenario("friction")
    N = scn.plant.command_timeout_periods
    with Bench(tmp_path, scn) as b:
        b.start()
        b.run_for(1.5)
        with Probe([MsgType.EMULATOR_STATUS]) as probe:
            b.kill(b.controller, signal.SIGKILL)
            probe.wait_for(lambda f: f.state == EmuState.COMMAND_TIMEOUT,
                           "EmulatorStatus COMMAND_TIMEOUT after the controller was killed")
            probe.count(lambda f: f.state == EmuState.COMMAND_TIMEOUT, 10,
                        "EmulatorStatus in COMMAND_TIMEOUT")
        assert b.plant.alive(), b.plant.log_tail()
        assert b.stop(b.plant) == 0, b.plant.log_tail()
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        pstats = stats(b.plant)
    assert b.controller.returncode == -signal.SIGKILL
    last_cmd = last(tr.of(MsgType.FORCE_COMMAND))
    assert last_cmd is not None and not last_cmd.frame.safe, "the loop was not ACTIVE"
    ticks = plant_ticks(tr)
    assert all(enc is not None and enc.frame is not None and dbg.frame is not None
               for enc, dbg in ticks)
    # the ticks whose Encoder frame went out after the controller's last command
    post = [(e, d) for e, d in ticks if e.t_ns > last_cmd.t_ns]
    # the last command is held while fresh, then u = 0 to the end
    U = scn.plant.force_bound
    held = 0
    while held < len(post) and post[held][1].frame.applied_force != 0.0:
        held += 1
    assert 1 <= held < len(post)
    assert all(abs(d.frame.applied_force) == U for _, d in post[:held])
    assert all(d.frame.applied_force == 0.0 for _, d in post[held:])
    # ... for N periods: the tick that takes the last command counts 0, each later tick adds
    # 1 + its missed periods, and u = 0 from the count N on. Which tick took it is not on the
    # trace (the kernel stamps a frame when it is queued; the plant may drain it a tick or two
    # later when softirqs run late), so: not early -- the held ticks of `post` (at least the
    # true ones) plus every period missed around them reach N; and not late, counted in the
    # plant's own frames: its EmulatorStatus frames are due every `every` grid periods, so
    # from the last command to the first u = 0 tick it sends at most N / every + 2.
    zero_t = post[held][1].t_ns
    st_before = last(tr.of(MsgType.EMULATOR_STATUS), lambda r: r.t_ns < last_cmd.t_ns)
    st_after = first(r for r in tr.of(MsgType.EMULATOR_STATUS) if r.t_ns > zero_t)
    assert st_before is not None and st_after is not None
    missed = st_after.frame.missed_periods - st_before.frame.missed_periods
    assert held + missed >= N, (held, missed, N)
    every = round(1.0 / (scn.plant.status_rate_hz * scn.plant.period_s))
    n_status = sum(last_cmd.t_ns < r.t_ns <= zero_t for r in tr.of(MsgType.EMULATOR_STATUS))
    assert n_status <= N / every + 2, (
        f"{n_status} EmulatorStatus frames (one per {every} periods) between the last command "
        f"and u = 0: the {N}-period command timeout fired late on the plant's own clock")
    figures("held_ticks_missed_periods_status_frames", (held, missed, n_status))
    # flagged as a command timeout in its state and in every Encoder frame from then on
    assert all(e.frame.status & EmuFlag.COMMAND_TIMEOUT for e, _ in post[held:])
    emu_st = [r.frame for r in tr.of(MsgType.EMULATOR_STATUS) if r.t_ns > zero_t]
    assert emu_st[-1].state == EmuState.STOPPED
    assert all(f.state == EmuState.COMMAND_TIMEOUT for f in emu_st[:-1]) and len(emu_st) >= 11
    assert pstats["last_state"] == "COMMAND_TIMEOUT" and int(pstats["timeouts"]) == 1
    # it kept its schedule: every tick sent its Encoder and EmulatorDebug frame, the alive
    # counter never broke, and the ticks on the bus are the ticks it counted
    ctr = [r.frame.counter for r in tr.of(MsgType.ENCODER)]
    assert all((b_ - a) % 16 == 1 for a, b_ in zip(ctr, ctr[1:], strict=False))
    assert int(pstats["ticks"]) == len(ticks) == len(ctr)
    assert len(post) - held >= len(emu_st) - 1  # 10+ status periods of ticks after the timeout


# ========================================================================= fault injection


def test_injected_drops_crc_and_repeats_are_detected_exactly(tmp_path, figures) -> None:
    # 2 % of each; the seed fixes the per-frame fault pattern. Seed 65 puts three lost
    # counters in a row at frame ~235 (a WRONG_SEQUENCE re-sync, not "lost frames") and at
    # most 7 rejects in any 100 frames (under reject_max = 10) in the first 4000 frames. The
    # expected counts below are derived from the trace, whatever the pattern.
    scn = scenario("friction", "plant.seed=65")
    frac = "0.02"
    with Bench(tmp_path, scn, plant_args=["--drop", frac, "--corrupt-crc", frac,
                                          "--repeat-counter", frac]) as b:
        b.start()
        b.run_for(2.5)
        with Probe([MsgType.CONTROLLER_STATUS, MsgType.CONTROLLER_REJECTS]) as probe:
            # the plant first: its totals are final and the controller receives every frame
            assert b.stop(b.plant) == 0, b.plant.log_tail()
            # the feedback timeout fires only once the controller's queue is drained, so from
            # then on its counts are final; wait for a full round of ControllerRejects after it
            probe.wait_for(lambda f: isinstance(f, codec.ControllerStatus)
                           and f.faults & Fault.FEEDBACK_TIMEOUT, "FEEDBACK_TIMEOUT status")
            seen: set[int] = set()
            while len(seen) < len(Reject):
                f = probe.wait_for(lambda f: isinstance(f, codec.ControllerRejects),
                                   "ControllerRejects")
                seen.add(f.reason)
        assert b.stop(b.controller) == 0, b.controller.log_tail()
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        cst, pst = stats(b.controller), stats(b.plant)
    end = tr.metadata["recording_end"]
    assert (end["dropped_queue"], end["dropped_kernel"]) == ("0", "0"), end
    # precondition of the exact relations: the controller's sequence state was never reset by
    # a feedback timeout before the plant's last frame (guest stalls stay under the timeout)
    plant_end = last(tr.of(MsgType.EMULATOR_STATUS)).t_ns
    early = [r for r in tr.of(MsgType.CONTROLLER_STATUS)
             if r.t_ns < plant_end and r.frame.faults & Fault.FEEDBACK_TIMEOUT]
    assert not early, "spurious FEEDBACK_TIMEOUT while the plant was running (guest stall?)"

    injected = {k: int(pst[f"injected_{k.name.lower()}"]) for k in FaultKind}
    D, C, R = (injected[FaultKind.DROP], injected[FaultKind.CORRUPT_CRC],
               injected[FaultKind.REPEAT_COUNTER])
    assert min(D, C, R) >= 10, injected  # ~2 % of ~2500 frames each
    # the emulator's EmulatorFaults frames say the same (its STOPPED block has every kind)
    last_faults = {}
    for r in tr.of(MsgType.EMULATOR_FAULTS):
        last_faults[FaultKind(r.frame.kind)] = r.frame.count
    assert last_faults == injected

    # 1. what was on the bus, tick by tick (Encoder, then EmulatorDebug, per tick)
    ticks = plant_ticks(tr)
    assert len(ticks) == int(pst["ticks"])
    seq: list[tuple[str, Rec | None]] = []
    last_valid: int | None = None
    for r, _dbg in ticks:
        if r is None:
            seq.append(("drop", None))
            continue
        if r.frame is None:
            assert r.error.reason == Reject.BAD_CRC, r.error
            seq.append(("corrupt", r))
        elif r.frame.counter == last_valid:
            seq.append(("repeat", r))
        else:
            seq.append(("pass", r))
            last_valid = r.frame.counter
    kinds = [k for k, _ in seq]
    assert (kinds.count("drop"), kinds.count("corrupt"), kinds.count("repeat")) == (D, C, R)

    # 2. what a receiver must detect: the E2E rules (validate.py docstring) over that sequence
    accepted: set[int] = set()  # id() of the frames a receiver accepts (and answers)
    ref: int | None = None
    consumed = lead = 0     # counters used by frames that never became the reference
    lost = ws = ws_gap = bad = rep = 0
    wd = scn.controller.watchdog
    link = sv.LinkSupervisor(wd.reject_window, wd.reject_max, wd.lost_max)
    reject_rate = False
    for kind, r in seq:
        if kind == "drop":
            consumed += 1
            continue
        outcome = [(sv.OK, 1)]
        if kind == "corrupt":
            bad += 1
            consumed += 1
            outcome = [(sv.ERROR, 1)]
        elif ref is None:
            lead, consumed, ref = consumed, 0, r.frame.counter
            accepted.add(id(r))
        else:
            d = (r.frame.counter - ref) % 16
            if kind == "repeat":
                assert d == 0
                rep += 1
                outcome = [(sv.ERROR, 1)]
            else:
                assert d == consumed + 1, (d, consumed)  # the gap is exactly the lost counters
                if d <= 3:
                    lost += d - 1
                    accepted.add(id(r))
                    outcome = [(sv.NODATA, d - 1), (sv.OK, 1)] if d > 1 else outcome
                else:
                    ws += 1
                    ws_gap += d - 1
                    outcome = [(sv.NODATA, 4)]  # max_delta + 1: missing data, not bad data
                consumed, ref = 0, r.frame.counter
        for o, n in outcome:
            if n and link.push(o, n) is LinkState.INVALID:
                reject_rate = True
    trailing = consumed
    assert bad == C and rep == R
    assert D + C == lost + ws_gap + lead + trailing
    figures("injected_drop_corrupt_repeat", (D, C, R))
    figures("lost_wrong_sequence_lead_trailing", (lost, ws, lead, trailing))
    figures("reject_rate_predicted", reject_rate)

    # 3. what the controller detected: exactly that
    reasons = by_reason(cst)
    assert reasons.get("BAD_CRC", 0) == C, reasons
    assert reasons.get("REPEATED", 0) == R, reasons
    assert reasons.get("WRONG_SEQUENCE", 0) == ws, reasons
    assert set(reasons) <= {"BAD_CRC", "REPEATED", "WRONG_SEQUENCE"}, reasons
    assert int(cst["lost_frames"]) == lost, (cst["lost_frames"], lost, D, C, lead, trailing)
    assert int(cst["rejected"]) == C + R + ws
    # ... and published: the last ControllerRejects per reason (sent after its queue drained)
    published: dict[int, int] = {}
    for r in tr.of(MsgType.CONTROLLER_REJECTS):
        published[r.frame.reason] = r.frame.count
    assert published[Reject.BAD_CRC] == C and published[Reject.REPEATED] == R
    assert published[Reject.WRONG_SEQUENCE] == ws
    assert last(tr.of(MsgType.CONTROLLER_STATUS)).frame.rejected_total == C + R + ws
    # the reject-rate watchdog fired iff the sequence put reject_max errors into the E2E window
    faults = set(cst["faults"].split("|"))
    assert ("REJECT_RATE" in faults) == reject_rate, (cst["faults"], reject_rate)
    assert "FEEDBACK_TIMEOUT" in faults  # the plant stopped first
    # no rejected frame was answered: every command answers a frame the receiver accepts,
    # and every accepted frame got its answer
    p = pair_commands(tr, accept=lambda r: id(r) in accepted)
    assert not p.orphans
    assert len(p.skipped) == int(cst["superseded"]) + int(cst["stale"])
    assert len(p.pairs) + len(p.skipped) == len(accepted) and len(p.pairs) == int(cst["cycles"])


# ================================================================================ set point


def test_setpoint_change_over_the_bus_is_tracked(tmp_path, figures) -> None:
    scn = scenario("friction")
    target = 0.5
    with Bench(tmp_path, scn) as b:
        b.start()
        b.run_for(1.5)          # settle at the configured set point 0 (~1 s from -1)
        send_frame(codec.Setpoint(position=target, velocity=0.0))
        b.run_for(2.0)          # 0 -> 0.5: time-optimal 0.45 s
        assert b.stop(b.controller) == 0
        assert b.stop(b.plant) == 0
        assert b.stop(b.recorder) == 0
        tr = b.trace()
        sp_logged = log_events(b.controller, "setpoint")
        cst = stats(b.controller)
    sps = tr.of(MsgType.SETPOINT)
    assert len(sps) == 1 and sps[0].frame.position == target
    assert len(sp_logged) == 1 and f"position={target}" in sp_logged[0], sp_logged
    assert cst["rejected"] == "0" and cst["faults"] == "none", cst
    t_sp = sps[0].t_ns
    # settled at 0 before the change, and at the new position at the end
    _final_error_check(tr, scn, 0.0, t_sp, 1.0, "before the set-point change")
    p = pair_commands(tr)
    x1, bound, tau = _final_error_check(tr, scn, target, p.pairs[-1][0].t_ns, target,
                                        "after the set-point change")
    figures("final_abs_x1_bound_tau_ms", (fmt(x1), fmt(bound), round(tau * 1e3, 2)))
    # the commands after the change are computed on x - 0.5: the first answers push towards it
    after = [c for e, c in p.pairs if e.t_ns > t_sp]
    assert after and after[0].frame.force == scn.controller.force_bound
    U = scn.controller.force_bound
    assert all(abs(c.frame.force) <= U for c in tr.of(MsgType.FORCE_COMMAND))

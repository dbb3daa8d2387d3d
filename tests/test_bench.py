"""``otsm-bench``: parsing, the report, the CLI's refusals, bus choice, child supervision, runs.

Host tests need no CAN: logfmt parsing, the closed-loop figures on synthetic runs, the report,
bad input refused with exit 2 before anything starts, the bus decision, the UML hand-off, and
``procs.Child`` with tiny Python children speaking sd_notify. The ``--bus virtual`` runs are
real closed-loop runs on this host (threads sharing one GIL), checked for invariants only.
``@pytest.mark.vcan`` runs are the process bench on SocketCAN (inside the UML guest in CI).
No timing thresholds anywhere: timing figures are asserted to be *reported*, never bounded.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support.bench import CALM, RUN_TIMEOUT_S, report_of, run_bench

from otsm_rt.config import load_scenario
from otsm_rt.log import format_fields
from otsm_tools.bench import cli as bench
from otsm_tools.bench import procs
from otsm_tools.bench import report as bench_report
from otsm_tools.bench import virtual as bench_virtual
from otsm_tools.bench.cli import (
    COMMAND_TIMEOUT_KEY,
    EXIT_OK,
    EXIT_RUN_FAILED,
    EXIT_USAGE,
    FEEDBACK_TIMEOUT_KEY,
    build_parser,
    decide_bus,
    format_report,
    last_event,
    parse_logfmt,
)
from otsm_tools.bench.procs import Child, wait_ready

REPO = Path(__file__).resolve().parent.parent
DIST_KEYS = ("p50", "p99", "p999", "max")
REQUIRED = ("settling_time_s", "final_abs_x1", "reaction_latency_us", "period_lateness_us",
            "missed_periods", "rejected_frames", "mcap")
def start_bench(*argv: str) -> subprocess.Popen[str]:
    env = dict(os.environ)
    env.pop("OTSM_BENCH_PROGRESS", None)
    return subprocess.Popen([sys.executable, "-m", "otsm_tools.bench", *argv], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_line(path: Path, needle: str, proc: subprocess.Popen[str]) -> None:
    """Wait until *path* contains *needle* (the run is under way); fail if the bench exits."""
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while time.monotonic() < deadline:
        if path.exists() and needle in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"the bench exited {proc.returncode} first:\n{out}\n{err}")
        time.sleep(0.05)
    proc.kill()
    pytest.fail(f"{needle!r} never appeared in {path}")


def processes_naming(text: str) -> list[str]:
    """Command lines of live processes that mention *text* (the run dir is in every child's)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append(cmd)
    return found


# ====================================================================== logfmt / stats lines
def test_parse_logfmt_reads_a_real_stats_line_after_its_prefix() -> None:
    line = ("2026-01-31T12:00:00.123Z INFO otsm.controller: event=stats cycles=4998 "
            "rejected=3 rejected_by_reason=BAD_CRC:2,REPEATED:1 faults=none "
            'latency_p50_us=212.4 latency_max_us=null what="no valid encoder frame" '
            "error=can't cpu_percent=3.5")
    f = parse_logfmt(line)
    assert f["event"] == "stats"
    assert f["cycles"] == "4998"
    assert f["rejected_by_reason"] == "BAD_CRC:2,REPEATED:1"
    assert f["what"] == "no valid encoder frame"
    # an apostrophe in a bare value must not swallow the rest of the line (shlex would)
    assert f["error"] == "can't"
    assert f["cpu_percent"] == "3.5"
    assert "2026-01-31T12:00:00.123Z" not in f and "INFO" not in f


_TEXT = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=30)
_KEYS = st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True).filter(lambda k: k != "event")


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(_KEYS, _TEXT, max_size=6))
def test_parse_logfmt_inverts_format_fields_for_any_text(fields: dict[str, str]) -> None:
    line = format_fields("stats", **fields)
    parsed = parse_logfmt(line)
    assert parsed.pop("event") == "stats"
    assert parsed == fields


def test_last_event_takes_the_last_line_of_exactly_that_event(tmp_path: Path) -> None:
    log = tmp_path / "c.log"
    log.write_text("\n".join([
        "2026-01-31T12:00:00.000Z INFO otsm.controller: event=running bus=vcan0",
        "2026-01-31T12:00:01.000Z INFO otsm.controller: event=stats cycles=1 faults=none",
        "Traceback (most recent call last): not a logfmt line event=",
        "2026-01-31T12:00:02.000Z INFO otsm.controller: event=stats cycles=2 faults=LIMIT",
        "2026-01-31T12:00:03.000Z INFO otsm.controller: event=stats_extra cycles=99",
        '2026-01-31T12:00:04.000Z INFO otsm.controller: event=note text="event=stats cycles=7"',
    ]) + "\n")
    got = last_event(log, "stats")
    assert got["cycles"] == "2" and got["faults"] == "LIMIT"
    assert last_event(log, "stopped") == {}
    assert last_event(tmp_path / "missing.log", "stats") == {}


@pytest.mark.parametrize("text,value", [("12.5", 12.5), ("0", 0.0), ("null", None),
                                        ("None", None), ("", None), ("nan", None),
                                        ("inf", None), ("abc", None), (None, None)])
def test_num_turns_missing_and_non_finite_into_none(text: str | None, value: float | None) -> None:
    assert bench._num(text) == value


# ====================================================================== closed-loop figures
FRICTION = load_scenario("friction")
U = FRICTION.controller.force_bound


def synthetic_run(n: int = 1000, settle_at: int = 300, final: float = 1e-3, tail: int = 0,
                  tail_x: float = 0.5, sp: tuple[int, float] | None = None) -> dict:
    """1 kHz run: x = -1 until sample *settle_at*, then *final*; commands answer each encoder
    frame 200 us later (bang-bang +U then -U); *tail* encoder frames after the last command
    (the plant coasting after the controller stopped) at *tail_x*."""
    t0 = 1_700_000_000_000_000_000
    enc_t = t0 + np.arange(n + tail, dtype=np.int64) * 1_000_000
    pos = np.where(np.arange(n + tail) < settle_at, -1.0, final)
    pos[n:] = tail_x
    xr = np.full(n + tail, FRICTION.controller.setpoint.position)
    vr = np.full(n + tail, FRICTION.controller.setpoint.velocity)
    if sp is not None:
        xr[sp[0]:] = sp[1]
        vr[sp[0]:] = 0.0
    cmd_t = enc_t[:n] + 200_000
    force = np.where(np.arange(n) < n // 2, U, -U)
    return {"enc_t": enc_t, "position": pos, "velocity": np.zeros(n + tail),
            "x_ref": xr, "v_ref": vr, "cmd_t": cmd_t, "force": force}


def test_closed_loop_metrics_settling_time_and_final_error() -> None:
    m = bench_report.closed_loop_metrics(synthetic_run(settle_at=300, final=1e-3), FRICTION,
                                         tol=1e-2)
    assert m["settling_time_s"] == pytest.approx(0.300)
    assert m["final_abs_x1"] == pytest.approx(1e-3)
    assert m["max_abs_u"] == U
    assert m["switches"] == 1
    assert m["encoder_frames"] == 1000 and m["command_frames"] == 1000
    assert m["open_loop_tail_frames"] == 0
    assert isinstance(m["regime"], str)


def test_closed_loop_metrics_tolerance_decides_settling() -> None:
    run = synthetic_run(settle_at=300, final=5e-3)
    assert bench_report.closed_loop_metrics(run, FRICTION, tol=1e-2)["settling_time_s"] == \
        pytest.approx(0.300)
    never = bench_report.closed_loop_metrics(run, FRICTION, tol=1e-3)
    assert never["settling_time_s"] is None
    assert never["final_abs_x1"] == pytest.approx(5e-3)


def test_closed_loop_metrics_ignore_the_open_loop_tail_after_the_last_command() -> None:
    """The controller stops first: the plant's frames after its final command are u = 0
    coasting (drifting under a harmonic perturbation) and must not spoil the figures."""
    m = bench_report.closed_loop_metrics(synthetic_run(tail=80, tail_x=0.5), FRICTION, tol=1e-2)
    assert m["open_loop_tail_frames"] == 80
    assert m["encoder_frames"] == 1000
    assert m["final_abs_x1"] == pytest.approx(1e-3)
    assert m["settling_time_s"] == pytest.approx(0.300)


def test_closed_loop_metrics_measure_x1_from_the_recorded_setpoint() -> None:
    # From sample 500 the set point is 0.2: x1 = 1e-3 - 0.2, outside the tolerance at the end.
    m = bench_report.closed_loop_metrics(synthetic_run(sp=(500, 0.2)), FRICTION, tol=1e-2)
    assert m["final_abs_x1"] == pytest.approx(0.2 - 1e-3)
    assert m["settling_time_s"] is None


def test_closed_loop_metrics_of_an_empty_run() -> None:
    empty = {k: np.zeros(0, dtype=np.int64 if k.endswith("_t") else float)
             for k in ("enc_t", "position", "velocity", "x_ref", "v_ref", "cmd_t",
                       "force")}
    m = bench_report.closed_loop_metrics(empty, FRICTION, tol=1e-2)
    assert m["settling_time_s"] is None and m["final_abs_x1"] is None
    assert m["encoder_frames"] == 0


def test_bus_gaps_count_gaps_longer_than_each_timeout() -> None:
    run = synthetic_run(n=100, tail=5)
    enc = run["enc_t"].copy()
    enc[40:] += 4_000_000   # a 5 ms gap between frames 39 and 40
    enc[70:] += 9_000_000   # a 10 ms gap between 69 and 70
    run["enc_t"] = enc
    run["cmd_t"] = enc[:100] + 200_000
    run["enc_t"][100:] += 50_000_000  # 50 ms after the controller stopped: not its watchdog's
    g = bench_report.bus_gaps(run, {"encoder": 0.003, "command": 0.012})
    assert g["encoder"] == {"timeout_ms": 3.0, "over_timeout": 2, "max_gap_ms": 10.0}
    assert g["command"]["over_timeout"] == 0
    assert g["command"]["max_gap_ms"] == pytest.approx(10.0)


# ====================================================================== the report
def synthetic_report(**changes: object) -> dict:
    r = {
        "scenario": "friction", "bus": "socketcan", "machine": "UML guest", "channel": "vcan0",
        "duration_s": 2.0, "alpha": 0.6, "time_optimal_s": 0.6324555,
        "settling_time_s": 0.7589, "final_abs_x1": 1.3e-4, "regime": "sliding",
        "max_abs_u": 1.0,
        "reaction_latency_us": {"p50": 287.26, "p99": 4383.4, "p999": 7354.6, "max": 14810.9,
                                "count": 2999},
        "period_lateness_us": {"p50": 92.3, "p99": 4549.9, "p999": None, "max": 55828.2},
        "missed_periods": 642, "rejected_frames": {"BAD_CRC": 41},
        "mcap": "/runs/a/run.mcap", "plots": "/runs/a/plots",
        "bus_gaps": {"encoder": {"timeout_ms": 3.0, "over_timeout": 7, "max_gap_ms": 51.4}},
        "relaxed_timeouts": {}, "controller_faults": "none", "errors": [], "settled": True,
        "ok": True,
    }
    r.update(changes)
    return r


def test_format_report_shows_every_figure() -> None:
    text = format_report(synthetic_report())
    assert "scenario=friction" in text and "bus=socketcan (UML guest)" in text
    assert "0.759 s" in text and "1.20x the time-optimal 0.632 s" in text
    assert "final |x1|        0.00013" in text
    assert "p50 287.3" in text
    assert "max 14810.9" in text
    assert "p999 n/a" in text  # a missing percentile is shown as such, not as a crash
    assert "642" in text and "BAD_CRC" in text
    assert "/runs/a/run.mcap" in text and "/runs/a/plots" in text
    assert "7 longer than the controller feedback timeout 3 ms" in text
    assert text.rstrip().endswith("ok")
    assert "ERROR" not in text and "controller faults" not in text


def test_format_report_of_a_failed_run_names_why() -> None:
    text = format_report(synthetic_report(
        settling_time_s=None, final_abs_x1=None, reaction_latency_us=None, settled=False,
        ok=False, controller_faults="FEEDBACK_TIMEOUT", plots=None,
        errors=["controller latched FEEDBACK_TIMEOUT and went to the safe state (u = 0)"]))
    assert "settling time     never" in text
    assert "final |x1|        n/a" in text
    assert "reaction latency  n/a" in text
    assert "ERROR: controller latched FEEDBACK_TIMEOUT" in text
    assert "controller faults FEEDBACK_TIMEOUT" in text
    assert "plots" not in text
    assert text.rstrip().endswith("FAILED")
    assert format_report(synthetic_report(settling_time_s=None, settled=False, ok=False)) \
        .rstrip().endswith("FAILED: did not settle")


def test_format_report_says_which_timeouts_were_relaxed() -> None:
    relaxed = {FEEDBACK_TIMEOUT_KEY: {"configured": 3.0, "used": 100.0, "why": "virtual bus"}}
    text = format_report(synthetic_report(bus="virtual", relaxed_timeouts=relaxed))
    assert f"{FEEDBACK_TIMEOUT_KEY} 3 -> 100 periods (virtual bus)" in text
    # the age bound relaxed with it is named too
    relaxed[FEEDBACK_TIMEOUT_KEY]["max_feedback_age_periods"] = 100.0
    text = format_report(synthetic_report(bus="virtual", relaxed_timeouts=relaxed))
    assert (f"{FEEDBACK_TIMEOUT_KEY} 3 -> 100 periods, max_feedback_age_periods -> 100 "
            "(virtual bus)") in text


def _fake_run(tmp_path: Path, controller_stats: str, plant_stats: str) -> dict:
    (tmp_path / "controller.log").write_text(
        "2026-01-31T12:00:00.000Z INFO otsm.controller: " + controller_stats + "\n")
    (tmp_path / "plant.log").write_text(plant_stats + "\n")
    return {"children": [bench_virtual._Stub("controller", tmp_path / "controller.log"),
                         bench_virtual._Stub("plant", tmp_path / "plant.log")],
            "mcap": tmp_path / "run.mcap", "errors": []}


def test_build_report_reads_the_stats_lines_and_fails_without_a_trace(tmp_path: Path) -> None:
    run = _fake_run(tmp_path, format_fields("stats", cycles=10, faults="none", cpu_percent=4.5),
                    format_fields("stats", ticks=10, missed_periods=3, lateness_p50_us=80.5,
                                  lateness_p99_us=900.0, lateness_p999_us=None,
                                  lateness_max_us=1500.25))
    args = build_parser().parse_args(["--no-plot"])
    r = bench.build_report(args, FRICTION, tmp_path, run, "socketcan", "native")
    assert r["period_lateness_us"] == {"p50": 80.5, "p99": 900.0, "p999": None, "max": 1500.25}
    assert r["missed_periods"] == 3
    assert r["controller_faults"] == "none"
    assert r["controller_cpu_percent"] == 4.5
    assert r["time_optimal_s"] == pytest.approx(2 * math.sqrt(0.1 * 1.0 / 1.0))
    assert r["relaxed_timeouts"] == {}
    assert any("no trace written" in e for e in r["errors"])
    assert r["ok"] is False and r["settled"] is False and r["plots"] is None
    json.dumps(r)  # --json must be able to print it


def test_build_report_fails_a_run_whose_controller_latched_a_fault(tmp_path: Path,
                                                                   monkeypatch) -> None:
    # Even when the trace says "settled" (friction holds a stopped axis), a latched fault is
    # the safe state, never a clean run.
    monkeypatch.setattr(bench_report, "trace_metrics",
                        lambda *a, **k: {"settling_time_s": 0.7, "final_abs_x1": 1e-4})
    run = _fake_run(tmp_path, format_fields("stats", cycles=10, faults="FEEDBACK_TIMEOUT"),
                    format_fields("stats", ticks=10, missed_periods=0))
    (tmp_path / "run.mcap").write_bytes(b"")
    args = build_parser().parse_args(["--no-plot"])
    r = bench.build_report(args, FRICTION, tmp_path, run, "socketcan", "native")
    assert r["settled"] is True
    assert r["ok"] is False
    assert r["controller_faults"] == "FEEDBACK_TIMEOUT"
    assert any("FEEDBACK_TIMEOUT" in e and "controller.log" in e for e in r["errors"])


# ====================================================================== bad input: exit 2
@pytest.fixture
def nothing_starts(monkeypatch):
    """Fail the test if the bench boots a guest, starts a process or runs the virtual bench."""
    from otsm_tools.testbed import uml as uml_run

    def boom(*a, **k):
        raise AssertionError("bad input must be refused before anything starts")

    monkeypatch.setattr(uml_run, "run_in_guest", boom)
    monkeypatch.setattr(procs.Child, "start", boom)
    monkeypatch.setattr(bench, "run_processes", boom)
    monkeypatch.setattr(bench_virtual, "run_virtual", boom)


@pytest.mark.parametrize("bus", ["uml", "auto", "virtual"])
@pytest.mark.parametrize("argv,named", [
    (["--scenario", "no_such_scenario"], "no_such_scenario"),
    (["--set", "controller.law.alpha=abc"], "controller.law.alpha"),
    (["--set", "controller.law.alphaa=0.5"], "controller.law.alphaa"),
    (["--set", "plant.force_bound=0.1"], "plant.perturbation"),
    (["--set", "no_equals_sign"], "KEY=VALUE"),
    (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "-1"], "--duration"),
    (["--tol", "0"], "--tol"),
    (["--ready-timeout", "0"], "--ready-timeout"),
    (["--plant-arg=--corrupt-crc=2"], "--corrupt-crc"),
    (["--plant-arg=--set=command_timeout_periods=-1"], "command_timeout_periods"),
    (["--controller-arg=--set=law.alpha=-1"], "law.alpha"),
])
def test_bad_input_exits_2_naming_it_before_anything_starts(argv, named, bus, nothing_starts,
                                                            capsys) -> None:
    assert bench.main([*argv, "--bus", bus]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert named in err, err
    assert "Traceback" not in err


def test_unknown_child_argument_exits_2(nothing_starts, capsys) -> None:
    assert bench.main(["--bus", "uml", "--plant-arg=--no-such-flag"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "--plant-arg" in err and "--no-such-flag" in err


def test_bad_scenario_file_is_named_with_its_path(tmp_path: Path, nothing_starts,
                                                  capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\ncontroller:\n  law: {kind: otsm, alpha: fast}\n")
    assert bench.main(["--scenario", str(bad), "--bus", "uml"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert str(bad) in err and "controller.law.alpha" in err


def test_socketcan_on_an_unusable_channel_exits_2(monkeypatch, nothing_starts, capsys) -> None:
    from otsm_tools.testbed import vcan

    monkeypatch.setattr(vcan, "vcan_reason", lambda ch: f"cannot bind {ch}")
    assert bench.main(["--bus", "socketcan", "--channel", "vcan7"]) == EXIT_USAGE
    err = capsys.readouterr().err
    assert "vcan7" in err and "cannot bind vcan7" in err


# ====================================================================== where the bus comes from
def _args(*argv: str):
    return build_parser().parse_args(list(argv))


def test_decide_bus(monkeypatch) -> None:
    from otsm_tools.testbed import vcan

    calls: list[str] = []

    def reason(value):
        def f(ch):
            calls.append(ch)
            return value
        return f

    monkeypatch.setattr(vcan, "vcan_reason", reason(None))
    assert decide_bus(_args("--channel", "vcan3"))[0] == "socketcan"
    assert calls == ["vcan3"]
    assert decide_bus(_args("--bus", "socketcan"))[0] == "socketcan"
    mode, why = decide_bus(_args("--bus", "uml"))
    assert mode == "uml" and "asked" in why  # --bus uml even where vcan works

    monkeypatch.setattr(vcan, "vcan_reason", reason("the kernel has no SocketCAN"))
    monkeypatch.setattr(vcan, "kernel_has_can", lambda: False)
    mode, why = decide_bus(_args())
    assert mode == "uml" and "the kernel has no SocketCAN" in why and "vcan0" in why
    with pytest.raises(SystemExit, match="vcan0 unusable: the kernel has no SocketCAN"):
        decide_bus(_args("--bus", "socketcan"))

    def no_probe(ch):
        raise AssertionError("--bus virtual needs no vcan probe")

    monkeypatch.setattr(vcan, "vcan_reason", no_probe)
    assert decide_bus(_args("--bus", "virtual"))[0] == "virtual"


def test_decide_bus_brings_up_vcan_on_a_kernel_with_can(monkeypatch) -> None:
    """A normal Linux box (kernel has CAN, vcan0 not up): otsm-vcan up, never the guest; when
    that is not permitted, a clear error naming the way out, exit path not the guest."""
    from otsm_tools.testbed import vcan

    monkeypatch.setattr(vcan, "vcan_reason", lambda ch: f"cannot bind {ch}")
    monkeypatch.setattr(vcan, "kernel_has_can", lambda: True)
    ups: list[list[str]] = []
    monkeypatch.setattr(vcan, "cmd_up", lambda chs: ups.append(list(chs)) or 0)
    mode, why = decide_bus(_args())
    assert mode == "socketcan" and "brought up" in why and ups == [["vcan0"]]
    monkeypatch.setattr(vcan, "cmd_up", lambda chs: 1)  # not root: sudo lines were printed
    with pytest.raises(SystemExit, match="vcan0 is not up.*--bus uml"):
        decide_bus(_args())


def test_uml_hand_off_runs_on_a_host_run_dir_shared_with_the_guest(tmp_path: Path,
                                                                   monkeypatch) -> None:
    """A run dir under /tmp would otherwise be the guest's own tmpfs and vanish with it."""
    from otsm_tools.testbed import uml as uml_run
    from otsm_tools.testbed import vcan

    seen: dict = {}

    def fake_guest(cmd, cwd=None, env=None, timeout=None, **options):
        seen.update(cmd=list(cmd), cwd=cwd, env=dict(env), options=options)
        return 7

    monkeypatch.setattr(vcan, "vcan_reason", lambda ch: "no CAN here")
    monkeypatch.setattr(uml_run, "run_in_guest", fake_guest)
    out = tmp_path / "not" / "yet"
    rc = bench.main(["--duration", "1", "--out", str(out), "--json", "--scenario", "harmonic"])
    assert rc == 7  # the guest's exit code is the bench's
    assert out.is_dir()  # created on the host, before the guest boots
    cmd = seen["cmd"]
    assert cmd[:3] == [sys.executable, "-m", "otsm_tools.bench"]
    # the last --bus/--out win in argparse: the inner run is native SocketCAN on the host dir
    inner = build_parser().parse_args(cmd[3:])
    assert inner.bus == "socketcan" and inner.out == out.resolve() and inner.json
    assert inner.scenario == "harmonic" and inner.duration == 1.0
    assert str(out.resolve()) in seen["options"]["shares"]
    assert seen["options"]["channels"] == ["vcan0"]
    assert seen["env"]["OTSM_BENCH_MACHINE"] == "UML guest"


@pytest.mark.parametrize("exc,code", [
    ("UmlUnavailable", EXIT_RUN_FAILED),  # user-mode-linux missing: the run could not happen
    ("GuestError", EXIT_RUN_FAILED),      # boot failure, kernel panic
    ("UmlError", EXIT_USAGE),             # e.g. --out /tmp itself cannot be shared
])
def test_guest_problems_are_clear_messages_not_tracebacks(exc: str, code: int, tmp_path: Path,
                                                          monkeypatch, capsys) -> None:
    from otsm_tools.testbed import uml as uml_run
    from otsm_tools.testbed import vcan

    def fail(*a, **k):
        raise getattr(uml_run, exc)("the reason, with what to do about it")

    monkeypatch.setattr(vcan, "vcan_reason", lambda ch: "no CAN here")
    monkeypatch.setattr(uml_run, "run_in_guest", fail)
    assert bench.main(["--out", str(tmp_path / "r")]) == code
    err = capsys.readouterr().err
    assert "the reason, with what to do about it" in err and "Traceback" not in err


# ====================================================================== procs.Child
CHILD = textwrap.dedent("""
    import os, signal, socket, sys, time
    mode = sys.argv[1]
    if mode == "die":
        sys.exit(5)
    def term(signum, frame):
        sys.exit(3)
    signal.signal(signal.SIGTERM, signal.SIG_IGN if mode == "stubborn" else term)
    addr = os.environ["NOTIFY_SOCKET"]
    if addr.startswith("@"):
        addr = "\\0" + addr[1:]
    if mode != "silent":
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.sendto(b"READY=1\\nSTATUS=running fine", addr)
        s.close()
    print("child up", flush=True)
    while True:
        time.sleep(0.01)
""")


@pytest.fixture
def child_script(tmp_path: Path) -> Path:
    p = tmp_path / "child.py"
    p.write_text(CHILD)
    return p


def make_child(script: Path, mode: str, run_dir: Path, name: str = "kid") -> Child:
    run_dir.mkdir(parents=True, exist_ok=True)
    return Child(name, [sys.executable, str(script), mode], run_dir)


def test_child_ready_status_sigterm_and_exit_code(child_script: Path, tmp_path: Path) -> None:
    c = make_child(child_script, "ready", tmp_path / "run")
    c.start()
    try:
        assert wait_ready([c], 60.0) is None
        assert c.ready and c.alive()
        assert c.status == "running fine"
        assert "READY=1" in c.messages
    finally:
        rc = c.terminate()
    assert rc == 3 and c.returncode == 3  # the child's own exit code after SIGTERM
    assert not c.alive()
    assert not (tmp_path / "run" / "kid.notify").exists()  # socket removed
    assert "child up" in c.log_tail()


def test_child_that_dies_before_ready_is_returned(child_script: Path, tmp_path: Path) -> None:
    ok = make_child(child_script, "ready", tmp_path / "run", "ok")
    dead = make_child(child_script, "die", tmp_path / "run", "dead")
    ok.start()
    dead.start()
    try:
        assert wait_ready([ok, dead], 60.0) is dead
        assert dead.proc is not None and dead.proc.wait(60) == 5
        assert not dead.ready
    finally:
        for c in (ok, dead):
            c.terminate()
    assert dead.returncode == 5


def test_child_that_never_says_ready_is_returned_at_the_timeout(child_script: Path,
                                                                tmp_path: Path) -> None:
    c = make_child(child_script, "silent", tmp_path / "run")
    c.start()
    try:
        assert wait_ready([c], 0.3) is c
        assert c.alive() and not c.ready
    finally:
        assert c.terminate() == 3


def test_child_ignoring_sigterm_is_killed(child_script: Path, tmp_path: Path) -> None:
    c = make_child(child_script, "stubborn", tmp_path / "run")
    c.start()
    assert wait_ready([c], 60.0) is None
    assert c.terminate(timeout=0.5) == -signal.SIGKILL
    assert not c.alive()


def test_child_notify_socket_for_a_deep_or_relative_run_dir(child_script: Path, tmp_path: Path,
                                                            monkeypatch) -> None:
    """sun_path holds 107 bytes; NOTIFY_SOCKET must be absolute: both still get READY."""
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    c = make_child(child_script, "ready", deep)
    monkeypatch.chdir(tmp_path)
    rel = make_child(child_script, "ready", Path("relative"), "rel")
    for x in (c, rel):
        x.start()
    try:
        assert wait_ready([c, rel], 60.0) is None
    finally:
        for x in (c, rel):
            x.terminate()


# ====================================================================== --bus virtual (host)
def _relax(*argv: str):
    args = build_parser().parse_args(["--bus", "virtual", *argv])
    scn = load_scenario(args.scenario, args.set)
    return bench_virtual.relax_timeouts(args, scn.controller, scn.plant)


def test_relax_timeouts_raises_both_watchdogs_to_the_relaxed_time() -> None:
    c, p, relaxed = _relax()
    want = bench_virtual.RELAXED_TIMEOUT_S
    assert c.watchdog.feedback_timeout_periods * c.period_s == pytest.approx(want)
    assert p.command_timeout_periods * p.period_s == pytest.approx(want)
    assert relaxed[FEEDBACK_TIMEOUT_KEY]["configured"] == 10.0
    assert relaxed[FEEDBACK_TIMEOUT_KEY]["used"] == c.watchdog.feedback_timeout_periods
    # the feedback age bound is relaxed with the feedback timeout, and said so
    assert c.watchdog.max_feedback_age_periods == c.watchdog.feedback_timeout_periods
    assert relaxed[FEEDBACK_TIMEOUT_KEY]["max_feedback_age_periods"] == \
        c.watchdog.max_feedback_age_periods
    assert relaxed[COMMAND_TIMEOUT_KEY]["used"] == p.command_timeout_periods
    # nothing else changes
    base = load_scenario("friction")
    assert c.law == base.controller.law and c.watchdog.reject_max == base.controller.watchdog.reject_max
    assert p.perturbations == base.plant.perturbations


@pytest.mark.parametrize("argv,kept", [
    (["--strict-timeouts"], {FEEDBACK_TIMEOUT_KEY, COMMAND_TIMEOUT_KEY}),
    (["--set", f"{FEEDBACK_TIMEOUT_KEY}=4"], {FEEDBACK_TIMEOUT_KEY}),
    (["--controller-arg=--set=watchdog.feedback_timeout_periods=4"], {FEEDBACK_TIMEOUT_KEY}),
    (["--plant-arg=--set", "--plant-arg=plant.command_timeout_periods=4"], {COMMAND_TIMEOUT_KEY}),
])
def test_relax_timeouts_keeps_what_the_user_chose(argv: list[str], kept: set[str]) -> None:
    _c, _p, relaxed = _relax(*argv)
    assert set(relaxed) == {FEEDBACK_TIMEOUT_KEY, COMMAND_TIMEOUT_KEY} - kept


def test_relax_timeouts_never_shortens_a_longer_timeout(tmp_path: Path) -> None:
    scn = tmp_path / "long.yaml"
    scn.write_text("name: long\nplant:\n  command_timeout_periods: 500\n")
    c, p, relaxed = _relax("--scenario", str(scn))
    assert p.command_timeout_periods == 500
    assert set(relaxed) == {FEEDBACK_TIMEOUT_KEY}


def _max_encoder_gap_ms(report: dict) -> float | None:
    g = (report.get("bus_gaps") or {}).get("encoder") or {}
    return g.get("max_gap_ms")


def test_virtual_bus_relaxes_the_watchdogs_and_says_so(tmp_path: Path) -> None:
    """Three 1 kHz loops on one GIL: the strict 3-period timeouts would trip on the host's
    scheduling. The bench relaxes them, says so, and the run stays a closed-loop run."""
    proc = run_bench("--bus", "virtual", "--duration", "1.5", "--json", "--no-plot",
                     "--out", str(tmp_path))
    r = report_of(proc)
    assert r["bus"] == "virtual" and r["machine"] == "host"
    for key in REQUIRED:
        assert key in r, key
    relaxed = r["relaxed_timeouts"]
    assert set(relaxed) == {FEEDBACK_TIMEOUT_KEY, COMMAND_TIMEOUT_KEY}
    for key, v in relaxed.items():
        assert v["used"] > v["configured"] == (10.0 if key == FEEDBACK_TIMEOUT_KEY else 3.0)
        assert v["why"]
    used = relaxed[FEEDBACK_TIMEOUT_KEY]["used"]
    # The configuration the loops really ran with is the relaxed one (run dir and the log).
    import yaml
    ctl = yaml.safe_load((tmp_path / "controller.yaml").read_text())
    plant = yaml.safe_load((tmp_path / "plant.yaml").read_text())
    assert ctl["watchdog"]["feedback_timeout_periods"] == used
    assert plant["command_timeout_periods"] == relaxed[COMMAND_TIMEOUT_KEY]["used"]
    running = last_event(tmp_path / "controller.log", "running")
    assert float(running["timeout_ms"]) == pytest.approx(used * 1.0)
    # Invariants of any run: bounded command, the fault state reported, a consistent verdict.
    assert r["max_abs_u"] <= FRICTION.controller.force_bound
    assert isinstance(r["controller_faults"], str)
    assert r["ok"] == (not r["errors"] and r["settled"])
    assert proc.returncode == (EXIT_OK if r["ok"] else EXIT_RUN_FAILED)
    # The watchdog trips only when feedback stops for its timeout: unless the host starved the
    # loops for half of it, no fault may latch and the axis must settle.
    gap = _max_encoder_gap_ms(r)
    assert gap is not None
    if gap < 0.5 * used * FRICTION.controller.period_s * 1e3:
        assert r["controller_faults"] == "none", r["errors"]
        assert r["settled"], r
        assert r["ok"], r["errors"]


def test_virtual_bus_strict_timeouts_and_child_args(tmp_path: Path) -> None:
    """--strict-timeouts keeps the configured 10 periods (a fault then fails the run, named);
    --plant-arg
    applies in virtual mode too (the injected CRC errors show up as rejected frames)."""
    proc = run_bench("--bus", "virtual", "--duration", "1", "--json", "--no-plot",
                     "--strict-timeouts", "--plant-arg=--corrupt-crc=0.02",
                     "--out", str(tmp_path))
    r = report_of(proc)
    assert r["relaxed_timeouts"] == {}
    running = last_event(tmp_path / "controller.log", "running")
    assert float(running["timeout_ms"]) == pytest.approx(10.0)
    assert r["rejected_frames"].get("BAD_CRC", 0) > 0
    assert int(r["plant_stats"]["injected_corrupt_crc"]) > 0
    faults = r["controller_faults"]
    assert isinstance(faults, str)
    if faults != "none":
        assert not r["ok"] and proc.returncode == EXIT_RUN_FAILED
        assert any(faults in e for e in r["errors"])
    assert r["ok"] == (not r["errors"] and r["settled"])


def test_sigterm_stops_a_virtual_run_in_order(tmp_path: Path) -> None:
    proc = start_bench("--bus", "virtual", "--duration", "600", "--no-plot",
                       "--out", str(tmp_path))
    try:
        wait_for_line(tmp_path / "controller.log", "event=running", proc)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == bench.EXIT_TERMINATED, err
    assert "terminated" in err and "Traceback" not in err
    stopped = last_event(tmp_path / "controller.log", "stopped")
    assert stopped.get("safe_command_confirmed") == "true"  # its last frame was the safe one
    assert (tmp_path / "run.mcap").stat().st_size > 0


# ====================================================================== SocketCAN (vcan)


def _check_trace(mcap: Path, report: dict) -> None:
    from otsm_tools.trace import plot as trace_plot

    run = trace_plot.load_run(mcap, FRICTION.controller.node_id, progress=False)
    assert run["enc_t"].size >= report["encoder_frames"] > 0
    assert run["cmd_t"].size == report["command_frames"] > 0
    assert np.all(np.abs(run["force"]) <= FRICTION.controller.force_bound)
    assert not run["truncated"]


@pytest.mark.vcan
def test_socketcan_bench_friction_json(tmp_path: Path) -> None:
    proc = run_bench("--bus", "socketcan", "--scenario", "friction", "--duration", "2",
                     "--json", "--out", str(tmp_path), *CALM)
    assert proc.returncode == EXIT_OK, proc.stdout + proc.stderr
    r = report_of(proc)
    for key in REQUIRED:
        assert key in r, key
    for key in ("reaction_latency_us", "period_lateness_us"):
        assert set(DIST_KEYS) <= set(r[key]), key
        for k in DIST_KEYS:
            assert isinstance(r[key][k], float | int) and r[key][k] >= 0, (key, k)
    assert isinstance(r["missed_periods"], int) and r["missed_periods"] >= 0
    assert r["bus"] == "socketcan" and r["relaxed_timeouts"] == {}  # only --bus virtual relaxes
    assert r["bus_gaps"]["encoder"]["timeout_ms"] == pytest.approx(100.0)  # the --set is used
    assert r["settled"] and r["ok"] and r["errors"] == []
    assert isinstance(r["settling_time_s"], float)
    assert r["final_abs_x1"] < 1e-2  # the shipped default --tol (the run judges with 0.05)
    assert r["max_abs_u"] <= FRICTION.controller.force_bound
    assert r["controller_faults"] == "none"
    assert r["rejected_frames"] == {}
    mcap = Path(r["mcap"])
    assert mcap == tmp_path / "run.mcap" and mcap.stat().st_size > 0
    _check_trace(mcap, r)
    pngs = [Path(p) for p in r["plot_files"]]
    assert pngs and all(p.suffix == ".png" and p.stat().st_size > 0 for p in pngs)
    assert all(p.parent == tmp_path / "plots" for p in pngs)


@pytest.mark.vcan
def test_socketcan_bench_counts_injected_crc_errors(tmp_path: Path) -> None:
    proc = run_bench("--bus", "socketcan", "--scenario", "friction", "--duration", "2",
                     "--json", "--no-plot", "--plant-arg=--corrupt-crc=0.02",
                     "--out", str(tmp_path), *CALM)
    r = report_of(proc)
    injected = int(r["plant_stats"]["injected_corrupt_crc"])
    assert injected > 0
    bad = r["rejected_frames"].get("BAD_CRC", 0)
    assert bad > 0
    assert bad == injected  # the recorder saw every corrupted frame, and only those
    assert set(r["rejected_frames"]) == {"BAD_CRC"}
    # the controller counted and dropped them (it stops first, so it saw at most all of them)
    text = r["controller_stats"]["rejected_by_reason"]
    by_reason = {} if text == "none" else {k: int(v) for k, v in
                                           (kv.split(":") for kv in text.split(","))}
    assert 0 < by_reason.get("BAD_CRC", 0) <= injected
    assert r["max_abs_u"] <= FRICTION.controller.force_bound
    _check_trace(Path(r["mcap"]), r)
    # A latched fault (a 100 ms stall of the plant alone) fails the run, and the report names it.
    faults = r["controller_faults"]
    if faults != "none":
        assert proc.returncode == EXIT_RUN_FAILED and not r["ok"]
        assert any(faults in e for e in r["errors"])
    else:
        assert proc.returncode == EXIT_OK, proc.stdout + proc.stderr



@pytest.mark.vcan
def test_sigterm_to_the_bench_stops_every_child(tmp_path: Path) -> None:
    """The children run in their own sessions (Ctrl-C at a terminal reaches only the bench);
    a SIGTERM to the bench must still stop all three, controller first, none left behind."""
    proc = start_bench("--bus", "socketcan", "--duration", "600", "--no-plot",
                       "--out", str(tmp_path), *CALM)
    try:
        wait_for_line(tmp_path / "plant.log", "event=start", proc)  # all three are running
        assert len(processes_naming(str(tmp_path))) >= 3
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == bench.EXIT_TERMINATED, err
    assert "Traceback" not in err
    assert processes_naming(str(tmp_path)) == []
    stopped = last_event(tmp_path / "controller.log", "stopped")
    assert stopped.get("reason") == "signal"
    assert stopped.get("safe_command_confirmed") == "true"
    assert last_event(tmp_path / "plant.log", "stats")  # the plant stopped cleanly too
    from otsm_tools.trace import plot as trace_plot

    run = trace_plot.load_run(tmp_path / "run.mcap", FRICTION.controller.node_id,
                              progress=False)
    assert run["enc_t"].size > 0 and not run["truncated"]

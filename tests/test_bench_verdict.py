"""The bench's verdict: settled means it stayed in the band, an incomplete trace fails the run,
and the figures that explain a wide band (host tests: synthetic runs and traces, the virtual bus).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support.traces import T0_NS

from otsm_rt import codec
from otsm_rt.codec import AliveCounter
from otsm_rt.config import load_scenario
from otsm_rt.log import format_fields
from otsm_rt.stats import format_id_counts, parse_id_counts
from otsm_tools.bench import cli as bench
from otsm_tools.bench import report as bench_report
from otsm_tools.bench import virtual as bench_virtual
from otsm_tools.bench.cli import EXIT_RUN_FAILED, build_parser, format_report
from otsm_tools.testbed import machine
from otsm_tools.trace.mcap_io import TraceWriter
from otsm_tools.trace.record import FrameRecorder

FRICTION = load_scenario("friction")
MS = 1_000_000


# ------------------------------------------------------------------------- band and stalls


def test_band_figures_entered_left_and_the_band_it_held() -> None:
    t = np.arange(1000) * 1e-3
    x1 = np.where(t < 0.3, -1.0, 1e-3)
    x1[(t > 0.5) & (t < 0.52)] = 0.02  # an excursion out of the band after settling
    b = bench_report.band_figures(t, x1, 1e-2)
    assert b["entered_band_at"] == pytest.approx(0.3)
    assert b["left_band_at"] == pytest.approx(0.501)
    assert b["residual_band"] == pytest.approx(0.02)  # the excursion belongs to the band held
    assert b["residual_band_p99"] <= 0.02
    stayed = bench_report.band_figures(t, np.where(t < 0.3, -1.0, 1e-3), 1e-2, 0.1)
    assert stayed["left_band_at"] is None and stayed["residual_band"] == pytest.approx(1e-3)
    assert stayed["residual_band_from_s"] == pytest.approx(0.4)
    never = bench_report.band_figures(t, np.ones(1000), 1e-2)
    assert never["entered_band_at"] is None and never["residual_band"] is None


def test_approach_time_is_the_laws_time_from_the_band_edge() -> None:
    c = FRICTION.controller
    want = 2 * np.sqrt(max(1.0, c.law.alpha) * c.mass * 1e-2 / c.force_bound)
    assert bench_report.approach_time(FRICTION, 1e-2) == pytest.approx(want)


def test_stalls_count_gaps_longer_than_two_periods() -> None:
    enc = T0_NS + np.arange(100, dtype=np.int64) * MS
    enc[50:] += 5 * MS  # one 6 ms gap
    enc[80:] += 2 * MS  # one 3 ms gap
    enc[90:] += MS // 2  # 1.5 ms: not a stall
    s = bench_report.stalls(enc, 1e-3)
    assert s == {"count": 2, "max_ms": 6.0, "total_ms": 9.0, "threshold_ms": 2.0}


def test_a_run_that_leaves_the_band_after_settling_is_not_settled() -> None:
    n = 1000
    enc_t = T0_NS + np.arange(n, dtype=np.int64) * MS
    pos = np.where(np.arange(n) < 300, -1.0, 1e-3)
    pos[700:705] = 0.05
    run = {"enc_t": enc_t, "position": pos, "velocity": np.zeros(n),
           "x_ref": np.zeros(n), "v_ref": np.zeros(n),
           "cmd_t": enc_t + 200_000, "force": np.ones(n)}
    m = bench_report.closed_loop_metrics(run, FRICTION, tol=1e-2)
    assert m["entered_band_at"] == pytest.approx(0.3)
    assert m["left_band_at"] == pytest.approx(0.7)
    assert m["settling_time_s"] == pytest.approx(0.705)  # the last entry, as offline
    assert m["residual_band"] == pytest.approx(0.05)


# ------------------------------------------------------------------------ the cross-check


def _stats(plant: dict[int, int], ctl: dict[int, int], tx_errors: int = 0) -> dict:
    return {"plant": {"frames_out": format_id_counts(plant), "tx_errors": str(tx_errors)},
            "controller": {"frames_sent": format_id_counts(ctl)}}


REC_OK = {"complete": True, "state": "complete", "lost": 0}


def test_id_counts_round_trip() -> None:
    d = {0x002: 5000, 0x00A: 5, 0x7FF: 1}
    assert parse_id_counts(format_id_counts(d)) == d
    assert format_id_counts({}) == "none" and parse_id_counts("none") == {}
    with pytest.raises(ValueError):
        parse_id_counts("0x002=5")


def test_cross_check_of_a_complete_trace() -> None:
    c = bench_report.trace_cross_check({"0x002": 100, "0x003": 99, "0x010": 4},
                                       _stats({0x002: 100}, {0x003: 99}), REC_OK)
    assert c["trace_complete"] is True and c["trace_missing_frames"] == 0
    assert c["trace_check"]["by_id"]["0x002"] == {"sender": "plant", "type": "ENCODER",
                                                  "sent": 100, "recorded": 100, "missing": 0}
    assert "recorder first" in c["trace_check"]["window"]


def test_cross_check_names_what_is_missing_per_id() -> None:
    c = bench_report.trace_cross_check({"0x002": 60, "0x003": 99},
                                       _stats({0x002: 100}, {0x003: 99}), REC_OK)
    assert c["trace_complete"] is False and c["trace_missing_frames"] == 40
    assert c["trace_check"]["reasons"] == [
        "40 of 100 ENCODER frames (0x002) the plant sent are not in the trace"]


def test_cross_check_failed_sends_never_reached_the_bus() -> None:
    c = bench_report.trace_cross_check({"0x002": 97}, _stats({0x002: 100}, {}, tx_errors=3),
                                       REC_OK)
    assert c["trace_complete"] is True and c["trace_missing_frames"] == 0
    assert c["trace_check"]["notes"]


def test_cross_check_believes_the_recorder_when_it_says_it_lost_frames() -> None:
    rec = {"complete": False, "state": "incomplete: 7 frames lost by the recorder", "lost": 7}
    c = bench_report.trace_cross_check({"0x002": 100}, _stats({0x002: 100}, {}), rec)
    assert c["trace_complete"] is False and c["trace_missing_frames"] == 7
    assert "recorder: incomplete: 7 frames lost" in c["trace_check"]["reasons"][0]


def test_cross_check_without_the_senders_counts_is_not_complete() -> None:
    c = bench_report.trace_cross_check({"0x002": 100}, {"plant": {"ticks": "100"}}, REC_OK)
    assert c["trace_complete"] is False
    assert any("plant printed no frames_out" in r for r in c["trace_check"]["reasons"])
    assert any("controller printed no frames_sent" in r for r in c["trace_check"]["reasons"])


# ------------------------------------------------------------ build_report on a real trace


def _trace(path: Path, n: int = 1200, excursion: bool = False, drop: range = range(0),
           finished: bool = True) -> tuple[dict[int, int], dict[int, int]]:
    """A 1 kHz run on node 0 through the recorder's write path: x from -1 into the band at
    frame 300 (then 1e-3; with *excursion* out again at 900..904), each Encoder answered by a
    ForceCommand. Frames in *drop* are sent (counted) but never reach the file. Returns what
    the plant and the controller "sent" by id."""
    w = TraceWriter(path, chunk_size=4096)
    rec = FrameRecorder(w)
    enc, cmd = AliveCounter(), AliveCounter()
    sent_p: dict[int, int] = {}
    sent_c: dict[int, int] = {}
    for k in range(n):
        x = -1.0 if k < 300 else (0.05 if excursion and 900 <= k < 905 else 1e-3)
        c = enc.next()
        t = T0_NS + k * MS
        for who, (tm, msg) in (("p", (t, codec.encode(codec.Encoder(x, 0.0, 0, c), 0))),
                               ("c", (t + 200_000, codec.encode(
                                   codec.ForceCommand(-1.0 if x > 0 else 1.0, c, False, False,
                                                      cmd.next()), 0)))):
            d = sent_p if who == "p" else sent_c
            d[msg.arbitration_id] = d.get(msg.arbitration_id, 0) + 1
            if k not in drop:
                rec.record(msg, tm)
    if finished:
        w.metadata("recording_end", {"frames": str(rec.frames), "lost": "0",
                                     "complete": "true", "dropped_queue": "0",
                                     "dropped_kernel": "0", "stop_reason": "SIGTERM"})
    w.close()
    return sent_p, sent_c


def _report(tmp_path: Path, sent: tuple[dict[int, int], dict[int, int]]) -> dict:
    (tmp_path / "controller.log").write_text(format_fields(
        "stats", cycles=1200, faults="none", frames_sent=format_id_counts(sent[1])) + "\n")
    (tmp_path / "plant.log").write_text(format_fields(
        "stats", ticks=1200, missed_periods=0, tx_errors=0,
        frames_out=format_id_counts(sent[0])) + "\n")
    run = {"children": [bench_virtual._Stub("controller", tmp_path / "controller.log"),
                        bench_virtual._Stub("plant", tmp_path / "plant.log")],
           "mcap": tmp_path / "run.mcap", "errors": []}
    args = build_parser().parse_args(["--no-plot", "--duration", "1.2"])
    r = bench.build_report(args, FRICTION, tmp_path, run, "socketcan", "native")
    json.dumps(r)  # --json prints it
    return r


def test_a_clean_trace_is_complete_settled_and_ok(tmp_path: Path) -> None:
    r = _report(tmp_path, _trace(tmp_path / "run.mcap"))
    assert r["trace_complete"] is True and r["trace_missing_frames"] == 0, r["trace_check"]
    assert r["settled"] and r["left_band_at"] is None and r["ok"], r["errors"]
    assert r["residual_band"] == pytest.approx(1e-3)
    assert r["stalls"]["count"] == 0
    assert isinstance(r["sim_residual_band"], float) and r["sim_residual_band"] > 0
    assert r["residual_band_ratio"] == pytest.approx(1e-3 / r["sim_residual_band"])
    text = format_report(r)
    assert "residual band     max 0.001" in text and "offline" in text
    assert "(complete: every frame" in text and text.rstrip().endswith("ok")


def test_frames_missing_from_the_trace_fail_the_run_and_say_why(tmp_path: Path) -> None:
    r = _report(tmp_path, _trace(tmp_path / "run.mcap", drop=range(500, 540)))
    assert r["trace_complete"] is False and r["trace_missing_frames"] == 80
    assert not r["ok"]
    err = next(e for e in r["errors"] if e.startswith("trace incomplete"))
    assert "40 of 1200 ENCODER frames (0x002) the plant sent" in err
    assert "40 of 1200 FORCE_COMMAND frames (0x003) the controller sent" in err
    # the hole is a stall too: 499 -> 541 (540's counter jumped: a receiver drops it)
    assert r["stalls"]["count"] == 1 and r["stalls"]["max_ms"] == pytest.approx(42.0)
    assert "INCOMPLETE: 80 frames missing" in format_report(r)


def test_a_file_the_recorder_did_not_finish_is_incomplete(tmp_path: Path) -> None:
    r = _report(tmp_path, _trace(tmp_path / "run.mcap", finished=False))
    assert r["trace_complete"] is False and not r["ok"]
    assert any("recorder: incomplete" in e for e in r["errors"])


def test_leaving_the_band_after_settling_fails_the_run(tmp_path: Path) -> None:
    r = _report(tmp_path, _trace(tmp_path / "run.mcap", excursion=True))
    assert r["trace_complete"] is True and r["errors"] == []
    assert r["settled"] is False and r["ok"] is False
    assert r["entered_band_at"] == pytest.approx(0.3) and r["left_band_at"] == pytest.approx(0.9)
    assert r["residual_band"] == pytest.approx(0.05)
    text = format_report(r)
    assert "settling time     never" in text and "LEFT it at 0.900 s" in text
    assert text.rstrip().endswith("FAILED: left the band at 0.900 s (not settled)")


# ---------------------------------------------------------- a real run made incomplete


def test_a_virtual_run_whose_recorder_misses_frames_exits_1(tmp_path: Path, monkeypatch,
                                                            capsys) -> None:
    """The recorder silently misses every 25th frame (as a stalled recorder whose socket was
    never drained did): it cannot know, but the bench's cross-check does."""
    from otsm_tools.trace import record

    real = record.BusSource.recv
    seen = [0]

    def lossy(self: Any, timeout: float) -> Any:
        while True:
            item = real(self, timeout)
            if item is None:
                return None
            seen[0] += 1
            if seen[0] % 25:
                return item

    monkeypatch.setattr(record.BusSource, "recv", lossy)
    rc = bench.main(["--bus", "virtual", "--duration", "1", "--json", "--no-plot",
                     "--out", str(tmp_path)])
    r = json.loads(capsys.readouterr().out)
    assert rc == EXIT_RUN_FAILED
    assert r["trace_complete"] is False and r["trace_missing_frames"] > 0
    assert r["ok"] is False
    assert any(e.startswith("trace incomplete") and "not in the trace" in e
               for e in r["errors"])


def test_a_virtual_run_has_a_complete_trace(tmp_path: Path, capsys) -> None:
    bench.main(["--bus", "virtual", "--duration", "1", "--json", "--no-plot",
                "--out", str(tmp_path)])
    r = json.loads(capsys.readouterr().out)
    assert r["trace_complete"] is True, r["trace_check"]
    assert r["trace_missing_frames"] == 0
    by_id = r["trace_check"]["by_id"]
    assert by_id["0x002"]["sent"] == by_id["0x002"]["recorded"] > 0  # every Encoder frame
    assert by_id["0x003"]["sent"] == by_id["0x003"]["recorded"] > 0  # every ForceCommand
    for key in ("settled", "left_band_at", "residual_band", "residual_band_p99", "stalls",
                "sim_residual_band", "residual_band_ratio"):
        assert key in r, key


# ------------------------------------------------------------------------- guest detection

UML_CPUINFO = "processor\t: 0\nvendor_id\t: User Mode Linux\nmodel name\t: UML\nmode\t\t: skas\n"
HOST_CPUINFO = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R)\n"


def test_the_guest_is_recognised_from_its_kernel_whoever_started_it() -> None:
    assert machine.in_uml_guest(UML_CPUINFO, env={})
    assert "model name : UML" in machine.uml_guest_evidence(
        "model name\t: UML\n", env={})
    assert not machine.in_uml_guest(HOST_CPUINFO, env={})
    assert machine.in_uml_guest(HOST_CPUINFO, env={"OTSM_UML_GUEST": "1"})


def test_bench_in_a_guest_it_did_not_boot_labels_and_relaxes_as_its_own(monkeypatch,
                                                                       tmp_path: Path,
                                                                       capsys) -> None:
    """``tools/uml_run.py -- otsm-bench --bus socketcan``: no OTSM_BENCH_MACHINE, but the
    kernel says UML: the same label and the same relaxed timeouts as a bench-booted guest."""
    from otsm_tools.testbed import vcan

    monkeypatch.delenv("OTSM_BENCH_MACHINE", raising=False)
    monkeypatch.setattr(vcan, "vcan_reason", lambda ch: None)
    monkeypatch.setattr(machine, "in_uml_guest", lambda *a, **k: True)
    seen: dict[str, Any] = {}

    def fake_run(args: Any, scenario: Any, out: Path, relax: str | None = None) -> dict:
        seen["relax"] = relax
        return {"children": [], "mcap": out / "run.mcap", "errors": []}

    monkeypatch.setattr(bench, "run_processes", fake_run)
    rc = bench.main(["--bus", "socketcan", "--json", "--no-plot", "--out", str(tmp_path)])
    r = json.loads(capsys.readouterr().out)
    assert r["machine"] == "UML guest" and seen["relax"] == bench.WHY_GUEST
    assert rc == EXIT_RUN_FAILED  # (no trace in this fake run)
    monkeypatch.setattr(machine, "in_uml_guest", lambda *a, **k: False)
    bench.main(["--bus", "socketcan", "--json", "--no-plot", "--out", str(tmp_path)])
    assert json.loads(capsys.readouterr().out)["machine"] == "native"
    assert seen["relax"] is None


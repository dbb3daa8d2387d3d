"""The recorder loses nothing it could have kept, and says so when it loses anyway (host tests).

Fake sources stand in for the socket: one that holds frames the receive loop never got to (a
stalled recorder: only the stop drain can take them), one whose kernel drop counter moves, one
that floods a tiny queue. The report then tells the recorder's holes from faults on the wire.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest
from support.traces import NS, T0_NS, closed_loop

from otsm_rt import codec
from otsm_rt.codec import AliveCounter
from otsm_tools.trace import cli as trace
from otsm_tools.trace.integrity import TOPIC_LOSS, recording_state
from otsm_tools.trace.mcap_io import TraceReader, TraceWriter
from otsm_tools.trace.record import (
    DEFAULT_PRIORITY,
    FrameRecorder,
    LossMark,
    Recorder,
    default_priority,
    load_config_file,
)
from otsm_tools.trace.report import format_text, report_dict

REPO = Path(__file__).resolve().parent.parent


def _frames(n: int, t0: int = T0_NS) -> list[tuple[int, can.Message]]:
    enc = AliveCounter()
    return [(t0 + k * 1_000_000, codec.encode(codec.Encoder(0.001 * k, 0.0, 0, enc.next()), 0))
            for k in range(n)]


class StalledSource:
    """Frames sit "in the socket"; the receive loop's waits (timeout > 0) never see them, as in
    a recorder stalled behind real-time loops. Only the stop drain (non-blocking reads) can."""

    kernel_drops = 0
    drop_counter = True
    notes: list[str] = []

    def __init__(self, frames: list[tuple[int, can.Message]]) -> None:
        self.q = collections.deque(frames)

    def recv_batch(self, timeout: float, max_frames: int = 1024) -> list[tuple[int, Any]]:
        if timeout > 0:
            time.sleep(min(timeout, 0.01))
            return []
        out = []
        while self.q and len(out) < max_frames:
            out.append(self.q.popleft())
        return out

    def recv(self, timeout: float) -> Any:  # pragma: no cover - recv_batch is used
        raise AssertionError("the batch path reads this source")


class DroppingSource:
    """One frame per recv; the kernel drop counter jumps before some frames (as SO_RXQ_OVFL
    reports it), and the exact count read at the stop (SO_MEMINFO) is higher still."""

    drop_counter = True
    notes: list[str] = []

    def __init__(self, frames: list[tuple[int, can.Message]], drops_before: dict[int, int],
                 final_drops: int) -> None:
        self.frames = collections.deque(enumerate(frames))
        self.drops_before = drops_before
        self.kernel_drops = 0
        self.final = final_drops

    def recv(self, timeout: float) -> Any:
        if not self.frames:
            time.sleep(min(timeout, 0.01))
            return None
        i, item = self.frames.popleft()
        self.kernel_drops += self.drops_before.get(i, 0)
        return item

    def read_drops(self) -> int:
        self.kernel_drops = max(self.kernel_drops, self.final)
        return self.kernel_drops


def _run(rec: Recorder, before_stop: Any = None) -> Any:
    box: list[Any] = []
    th = threading.Thread(target=lambda: box.append(rec.run()))
    th.start()
    assert rec.ready.wait(10)
    if before_stop is not None:
        before_stop()
    rec.stop("test")
    th.join(30)
    assert not th.is_alive()
    return box[0]


def test_stop_drains_what_a_stalled_recorder_never_read(tmp_path: Path) -> None:
    frames = _frames(5000)
    out = tmp_path / "stalled.mcap"
    rec = Recorder(out, source=StalledSource(frames), interface="fake", channel="x")
    res = _run(rec)
    assert res.frames == 5000 and res.drained == 5000
    assert res.drain_end == "empty" and res.complete and res.drops == 0
    reader = TraceReader(out)
    times = [m.log_time for m in reader.messages(("/can/raw",))]
    assert times == [t for t, _ in frames]
    end = reader.metadata["recording_end"]
    assert end["complete"] == "true" and end["lost"] == "0" and end["drained"] == "5000"
    assert recording_state(reader.metadata).complete


def test_a_drain_cut_by_its_time_bound_makes_the_trace_incomplete(tmp_path: Path) -> None:
    out = tmp_path / "bounded.mcap"
    rec = Recorder(out, source=StalledSource(_frames(3000)), interface="fake", channel="x",
                   drain_s=0.0)
    res = _run(rec)
    assert res.drained == 0 and res.drain_end.startswith("time bound")
    assert not res.complete and "did not empty the socket" in res.incomplete_why
    md = TraceReader(out)
    md.scan()
    assert md.metadata["recording_end"]["complete"] == "false"
    assert "INCOMPLETE" in res.summary()


def test_kernel_drops_are_marked_where_they_happened_and_exact_at_the_stop(tmp_path: Path
                                                                           ) -> None:
    frames = _frames(300)
    src = DroppingSource(frames, {100: 7, 200: 5}, final_drops=15)
    out = tmp_path / "drops.mcap"
    rec = Recorder(out, source=src, interface="fake", channel="x", poll_s=0.0)
    res = _run(rec, before_stop=lambda: _wait(lambda: rec.recorder.frames == 300))
    assert res.frames == 300 and res.dropped_kernel == 15  # read at the stop, not frame-late
    assert not res.complete and "15 frames lost" in res.incomplete_why
    reader = TraceReader(out)
    marks = [(m.log_time, m.json()) for m in reader.messages((TOPIC_LOSS,))]
    assert marks[0] == (frames[100][0], {"kind": "kernel", "lost": 7, "total": 7})
    assert marks[1] == (frames[200][0], {"kind": "kernel", "lost": 5, "total": 12})
    assert marks[2][1] == {"kind": "kernel", "lost": 3, "total": 15}  # after the last frame
    state = recording_state(reader.metadata)
    assert not state.complete and state.lost == 15
    assert state.label().startswith("incomplete: 15 frames lost")


def _wait(pred: Any, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_a_full_queue_is_counted_and_marked_before_the_next_frame_kept(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "q.mcap", source=StalledSource([]), interface="fake",
                   channel="x", queue_max=10)
    items = _frames(25)
    rec._offer(items)  # 10 fit, 15 dropped
    assert rec.dropped == 15 and rec._q.qsize() == 10
    first = [rec._q.get_nowait() for _ in range(10)]  # the writer empties the queue
    assert [t for t, _ in first] == [t for t, _ in items[:10]]
    later = _frames(3, T0_NS + 10 * NS)
    rec._offer(later)  # room again: a LossMark first, then the frames
    got = [rec._q.get_nowait() for _ in range(rec._q.qsize())]
    assert len(got) == 4 and isinstance(got[0][1], LossMark) and got[0][0] == later[0][0]
    mark = got[0][1]
    assert (mark.kind, mark.lost, mark.total) == ("queue", 15, 15)
    assert got[1:] == later
    rec.writer.close()


def test_recorder_priority_defaults_below_the_loops(tmp_path: Path) -> None:
    ctl = load_config_file(REPO / "config" / "controller.yaml")
    plant = load_config_file(REPO / "config" / "plant.yaml")
    assert ctl.obj.realtime.priority == plant.obj.realtime.priority == 80
    assert default_priority([ctl, plant]) == 70
    assert default_priority([]) == DEFAULT_PRIORITY
    low = tmp_path / "low.yaml"
    low.write_text((REPO / "config" / "controller.yaml").read_text()
                   .replace("priority: 80", "priority: 5"))
    assert default_priority([load_config_file(low)]) == 1  # still above SCHED_OTHER


def test_record_cli_refuses_a_bad_priority_and_buffer(tmp_path: Path, capsys) -> None:
    out = str(tmp_path / "x.mcap")
    assert trace.main(["record", "--self-test-rate", "10", "--out", out, "--priority",
                       "0"]) == 2
    assert "--priority" in capsys.readouterr().err
    assert trace.main(["record", "--self-test-rate", "10", "--out", out, "--rcvbuf-mib",
                       "0"]) == 2
    assert "--rcvbuf-mib" in capsys.readouterr().err


# ------------------------------------------------------------------------------ the report


def _trace_with_hole(path: Path, marked: bool) -> int:
    """A 1 s closed loop of which periods 400..439 never reached the file; with *marked*, the
    recorder said so (a loss mark before the next frame, and its end record)."""
    frames = closed_loop(1.0)
    t_lo, t_hi = T0_NS + 400 * 1_000_000, T0_NS + 440 * 1_000_000
    kept = [(t, m) for t, m in frames if not t_lo <= t < t_hi]
    lost = len(frames) - len(kept)
    w = TraceWriter(path, chunk_size=4096)
    rec = FrameRecorder(w)
    done = False
    for t, m in kept:
        if marked and not done and t >= t_hi:
            rec.loss(t, LossMark("kernel", lost, lost))
            done = True
        rec.record(m, t)
    if marked:
        w.metadata("recording_end", {"frames": str(len(kept)), "dropped_queue": "0",
                                     "dropped_kernel": str(lost), "lost": str(lost),
                                     "complete": "false",
                                     "incomplete_why": f"{lost} frames lost by the recorder"})
    w.close()
    return lost


def test_report_tells_the_recorders_holes_from_faults_on_the_wire(tmp_path: Path) -> None:
    marked, unmarked = tmp_path / "marked.mcap", tmp_path / "unmarked.mcap"
    lost = _trace_with_hole(marked, True)
    _trace_with_hole(unmarked, False)
    wire = report_dict(unmarked)
    # without the recorder's word the hole looks like the bus lost frames
    assert wire["rejected_frames"].get("WRONG_SEQUENCE", 0) > 0
    assert wire["missed_periods"] > 0 and wire["encoder_gaps"]["timing_gaps"] == 1
    rep = report_dict(marked)
    assert rep["rejected_frames"] == {}
    assert rep["missed_periods"] == 0 and rep["encoder_gaps"]["counter_gaps"] == 0
    assert rep["encoder_period_us"]["max"] == pytest.approx(1000.0)
    assert rep["axes"]["0"]["recorder_gaps"] == 1
    r = rep["recorder"]
    assert not r["complete"] and r["lost"] == lost and r["lost_marked"] == lost
    assert r["first_loss_s"] == pytest.approx(0.44, abs=1e-3)
    text = format_text(rep)
    assert f"recording incomplete: {lost} frames lost by the recorder" in text.splitlines()[0]
    assert "not counted as bus faults" in text


def test_report_latency_per_axis_names_the_worst(tmp_path: Path, capsys) -> None:
    from support.traces import write_trace

    p = tmp_path / "axes.mcap"
    frames = closed_loop(0.2, node=0, latency_s=0.0003) + closed_loop(
        0.2, node=1, latency_s=0.0009, t0_ns=T0_NS + 50_000)
    frames.sort(key=lambda x: x[0])
    write_trace(p, frames)
    rep = report_dict(p)
    worst = rep["reaction_latency_worst_axis"]
    assert worst["axis"] == "1" and worst["max"] == pytest.approx(900.0)
    assert rep["axes"]["0"]["reaction_latency_us"]["max"] == pytest.approx(300.0)
    assert trace.main(["report", str(p)]) == 0
    text = capsys.readouterr().out
    assert "reaction latency [us] axis1 (worst)" in text and "all axes pooled" in text


def test_info_says_complete_or_incomplete_and_why(tmp_path: Path, capsys) -> None:
    p = tmp_path / "marked.mcap"
    lost = _trace_with_hole(p, True)
    assert trace.main(["info", str(p)]) == 0
    out = capsys.readouterr().out
    assert f"recording: incomplete: {lost} frames lost by the recorder" in out
    info = trace.info_dict(p)
    assert info["recording_complete"] is False and info["recorder_lost"] == lost


def test_a_refused_priority_is_a_warning_and_the_recording_goes_on(monkeypatch, capsys) -> None:
    import errno
    import os

    from otsm_tools.trace.record import setup_priority

    def refuse(*_a: Any) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    got = setup_priority(70)
    assert got["requested"] == "SCHED_FIFO/70" and got["sched"] != "SCHED_FIFO"
    assert "EPERM" in got["warning"]
    err = capsys.readouterr().err
    assert "WARNING: cannot run at SCHED_FIFO/70" in err and "frames may be lost" in err
    assert setup_priority(None)["requested"] == "none"

"""python-can log formats in otsm-trace (report/info/plot/export read them, convert writes them),
and the live Foxglove view of ``record --live``."""

from __future__ import annotations

import asyncio
import json
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from support.traces import closed_loop, write_trace
from support.transport import VCAN_CHANNEL

from otsm_tools.trace import cli as trace
from otsm_tools.trace.frames import iter_raw
from otsm_tools.trace.mcap_io import TraceWriter
from otsm_tools.trace.report import report_dict
from otsm_tools.trace.source import LOG_RESOLUTION_NS, LogTrace, open_trace

FIXTURES = Path(__file__).parent / "files" / "traces"
REF = FIXTURES / "reference_run.mcap"
#: What a log must reproduce of the MCAP's report (its timing and verdict figures).
FIGURES = ("reaction_latency_us", "encoder_period_us", "missed_periods", "encoder_gaps",
           "rejected_frames", "commands", "bus_load")


def _figures(rep: dict) -> dict:
    return {k: rep[k] for k in FIGURES} | {"axes": {
        n: {k: a[k] for k in ("reaction_latency_us", "encoder_period_us")}
        for n, a in rep["axes"].items()}}


def test_candump_log_of_a_run_reports_the_same_figures_as_its_mcap(tmp_path: Path) -> None:
    mcap_rep = report_dict(REF)
    assert mcap_rep["reaction_latency_us"]["count"] > 100
    # the shipped fixture (made by `otsm-trace export --format candump`) and a fresh export
    fresh = tmp_path / "run.log"
    assert trace.main(["export", str(REF), "--format", "candump", "--out", str(fresh)]) == 0
    for log in (FIXTURES / "reference_run.log", fresh, FIXTURES / "reference_run.blf"):
        rep = report_dict(log)
        assert _figures(rep) == _figures(mcap_rep), log
        assert rep["frames"]["total"] == mcap_rep["frames"]["total"]
        # a log has no recorder verdict: never called complete
        assert rep["recorder"]["complete"] is False and "unknown" in rep["recorder"]["state"]
        assert "no configs" in rep["file"]["note"]
    assert "unknown" not in mcap_rep["recorder"]["state"] and mcap_rep["file"]["note"] == ""


@pytest.mark.parametrize("suffix", [".blf", ".trc", ".csv", ".log", ".log.gz", ".asc"])
def test_convert_round_trip_keeps_every_frame_and_time(tmp_path: Path, suffix: str) -> None:
    frames = closed_loop(0.05)
    # odd ns times: what a log keeps of them is the microsecond
    frames = [(t + 123 * (i % 7), m) for i, (t, m) in enumerate(frames)]
    src = tmp_path / "run.mcap"
    write_trace(src, frames)
    mid = tmp_path / f"run{suffix}"
    back = tmp_path / "back.mcap"
    assert trace.main(["convert", str(src), str(mid)]) == 0
    assert trace.main(["convert", str(mid), str(back)]) == 0
    got = list(iter_raw(open_trace(back)))
    assert len(got) == len(frames)
    times = [t for t, _ in got]
    sent = [t for t, _ in frames]
    # python-can's float seconds: each time comes back on the microsecond, within 1 us
    assert all(t % LOG_RESOLUTION_NS == 0 for t in times)
    if suffix == ".asc":
        # ASC: offsets in us from a start written to the millisecond: intervals kept to 1 us
        assert all(abs((a - times[0]) - (b - sent[0])) < LOG_RESOLUTION_NS
                   for a, b in zip(times, sent, strict=True))
        assert abs(times[0] - sent[0]) < 1_000_000
    else:
        assert all(abs(a - b) < LOG_RESOLUTION_NS for a, b in zip(times, sent, strict=True))
    for (_, a), (_, b) in zip(frames, got, strict=True):
        assert (a.arbitration_id, bytes(a.data), a.dlc, a.is_extended_id, a.is_error_frame) == \
            (b.arbitration_id, bytes(b.data), b.dlc, b.is_extended_id, b.is_error_frame)
    # the MCAP made from a log has the decoded channels and says where it came from
    info = trace.info_dict(back)
    topics = {c["topic"] for c in info["channels"]}
    assert {"/can/raw", "/axis0/encoder", "/axis0/command"} <= topics
    assert info["metadata"]["converted"]["format"] == suffix.removesuffix(".gz")


def test_export_csv_is_python_cans_csv(tmp_path: Path) -> None:
    out = tmp_path / "run.csv"
    assert trace.main(["export", str(REF), "--format", "csv", "--out", str(out)]) == 0
    ref = list(iter_raw(open_trace(REF)))
    with open(out) as f:
        back = list(can.CSVReader(f))
    assert len(back) == len(ref)
    for (t, a), b in zip(ref, back, strict=True):
        assert b.arbitration_id == a.arbitration_id and bytes(b.data) == bytes(a.data)
        assert round(b.timestamp * 1e6) == round(t / 1000)


def test_info_and_plot_read_logs_and_say_what_they_lack(tmp_path: Path, capsys) -> None:
    log = FIXTURES / "reference_run.log"
    assert trace.main(["info", str(log)]) == 0
    out = capsys.readouterr().out
    assert "no configs" in out and "unknown" in out
    info = trace.info_dict(log)
    assert info["format"] == ".log" and info["recording_complete"] is False
    assert info["channels"][0]["count"] == sum(1 for _ in can.LogReader(str(log)))
    assert info["metadata"] == {}
    from otsm_tools.trace.replay import load_frames

    assert len(load_frames(log)) == info["channels"][0]["count"]  # replay reads logs too
    pytest.importorskip("matplotlib")
    assert trace.main(["plot", str(log), "--out", str(tmp_path / "p")]) == 0
    assert "shipped defaults" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [
        "phase_portrait.png", "steady_state.png", "time_optimal.png", "time_series.png"]
    assert trace.main(["plot", str(log), "--out", str(tmp_path / "q"), "--config",
                       str(tmp_path / "missing.yaml")]) == 2


def test_unreadable_log_and_unknown_output_give_clear_errors(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.blf"
    bad.write_bytes(b"not a blf file at all" * 10)
    for cmd in (["report", str(bad)], ["info", str(bad)],
                ["convert", str(bad), str(tmp_path / "o.mcap")],
                ["convert", str(REF), str(tmp_path / "o.xyz")],
                ["report", str(tmp_path / "missing.asc")]):
        assert trace.main(cmd) == 2, cmd
        err = capsys.readouterr().err
        assert "error" in err and "Traceback" not in err, (cmd, err)
    assert isinstance(open_trace(FIXTURES / "reference_run.blf"), LogTrace)


# ------------------------------------------------------------------------------- live view


def _live_client(port: int, topics: set[str], after_subscribe, want: int) -> tuple[dict, list]:
    """Connect like Foxglove: read the advertisements, subscribe to ``topics``, collect ``want``
    message-data frames as (topic, log time, payload)."""
    websockets = pytest.importorskip("websockets")

    async def run() -> tuple[dict, list]:
        async with websockets.connect(f"ws://127.0.0.1:{port}",
                                      subprotocols=["foxglove.sdk.v1"]) as ws:
            advertised: dict[int, dict] = {}
            assert json.loads(await ws.recv())["op"] == "serverInfo"
            while not topics <= {c["topic"] for c in advertised.values()}:
                m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if m["op"] == "advertise":
                    advertised.update({c["id"]: c for c in m["channels"]})
            subs = {i: c for i, c in enumerate(advertised.values()) if c["topic"] in topics}
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
            await asyncio.sleep(0.3)
            after_subscribe()
            got = []
            while len(got) < want:
                m = await asyncio.wait_for(ws.recv(), 10)
                if isinstance(m, bytes) and m[0] == 1:
                    sub, t_ns = struct.unpack_from("<IQ", m, 1)
                    got.append((subs[sub]["topic"], t_ns, json.loads(m[13:])))
            return {c["topic"]: c for c in advertised.values()}, got

    return asyncio.run(run())


def test_live_server_advertises_the_trace_channels_and_sends_messages(tmp_path: Path) -> None:
    pytest.importorskip("foxglove")
    from otsm_tools.trace.live import LiveServer
    from otsm_tools.trace.record import FrameRecorder

    live = LiveServer("127.0.0.1", 0)
    w = TraceWriter(tmp_path / "live.mcap")
    rec = FrameRecorder(w)
    w.attach_tap(live)  # channels made before the tap are advertised too
    frames = closed_loop(0.02)
    first = next(i for i, (_, m) in enumerate(frames) if m.arbitration_id == 0x002) + 1
    for t, m in frames[:first]:  # up to the first Encoder frame: its channel exists
        rec.record(m, t)
    frames = frames[first:]

    def send() -> None:
        for t, m in frames:
            rec.record(m, t)

    try:
        adv, got = _live_client(live.port, {"/can/raw", "/axis0/encoder"}, send,
                                want=sum(1 for _, m in frames if m.arbitration_id == 0x002) * 2)
    finally:
        live.close()
        w.close()
    assert adv["/axis0/encoder"]["schemaEncoding"] == "jsonschema"
    assert "x1" in json.loads(adv["/axis0/encoder"]["schema"])["properties"]
    assert {"/can/raw", "/can/rejected", "/log"} <= set(adv)
    enc = [d for topic, _, d in got if topic == "/axis0/encoder"]
    assert enc and {"position", "x1", "s"} <= set(enc[0])
    raw_times = [t for topic, t, _ in got if topic == "/can/raw"]
    assert raw_times[:3] == [t for t, _ in frames[:3]]  # the receive times, as in the file
    assert live.dropped == 0 and live.sent >= len(got)


def test_live_view_drops_are_counted_and_never_reach_the_file(tmp_path: Path) -> None:
    pytest.importorskip("foxglove")
    from otsm_tools.trace.live import LiveServer

    live = LiveServer("127.0.0.1", 0, queue_max=0)  # every live message finds the queue full
    w = TraceWriter(tmp_path / "x.mcap")
    w.attach_tap(live)
    cid = w.channel("/t", "t", {"type": "object"})
    for i in range(10):
        w.write(cid, 1000 + i, b"{}")
    live.close()
    w.close()
    assert live.dropped == 10 and live.sent == 0
    assert sum(1 for _ in open_trace(tmp_path / "x.mcap").messages(("/t",))) == 10


def test_record_live_serves_while_it_records(tmp_path: Path, capsys) -> None:
    pytest.importorskip("foxglove")
    out = tmp_path / "x.mcap"
    assert trace.main(["record", "--self-test-rate", "200", "--self-test-count", "40",
                       "--duration", "1", "--out", str(out), "--live", "0"]) == 0
    err = capsys.readouterr().err
    assert "live view on ws://127.0.0.1:" in err and "dropped from the live view" in err
    info = trace.info_dict(out)
    raw = next(c for c in info["channels"] if c["topic"] == "/can/raw")
    assert raw["count"] == 40 and info["recording_complete"]


# ------------------------------------------------------------------------------- vcan


@pytest.mark.vcan
def test_real_candump_log_reports_the_same_latencies_as_the_recorders_mcap(
        tmp_path: Path) -> None:
    """candump -L and otsm-trace record on the same vcan traffic: the same report figures."""
    if shutil.which("candump") is None:
        pytest.skip("can-utils' candump is not installed")
    src = tmp_path / "src.mcap"
    write_trace(src, closed_loop(0.2))
    log = tmp_path / "candump.log"
    mcap = tmp_path / "rec.mcap"
    with open(log, "w") as f:
        dump = subprocess.Popen(["candump", "-L", VCAN_CHANNEL], stdout=f)
    recp = subprocess.Popen([sys.executable, "-m", "otsm_tools.trace", "record", "--interface",
                             "socketcan", "--channel", VCAN_CHANNEL, "--out", str(mcap),
                             "--no-rt"], stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while "scheduling" not in line:
            line = recp.stderr.readline()
            assert line, "the recorder ended before it was ready"
        time.sleep(0.5)
        assert trace.main(["replay", str(src), "--interface", "socketcan", "--channel",
                           VCAN_CHANNEL]) == 0
        time.sleep(0.5)
    finally:
        recp.terminate()
        recp.wait(30)
        dump.terminate()
        dump.wait(10)
    a, b = report_dict(mcap), report_dict(log)
    n = sum(1 for _ in can.LogReader(str(log)))
    assert a["frames"]["total"] == b["frames"]["total"] == n > 0
    la, lb = a["reaction_latency_us"], b["reaction_latency_us"]
    assert la["count"] == lb["count"] > 0
    # the same kernel receive stamps; candump prints them to the microsecond
    for k in ("p50", "p90", "p99", "max", "min"):
        assert abs(la[k] - lb[k]) <= 1.0, (k, la, lb)


# ------------------------------------------------------------------------------- layout


def test_shipped_foxglove_layout_is_built_from_the_recorders_fields() -> None:
    pytest.importorskip("foxglove")
    from otsm_tools.trace.layout import layout_text, series
    from otsm_tools.trace.schemas import decoded_topic, frame_schema

    shipped = Path(__file__).parents[1] / "config" / "foxglove-layout.json"
    assert shipped.read_text() == layout_text()
    text = shipped.read_text()
    for items in series().values():
        for mt, fieldname, _ in items:
            assert fieldname in frame_schema(mt)["properties"], (mt, fieldname)
            assert f'"{decoded_topic(0, mt)}.{fieldname}"' in text
    assert {"phase portrait x1-x2", "x1, u, xi over time", "reaction latency [us]"} <= set(series())

"""otsm-trace record / report: a scripted run over a bus, known latencies, killed recorders.

The recordings over a bus run on both transports (the ``transport`` fixture,
tests/support/transport.py): python-can's ``virtual`` bus and SocketCAN (vcan, marked
``vcan``), where the recorder reads the socket itself with kernel timestamps.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import jsonschema
import pytest
from mcap.reader import NonSeekingReader, make_reader
from support.traces import NS, T0_NS, closed_loop, write_trace
from support.transport import Transport

from otsm_rt import codec, laws
from otsm_rt.codec import AliveCounter, MsgType
from otsm_rt.regime import Regime
from otsm_tools.trace import cli as trace
from otsm_tools.trace.mcap_io import TraceReader
from otsm_tools.trace.record import Recorder, load_config_file, open_source
from otsm_tools.trace.report import report_dict


def read_all(path: Path) -> dict[str, list[tuple[int, dict]]]:
    """Every message per topic, read with the mcap library's own (seeking) reader."""
    out: dict[str, list[tuple[int, dict]]] = {}
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return out


def validate_all(path: Path) -> int:
    """jsonschema-validate every message against its channel's schema; returns the count."""
    n = 0
    validators: dict[int, jsonschema.protocols.Validator] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema", channel.topic
            assert channel.message_encoding == "json"
            v = validators.get(schema.id)
            if v is None:
                sch = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(sch)
                v = validators[schema.id] = jsonschema.Draft202012Validator(sch)
            v.validate(json.loads(message.data))
            n += 1
    return n


# ------------------------------------------------------------------------- scripted recording


CONTROLLER_YAML = """\
axis: {node_id: 2}
mass: 0.2
force_bound: 2.0
law: {kind: otsm, alpha: 0.8}
setpoint: {position: 0.25}
period_us: 1000
"""


def _script(node: int) -> tuple[list[can.Message], dict[str, int]]:
    """A scripted bus: status transitions, 50 encoder/command pairs, faults and bad frames."""
    enc, cmd, cst, est, efl = (AliveCounter() for _ in range(5))
    E = codec.encode
    msgs: list[can.Message] = []
    msgs.append(E(codec.ControllerStatus(codec.State.INIT, 0, 0, True, 0, 0, cst.next()), node))
    msgs.append(E(codec.EmulatorStatus(codec.EmuState.RUNNING, 0, 0, 12, est.next()), node))
    msgs.append(E(codec.ControllerStatus(codec.State.READY, 0, 0, True, 0, 0, cst.next()), node))
    msgs.append(E(codec.Control(codec.ControlCmd.ENABLE, codec.Target.CONTROLLER), node))
    msgs.append(E(codec.ControllerStatus(codec.State.ACTIVE, 0, 1, False, 0, 250, cst.next()),
                  node))
    for k in range(50):
        c = enc.next()
        msgs.append(E(codec.Encoder(-1.0 + 0.01 * k, 0.5 - 0.01 * k, 0, c), node))
        msgs.append(E(codec.ForceCommand(1.0 if k % 3 else -1.0, c, False, False, cmd.next()),
                      node))
    # a repeated encoder counter (decodes, but a receiver drops it: REPEATED)
    rep = E(codec.Encoder(0.0, 0.0, 0, c), node)
    msgs.append(rep)
    bad = E(codec.Encoder(0.1, 0.1, 0, enc.next()), node)
    bad.data[0] ^= 0x5A  # BAD_CRC
    msgs.append(bad)
    msgs.append(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, dlc=2, data=b"\1\2"))
    msgs.append(can.Message(arbitration_id=(node << 5) | MsgType.ENCODER, is_extended_id=False,
                            is_remote_frame=True, dlc=8))
    msgs.append(can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8, data=bytes(8)))
    msgs.append(E(codec.EmulatorFaults(codec.FaultKind.DROP, 0, efl.next()), node))
    msgs.append(E(codec.EmulatorFaults(codec.FaultKind.DROP, 3, efl.next()), node))
    msgs.append(E(codec.ControllerStatus(codec.State.FAULT, int(codec.Fault.FEEDBACK_TIMEOUT), 0,
                                         True, 1, 250, cst.next()), node))
    msgs.append(E(codec.Setpoint(0.5, 0.0), node))
    expect = {"raw": len(msgs), "encoder": 51, "command": 50, "controller_status": 4,
              "emulator_status": 1, "emulator_faults": 2, "control": 1, "setpoint": 1}
    return msgs, expect


def test_record_scripted_run_over_the_bus(tmp_path: Path, transport: Transport) -> None:
    ch = transport.channel
    cfg_file = tmp_path / "controller.yaml"
    cfg_file.write_text(CONTROLLER_YAML)
    node = 2
    out = tmp_path / "run.mcap"
    rx_bus, source = open_source(transport.kind, ch, "software")
    rec = Recorder(out, source=source, interface=transport.kind, channel=ch,
                   configs=[load_config_file(cfg_file)], meta={"operator": "ci", "run": "7"},
                   chunk_size=2048)
    result_box: list = []
    th = threading.Thread(target=lambda: result_box.append(rec.run()))
    th.start()
    assert rec.ready.wait(5)
    msgs, expect = _script(node)
    with transport.bus(receive_own_messages=False) as tx:
        for m in msgs:
            tx.send(m)
            time.sleep(0.0002)
    # the recorder has written every frame once its count reaches what was sent
    deadline = time.monotonic() + 10
    while rec.recorder.frames < len(msgs) and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.stop("test")
    th.join(10)
    rx_bus.shutdown()
    result = result_box[0]
    assert result.frames == len(msgs)
    assert result.drops == 0
    assert result.stop_reason == "test"

    # opens with the mcap library (seeking + streaming readers), every message valid
    n_valid = validate_all(out)
    with open(out, "rb") as f:
        streamed = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(
            log_time_order=False))
    assert n_valid == streamed > len(msgs)
    topics = read_all(out)
    assert len(topics["/can/raw"]) == expect["raw"]
    for suffix in ("encoder", "command", "controller_status", "emulator_status",
                   "emulator_faults", "control", "setpoint"):
        assert len(topics[f"/axis{node}/{suffix}"]) == expect[suffix], suffix

    # rejected frames carry their reason and stage
    rej = sorted((d["reason_name"], d["stage"]) for _, d in topics["/can/rejected"])
    assert rej == sorted([("REPEATED", "sequence"), ("BAD_CRC", "decode"),
                          ("EXTENDED_ID", "decode"), ("REMOTE_FRAME", "decode"),
                          ("ERROR_FRAME", "decode")])

    # derived fields use the --config law (alpha 0.8, m 0.2, U 2) and set-point 0.25
    law = laws.OtsmLaw(0.8, 0.2, 2.0)
    enc = topics[f"/axis{node}/encoder"]
    for _, d in enc[:50]:
        assert d["x1"] == pytest.approx(d["position"] - 0.25)
        assert d["s"] == pytest.approx(law.surface(d["x1"], d["x2"]))
    assert all("period_us" in d for _, d in enc[1:])
    enc_t = {d["counter"]: t for t, d in enc[:50]}  # last 16 counters: latest wins
    cmds = topics[f"/axis{node}/command"]
    for t, d in cmds[-16:]:
        assert d["latency_us"] == pytest.approx((t - enc_t[d["answers"]]) / 1000.0)
        assert d["latency_us"] >= 0
    # enums as names next to their values
    st = [d["state_name"] for _, d in topics[f"/axis{node}/controller_status"]]
    assert st == ["INIT", "READY", "ACTIVE", "FAULT"]

    # foxglove.Log: state changes and the fault
    logs = [d["message"] for _, d in topics["/log"]]
    assert any("INIT -> READY" in m for m in logs)
    assert any("READY -> ACTIVE" in m for m in logs)
    assert any("fault: FEEDBACK_TIMEOUT" in m for m in logs)
    assert any("fault DROP count 3 (+3)" in m for m in logs)
    assert any("set-point position 0.5" in m for m in logs)
    levels = {d["level"] for _, d in topics["/log"]}
    assert {2, 4} <= levels

    # metadata: config, versions, host, interface, user keys, end record
    md = TraceReader(out)
    md.scan()
    meta = md.metadata
    assert meta["recording"]["interface"] == transport.kind
    assert meta["recording"]["channel"] == ch
    assert {"otsm-rt", "python-can", "mcap"} <= set(meta["versions"])
    assert meta["host"]["hostname"]
    assert meta["config/0"]["kind"] == "controller"
    assert meta["config/0"]["yaml"] == CONTROLLER_YAML
    assert json.loads(meta["config/0"]["resolved_json"])["law"]["alpha"] == 0.8
    assert meta["user"] == {"operator": "ci", "run": "7"}
    assert meta["recording_end"]["frames"] == str(len(msgs))
    assert meta["recording_end"]["dropped_queue"] == "0"

    # the report counts the same frames for the same reasons
    rep = report_dict(out)
    assert rep["frames"]["total"] == len(msgs)
    assert rep["rejected_frames"] == {"BAD_CRC": 1, "ERROR_FRAME": 1, "EXTENDED_ID": 1,
                                      "REMOTE_FRAME": 1, "REPEATED": 1}
    assert rep["reaction_latency_us"]["count"] == 50
    ax = rep["axes"][str(node)]
    assert ax["controller_reported"]["last_status"]["state"] == "FAULT"
    assert ax["emulator_reported"]["faults_injected"] == {"DROP": 3}
    assert rep["file"]["complete"] and not rep["file"]["truncated"]


def test_cli_record_over_the_bus_in_thread(tmp_path: Path, transport: Transport) -> None:
    """The CLI path (bus opened by otsm_rt.bus.open_bus), stopping at --duration."""
    ch = transport.channel
    out = tmp_path / "cli.mcap"
    rc: list[int] = []
    th = threading.Thread(target=lambda: rc.append(trace.main(
        ["record", "--interface", transport.kind, "--channel", ch, "--out", str(out),
         "--duration", "3", "--meta", "k=v"])))
    th.start()
    deadline = time.monotonic() + 5
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)  # the file exists once the bus is open; give the rx thread its start
    enc = AliveCounter()
    with transport.bus() as tx:
        for k in range(20):
            tx.send(codec.encode(codec.Encoder(0.001 * k, 0.0, 0, enc.next()), 0))
    th.join(10)
    assert rc == [0]
    topics = read_all(out)
    assert len(topics["/axis0/encoder"]) == 20
    assert validate_all(out) > 20


def test_record_rejects_bad_config_and_meta(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("axis: {node_id: 0}\nmass: 0.1\nforce_bound: 1.0\nlaw: {alpha: -1}\n")
    rc = trace.main(["record", "--self-test-rate", "100", "--out", str(tmp_path / "x.mcap"),
                     "--config", str(bad), "--duration", "0.1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "alpha" in err
    rc = trace.main(["record", "--self-test-rate", "100", "--out", str(tmp_path / "x.mcap"),
                     "--meta", "novalue", "--duration", "0.1"])
    assert rc == 2
    assert "key=value" in capsys.readouterr().err
    assert trace.main(["record", "--self-test-rate", "100", "--out",
                       str(tmp_path / "no" / "dir" / "x.mcap"), "--duration", "0.1"]) == 2
    assert "cannot create" in capsys.readouterr().err


# ------------------------------------------------------------------------- report: known values


def _known_trace(path: Path) -> dict[str, object]:
    """1003 encoder periods of 1 ms, periods 500-501 lost; the 1001 commands answer with the
    latencies 0..1000 us in random order; a repeated Encoder frame 100 us after period 700;
    2 bad-CRC frames and one timed safe command at the end."""
    rnd = random.Random(4)
    lat = list(range(1001))
    rnd.shuffle(lat)
    enc, cmd = AliveCounter(), AliveCounter()
    frames: list[tuple[int, can.Message]] = []
    li = iter(lat)
    last_c = 0
    for k in range(1003):
        c = enc.next()
        if k in (500, 501):
            continue  # lost on the way: those two counters never arrive
        t = T0_NS + k * 1_000_000
        frames.append((t, codec.encode(codec.Encoder(0.0, 0.0, 0, c), 0)))
        frames.append((t + next(li) * 1000,
                       codec.encode(codec.ForceCommand(1.0, c, False, False, cmd.next()), 0)))
        if k == 700:  # a sender repeating a frame: dropped by receivers, the answer is to k
            frames.append((t + 100_000, codec.encode(codec.Encoder(0.0, 0.0, 0, c), 0)))
        last_c = c
    t_end = T0_NS + 1003 * 1_000_000 + 5_000_000
    frames.append((t_end, codec.encode(codec.ForceCommand(0.0, last_c, True, False,
                                                          cmd.next()), 0)))
    for j in range(2):
        m = codec.encode(codec.Encoder(0.0, 0.0, 0, 3), 0)
        m.data[5] ^= 0x01
        frames.append((t_end + (j + 1) * 1_000_000, m))
    frames.sort(key=lambda p: p[0])
    write_trace(path, frames)
    return {"frames": len(frames)}


def test_report_known_latencies_and_periods(tmp_path: Path) -> None:
    p = tmp_path / "known.mcap"
    info = _known_trace(p)
    rep = report_dict(p)
    lat = rep["reaction_latency_us"]
    # linear-interpolation percentiles of 0..1000 fall on integers: rank = q/100 * 1000
    assert (lat["p50"], lat["p90"], lat["p99"], lat["p999"], lat["max"], lat["count"]) == (
        500.0, 900.0, 990.0, 999.0, 1000.0, 1001)
    assert lat["min"] == 0.0
    per = rep["encoder_period_us"]
    # 1002 Encoder frames on the bus (the repeat included): 1001 inter-arrival times
    assert per["count"] == 1001 and per["p50"] == 1000.0 and per["max"] == 3000.0
    assert per["min"] == pytest.approx(100.0)
    assert rep["missed_periods"] == 2
    assert rep["encoder_gaps"] == {"timing_gaps": 1, "counter_gaps": 1, "lost_by_counter": 2,
                                   "repeated": 1}
    assert rep["commands"]["repeated_answer"] == 1  # the timed safe command is not a reaction
    assert rep["commands"]["safe"] == 1 and rep["commands"]["paired"] == 1001
    assert rep["rejected_frames"] == {"BAD_CRC": 2, "REPEATED": 1}
    assert rep["frames"]["total"] == info["frames"]
    assert rep["frames"]["by_type"] == {"command": 1002, "encoder": 1002}
    assert rep["frames"]["lost_by_sequence"] == 2
    b = rep["bus_load"]
    # every frame is standard, 8 data bytes: 111 bits before stuffing, at most 24 stuff bits
    assert 111 <= b["mean_bits_per_frame"] <= 135
    assert b["percent"] == pytest.approx(b["bits"] / b["duration_s"] / 1e6 * 100, rel=1e-3)
    # the recorder's live latency field agrees (the repeat did not move the pairing)
    live = [d["latency_us"] for _, d in read_all(p)["/axis0/command"] if "latency_us" in d]
    assert sorted(live) == [float(x) for x in range(1001)]
    # --json prints the same dict
    out = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "report", str(p), "--json"],
                         capture_output=True, text=True, check=True)
    j = json.loads(out.stdout)
    assert j["reaction_latency_us"] == lat
    for key in ("reaction_latency_us", "encoder_period_us", "missed_periods", "rejected_frames",
                "bus_load", "frames"):
        assert key in j


def test_report_text_and_plots(tmp_path: Path, capsys) -> None:
    p = tmp_path / "loop.mcap"
    write_trace(p, closed_loop(0.5))
    assert trace.main(["report", str(p), "--plot", str(tmp_path / "plots")]) == 0
    text = capsys.readouterr().out
    assert "reaction latency [us]" in text and "bus load" in text
    for name in ("latency_hist.png", "period_hist.png", "latency_time.png"):
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000


# ------------------------------------------------------------------------- killed recorders


def _recorder_proc(out: Path, *extra: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        [sys.executable, "-m", "otsm_tools.trace", "record", "--out", str(out),
         "--self-test-rate", "4000", "--chunk-kib", "32", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def _wait_size(proc: subprocess.Popen, out: Path, size: int, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        if out.exists() and out.stat().st_size >= size:
            return
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"recorder did not write {size} bytes in {timeout} s")


def test_sigkill_leaves_a_readable_file_up_to_the_last_chunk(tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    proc = _recorder_proc(out)
    try:
        _wait_size(proc, out, 120_000)  # a few complete compressed chunks
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    reader = TraceReader(out, warn=lambda s: None)
    raw = sum(1 for _ in reader.messages(("/can/raw",)))
    st = reader.status
    assert not st.complete and st.truncated and st.chunks >= 2
    assert raw > 0
    # the mcap library's streaming reader agrees up to the point where it hits the cut
    n_lib = 0
    with open(out, "rb") as f:
        try:
            for _s, ch, _m in NonSeekingReader(f, validate_crcs=True).iter_messages(
                    log_time_order=False):
                n_lib += ch.topic == "/can/raw"
        except Exception:  # noqa: BLE001 - the cut surfaces as EndOfFile / a zstd error
            pass
    assert n_lib == raw
    # report reads it, every complete chunk's frames are there and contiguous
    warnings: list[str] = []
    rep = report_dict(out, warn=warnings.append)
    assert rep["file"]["truncated"] and warnings and str(out) in warnings[0]
    assert rep["frames"]["total"] == raw
    assert rep["reaction_latency_us"]["count"] > 100
    assert rep["encoder_gaps"]["lost_by_counter"] == 0
    assert rep["rejected_frames"] == {}
    # and the CLI says so without a traceback
    r = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "info", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0 and "TRUNCATED" in r.stdout and "Traceback" not in r.stderr


def test_sigterm_finishes_the_file(tmp_path: Path) -> None:
    out = tmp_path / "term.mcap"
    proc = _recorder_proc(out, "--json")
    try:
        _wait_size(proc, out, 40_000)
    finally:
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr.decode()
    res = json.loads(stdout)
    assert res["drops"] == 0 and res["stop_reason"] == "SIGTERM"
    reader = TraceReader(out)
    raw = sum(1 for _ in reader.messages(("/can/raw",)))
    assert reader.status.complete and reader.status.footer and not reader.status.truncated
    assert raw == res["frames"]
    assert reader.metadata["recording_end"]["stop_reason"] == "SIGTERM"
    # the summary section is there: the seeking reader gets counts without reading the data
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    raw_id = next(c.id for c in summary.channels.values() if c.topic == "/can/raw")
    assert summary.statistics.channel_message_counts[raw_id] == raw
    assert "dropped 0" in stderr.decode()


# ------------------------------------------------------------------------- bad files


def test_not_mcap_missing_and_empty_files_give_clear_errors(tmp_path: Path, capsys) -> None:
    txt = tmp_path / "notes.mcap"
    txt.write_text("this is not an MCAP file\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    missing = tmp_path / "missing.mcap"
    for p, what in ((txt, "not an MCAP file"), (empty, "not an MCAP file"),
                    (missing, "no such file")):
        for cmd in (["report", str(p)], ["info", str(p)], ["plot", str(p), "--out",
                                                             str(tmp_path / "o")],
                    ["export", str(p), "--format", "csv"]):
            assert trace.main(cmd) == 2, cmd
            err = capsys.readouterr().err
            assert str(p) in err and what in err, (cmd, err)
            assert "Traceback" not in err
    assert trace.main(["report", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err


def _chunk_ends(path: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of each chunk, via the mcap library's StreamReader."""
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    out = []
    with open(path, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                n = sum(isinstance(r, Message) for r in breakup_chunk(rec))
                out.append((f.tell(), n))
    return out


def test_truncated_file_is_read_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_trace(full, closed_loop(0.3), chunk_size=4096)
    data = full.read_bytes()
    ends = _chunk_ends(full)
    assert len(ends) > 5
    total = sum(n for _, n in ends)
    assert sum(1 for _ in TraceReader(full).messages()) == total
    rnd = random.Random(1)
    cuts = [ends[2][0], ends[2][0] + 1, ends[3][0] - 1, (ends[4][0] + ends[5][0]) // 2,
            len(data) - 10, 9 + 3] + [rnd.randrange(9, len(data)) for _ in range(10)]
    for cut in cuts:
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        warnings: list[str] = []
        reader = TraceReader(p, warn=warnings.append)
        got = sum(1 for _ in reader.messages())
        expected = sum(n for end, n in ends if end <= cut)
        assert got == expected, cut
        if cut < ends[-1][0] + 9:  # cut before DataEnd: truncated, and said so
            assert reader.status.truncated and warnings and str(p) in warnings[0]
        # report and info still work on it
        assert report_dict(p, warn=lambda s: None)["file"]["truncated"] == \
            reader.status.truncated


def test_corrupt_chunk_stops_at_the_last_good_one(tmp_path: Path) -> None:
    full = tmp_path / "full.mcap"
    write_trace(full, closed_loop(0.2), chunk_size=4096, )
    data = bytearray(full.read_bytes())
    ends = _chunk_ends(full)
    # flip a byte inside the 4th chunk's compressed payload
    pos = (ends[2][0] + ends[3][0]) // 2
    data[pos] ^= 0xFF
    p = tmp_path / "corrupt.mcap"
    p.write_bytes(bytes(data))
    warnings: list[str] = []
    reader = TraceReader(p, warn=warnings.append)
    got = sum(1 for _ in reader.messages())
    # the 4th chunk may start after a message index of the 3rd: everything of chunks 1-3 is read
    assert got == sum(n for _, n in ends[:3])
    assert reader.status.truncated and "corrupt" in reader.status.detail


def test_large_file_progress_goes_to_stderr(tmp_path: Path, capsys) -> None:
    p = tmp_path / "loop.mcap"
    write_trace(p, closed_loop(0.2))
    assert trace.main(["info", str(p), "--progress"]) == 0
    err = capsys.readouterr().err
    assert "reading loop.mcap" in err and "100.0%" in err
    assert trace.main(["info", str(p)]) == 0  # not a TTY: silent
    assert "reading" not in capsys.readouterr().err


def test_derived_latency_matches_report(tmp_path: Path) -> None:
    """The recorder's live latency_us field and the offline report agree frame by frame."""
    p = tmp_path / "loop.mcap"
    write_trace(p, closed_loop(0.3, latency_s=0.00042))
    topics = read_all(p)
    live = [d["latency_us"] for _, d in topics["/axis0/command"]]
    rep = report_dict(p, keep_series=True)
    assert rep["_series"]["0"]["lat_us"].tolist() == pytest.approx(live)
    assert rep["reaction_latency_us"]["p50"] == pytest.approx(420.0)
    assert rep["encoder_period_us"]["max"] == pytest.approx(1000.0)
    assert topics["/axis0/command"][-1][1]["regime_name"] in {r.name for r in Regime}


def test_multiple_axes_get_their_own_channels(tmp_path: Path) -> None:
    p = tmp_path / "two.mcap"
    frames = closed_loop(0.1, node=0) + closed_loop(0.1, node=5, t0_ns=T0_NS + 100_000)
    frames.sort(key=lambda x: x[0])
    write_trace(p, frames)
    topics = read_all(p)
    assert len(topics["/axis0/encoder"]) == len(topics["/axis5/encoder"]) == 100
    rep = report_dict(p)
    assert set(rep["axes"]) == {"0", "5"}
    assert rep["reaction_latency_us"]["count"] == 200
    assert rep["axes"]["5"]["reaction_latency_us"]["p50"] == pytest.approx(300.0)
    assert rep["missed_periods"] == 0
    assert rep["duration_s"] == pytest.approx(0.1, abs=0.002)
    assert NS  # the helper constant is the one the test trace used


# ------------------------------------------------------------------------- committed fixtures

FIXTURES = Path(__file__).parent / "files" / "traces"


def test_committed_reference_trace_still_reads_and_reports(tmp_path: Path) -> None:
    """A trace written by otsm-trace 0.1 (scenario 'harmonic', 150 periods, one bad frame):
    later versions must keep reading it, its schemas must still validate it, and the report
    must agree with the latencies the recorder derived at the time."""
    p = FIXTURES / "reference_run.mcap"
    assert validate_all(p) > 450
    topics = read_all(p)
    rep = report_dict(p, keep_series=True)
    assert rep["file"]["complete"]
    assert rep["frames"]["total"] == len(topics["/can/raw"])
    assert rep["rejected_frames"] == {"BAD_CRC": 1}
    live = [d["latency_us"] for _, d in topics["/axis0/command"]]
    assert rep["_series"]["0"]["lat_us"].tolist() == pytest.approx(live)
    assert rep["scenario"]["name"] == "harmonic"
    md = TraceReader(p)
    md.scan()
    assert md.metadata["config/0"]["kind"] == "scenario"
    assert rep["axes"]["0"]["controller_reported"]["last_status"]["state"] == "FAULT"
    assert trace.main(["plot", str(p), "--out", str(tmp_path)]) == 0


def test_committed_truncated_trace(capsys) -> None:
    p = FIXTURES / "reference_run_truncated.mcap"
    full = read_all(FIXTURES / "reference_run.mcap")["/can/raw"]
    warnings: list[str] = []
    rep = report_dict(p, warn=warnings.append)
    assert rep["file"]["truncated"] and not rep["file"]["complete"]
    assert 0 < rep["frames"]["total"] < len(full)
    assert warnings and "truncated" in warnings[0] and str(p) in warnings[0]
    # the frames that are there are the first ones of the full trace, none missing
    got = [m.log_time for m in TraceReader(p, warn=lambda s: None).messages(("/can/raw",))]
    assert got == [t for t, _ in full[: len(got)]]
    assert trace.main(["report", str(p), "--json"]) == 0
    j = json.loads(capsys.readouterr().out)
    assert j["file"]["truncated"]


def test_committed_not_mcap_file(capsys) -> None:
    p = FIXTURES / "not_mcap.mcap"
    assert trace.main(["info", str(p)]) == 2
    err = capsys.readouterr().err
    assert f"{p}: not an MCAP file" in err

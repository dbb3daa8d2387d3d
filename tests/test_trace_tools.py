"""otsm-trace replay / info / export / plot, the bus-load model, and the SocketCAN recorder."""

from __future__ import annotations

import csv
import io
import json
import random
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from support.traces import NS, T0_NS, closed_loop, write_trace
from support.transport import VCAN_CHANNEL, virtual_channel

from otsm_rt import codec
from otsm_rt.codec import AliveCounter
from otsm_tools.trace import cli as trace
from otsm_tools.trace.busload import _crc15_bitwise, frame_bits, max_stuff_bits, nominal_bits
from otsm_tools.trace.replay import load_frames, parse_ids, replay
from otsm_tools.trace.report import report_dict

# ------------------------------------------------------------------------------- replay


def _paced_trace(path: Path) -> list[tuple[int, can.Message]]:
    """60 frames: 2 ms apart, a 300 ms pause after the 30th, two ids and an error frame."""
    enc, cmd = AliveCounter(), AliveCounter()
    frames = []
    t = T0_NS
    for k in range(30):
        c = enc.next()
        frames.append((t, codec.encode(codec.Encoder(0.01 * k, 0.0, 0, c), 0)))
        frames.append((t + 400_000, codec.encode(codec.ForceCommand(1.0, c, False, False,
                                                                    cmd.next()), 0)))
        t += 2_000_000
        if k == 14:
            t += 300_000_000
    frames.append((t, can.Message(arbitration_id=0x040, is_error_frame=True, dlc=8,
                                  data=bytes(8))))
    write_trace(path, frames)
    return frames


def _collect(rx: can.BusABC, n: int, timeout: float = 20.0) -> list[can.Message]:
    got: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        m = rx.recv(0.1)
        if m is not None:
            got.append(m)
    return got


def test_replay_reproduces_sequence_and_relative_timing_on_virtual(tmp_path: Path) -> None:
    p = tmp_path / "paced.mcap"
    orig = _paced_trace(p)
    sendable = [(t, m) for t, m in orig if not m.is_error_frame]
    frames = load_frames(p)
    assert len(frames) == len(sendable) and frames.skipped_error == 1
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as tx, \
            can.Bus(interface="virtual", channel=ch) as rx:
        res = replay(frames, tx, speed=1.0)
        got = _collect(rx, len(sendable))
    assert res.sent == len(sendable) and res.failed == 0
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
        [(m.arbitration_id, bytes(m.data)) for _, m in sendable]
    t_orig = np.array([t for t, _ in sendable], dtype=np.int64)
    t_orig = (t_orig - t_orig[0]) / NS
    t_got = np.array([m.timestamp for m in got]) - res.start_unix_s
    # absolute deadlines: no frame is sent before its deadline (1 ms slack for relating the
    # monotonic deadlines to the virtual bus' wall-clock stamps), the 300 ms pause is there
    assert np.all(t_got >= t_orig - 0.001)
    pause = np.argmax(np.diff(t_orig))
    assert t_got[pause + 1] >= t_orig[pause] + 0.3 - 0.001  # (late sends may shorten gaps)
    # generous upper bound (noisy host): the whole replay is not stretched by seconds
    assert t_got[-1] <= t_orig[-1] + 5.0
    assert res.lateness_us["count"] == len(sendable)


def test_replay_speed_and_id_filter(tmp_path: Path) -> None:
    p = tmp_path / "paced.mcap"
    orig = _paced_trace(p)
    enc_id = codec.frame_id(0, codec.MsgType.ENCODER)
    frames = load_frames(p, parse_ids(f"0x{enc_id:03X}"))
    assert len(frames) == 30 and frames.skipped_ids == 30
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as tx, \
            can.Bus(interface="virtual", channel=ch) as rx:
        res = replay(frames, tx, speed=4.0)
        got = _collect(rx, 30)
    assert [m.arbitration_id for m in got] == [enc_id] * 30
    span_orig = (orig[-3][0] - orig[0][0]) / NS  # first to last Encoder frame
    assert got[-1].timestamp - res.start_unix_s >= span_orig / 4.0 - 0.001  # never faster
    with pytest.raises(ValueError, match="--ids"):
        parse_ids("0x12,zz")


def test_replay_cli_on_virtual_bus(tmp_path: Path, capsys) -> None:
    p = tmp_path / "paced.mcap"
    _paced_trace(p)
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        rc = trace.main(["replay", str(p), "--interface", "virtual", "--channel", ch,
                         "--speed", "10", "--json"])
        got = _collect(rx, 60, timeout=5)
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sent"] == 60 == len(got) and out["skipped_error"] == 1
    assert trace.main(["replay", str(p), "--interface", "virtual", "--channel", ch,
                       "--speed", "0"]) == 2


# ------------------------------------------------------------------------------- info / export


def test_info_lists_channels_counts_and_metadata(tmp_path: Path, capsys) -> None:
    p = tmp_path / "loop.mcap"
    write_trace(p, closed_loop(0.25))
    info = trace.info_dict(p)
    counts = {c["topic"]: c["count"] for c in info["channels"]}
    assert counts["/can/raw"] == 750 and counts["/axis0/encoder"] == 250
    assert counts["/axis0/command"] == 250 and counts["/axis0/emulator_debug"] == 250
    enc = next(c for c in info["channels"] if c["topic"] == "/axis0/encoder")
    assert enc["rate_hz"] == pytest.approx(1000.0, rel=1e-3)
    assert info["duration_s"] == pytest.approx(0.2493, abs=1e-3)
    assert info["complete"] and info["footer"]
    assert trace.main(["info", str(p)]) == 0
    text = capsys.readouterr().out
    assert "/axis0/encoder" in text and "otsm.Encoder" in text
    assert trace.main(["info", str(p), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == info["messages"]


def test_candump_line_format() -> None:
    m = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes.fromhex("DEADBEEF"))
    assert trace.candump_line(1699999999_123456_789, "vcan0", m) == \
        "(1699999999.123456) vcan0 123#DEADBEEF"
    ext = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"\x01")
    assert trace.candump_line(5 * NS, "can1", ext) == "(5.000000) can1 01ABCDEF#01"
    rtr = can.Message(arbitration_id=0x022, is_extended_id=False, is_remote_frame=True, dlc=8)
    assert trace.candump_line(0, "c", rtr).endswith(" 022#R8")
    err = can.Message(arbitration_id=0x004, is_error_frame=True, dlc=8, data=bytes(8))
    assert trace.candump_line(0, "c", err).endswith(" 20000004#0000000000000000")


def test_export_candump_and_csv(tmp_path: Path, capsys) -> None:
    p = tmp_path / "loop.mcap"
    frames = closed_loop(0.05)
    bad = codec.encode(codec.Encoder(0.0, 0.0, 0, 1), 0)
    bad.data[0] ^= 1
    frames.append((frames[-1][0] + 1000, bad))
    write_trace(p, frames)
    out = tmp_path / "x.log"
    assert trace.main(["export", str(p), "--format", "candump", "--out", str(out),
                       "--channel-name", "vcan0"]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == len(frames)
    pat = re.compile(r"^\((\d+)\.(\d{6})\) vcan0 ([0-9A-F]{3})#([0-9A-F]{16})$")
    for line, (t, m) in zip(lines, frames, strict=True):
        g = pat.match(line)
        assert g, line
        assert int(g[1]) * 1_000_000 + int(g[2]) == t // 1000
        assert int(g[3], 16) == m.arbitration_id and bytes.fromhex(g[4]) == bytes(m.data)
    # python-can reads our candump log back (its ASC/log reader for can-utils files)
    back = list(can.LogReader(str(out)))
    assert len(back) == len(frames) and bytes(back[5].data) == bytes(frames[5][1].data)
    # csv of raw frames with the gate's verdict
    csv_out = tmp_path / "raw.csv"
    assert trace.main(["export", str(p), "--format", "csv-verdict", "--out", str(csv_out)]) == 0
    rows = list(csv.DictReader(csv_out.open()))
    assert len(rows) == len(frames)
    assert rows[-1]["verdict"] == "BAD_CRC" and rows[0]["verdict"] == "ok"
    assert rows[0]["type"] == "Encoder"
    # csv of one decoded topic: its fields as columns
    assert trace.main(["export", str(p), "--format", "csv-verdict", "--topic", "/axis0/encoder"]) == 0
    enc_rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert len(enc_rows) == 50
    assert {"time_s", "position", "velocity", "x1", "x2", "s", "counter"} <= set(enc_rows[0])
    assert trace.main(["export", str(p), "--format", "csv-verdict", "--topic", "/nope"]) == 2
    assert "no messages on topic" in capsys.readouterr().err


# ------------------------------------------------------------------------------- plot


def test_paper_plots_from_a_run(tmp_path: Path) -> None:
    from otsm_tools.trace.record import load_config_file

    cfg = tmp_path / "controller.yaml"
    cfg.write_text("axis: {node_id: 0}\nmass: 0.1\nforce_bound: 1.0\nlaw: {kind: otsm, "
                   "alpha: 0.6}\nperiod_us: 1000\n")
    p = tmp_path / "loop.mcap"
    write_trace(p, closed_loop(1.0), configs=[load_config_file(cfg)])
    out = tmp_path / "fig"
    assert trace.main(["plot", str(p), "--out", str(out)]) == 0
    for name in ("phase_portrait.png", "time_series.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert trace.main(["plot", str(p), "--out", str(out), "--alpha", "0.5", "--zoom",
                       "0.01"]) == 0


def test_plot_without_encoder_frames_is_a_clear_error(tmp_path: Path, capsys) -> None:
    p = tmp_path / "empty.mcap"
    write_trace(p, [(T0_NS, codec.encode(codec.Setpoint(0.0), 0))])
    assert trace.main(["plot", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "no Encoder frames" in capsys.readouterr().err


# ------------------------------------------------------------------------------- bus load


def _reference_bits(aid: int, ext: bool, rtr: bool, dlc: int, data: bytes) -> int:
    """Bit-by-bit serialisation, CRC-15 and stuffing, written straight from ISO 11898-1."""
    bits: list[int] = [0]

    def put(v: int, w: int) -> None:
        bits.extend((v >> k) & 1 for k in range(w - 1, -1, -1))

    if ext:
        put(aid >> 18, 11)
        bits += [1, 1]
        put(aid & 0x3FFFF, 18)
        bits += [int(rtr), 0, 0]
    else:
        put(aid, 11)
        bits += [int(rtr), 0, 0]
    put(dlc, 4)
    if not rtr:
        for b in data[: min(dlc, 8)]:
            put(b, 8)
    put(_crc15_bitwise(bits), 15)
    stuffed = []
    run, last = 0, None
    for b in bits:
        stuffed.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            stuffed.append(1 - b)
            last, run = 1 - b, 1
    return len(stuffed) + 13


def test_frame_bits_match_a_straight_reference_model() -> None:
    rnd = random.Random(7)
    rows = []
    for _ in range(2000):
        ext = rnd.random() < 0.3
        rtr = rnd.random() < 0.1
        dlc = rnd.randint(0, 8)
        data = bytes(rnd.choice([0x00, 0xFF, 0x0F, rnd.getrandbits(8)]) for _ in range(8))
        rows.append((rnd.getrandbits(29 if ext else 11), ext, rtr, dlc, data))
    got = frame_bits(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                     np.array([r[2] for r in rows]), np.array([r[3] for r in rows]),
                     np.frombuffer(b"".join(r[4] for r in rows), dtype=np.uint8))
    want = [_reference_bits(*r) for r in rows]
    assert got.tolist() == want
    for (_aid, ext, rtr, dlc, _), b in zip(rows, got, strict=True):
        nom = nominal_bits(ext, rtr, dlc)
        assert nom <= b <= nom + max_stuff_bits(ext, rtr, dlc)


def test_crc15_known_value() -> None:
    # CRC-15/CAN check value: the bits of ASCII "123456789"
    bits = [(b >> k) & 1 for b in b"123456789" for k in range(7, -1, -1)]
    assert _crc15_bitwise(bits) == 0x059E


def test_bus_load_of_a_known_rate(tmp_path: Path) -> None:
    """1000 identical frames in 1 s at 500 kbit/s: load = bits/frame * 1000 / 500k."""
    m = codec.encode(codec.Encoder(0.5, 0.25, 0, 0), 0)
    frames = [(T0_NS + k * 1_000_000, m) for k in range(1001)]
    p = tmp_path / "load.mcap"
    write_trace(p, frames)
    rep = report_dict(p, bitrate=500_000)
    b = rep["bus_load"]
    per = _reference_bits(m.arbitration_id, False, False, 8, bytes(m.data))
    assert b["mean_bits_per_frame"] == pytest.approx(per)
    assert b["percent"] == pytest.approx(per * 1001 / (1.0 + per / 500_000) / 500_000 * 100,
                                         rel=1e-3)
    assert b["bitrate"] == 500_000


# ------------------------------------------------------------------------------- SocketCAN


@pytest.mark.vcan
def test_socketcan_recorder_kernel_timestamps_and_drop_counter(tmp_path: Path) -> None:
    """On vcan0: exact counts, kernel (SO_TIMESTAMPNS) stamps, SO_RXQ_OVFL counter at 0."""
    from otsm_tools.trace.record import Recorder, SocketcanSource, open_source

    bus, source = open_source("socketcan", VCAN_CHANNEL, "software")
    assert isinstance(source, SocketcanSource) and source.drop_counter
    out = tmp_path / "vcan.mcap"
    rec = Recorder(out, source=source, interface="socketcan", channel=VCAN_CHANNEL)
    box: list = []
    th = threading.Thread(target=lambda: box.append(rec.run()))
    th.start()
    assert rec.ready.wait(5)
    time.sleep(0.1)
    enc, cmd = AliveCounter(), AliveCounter()
    sent = []
    with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as tx:
        t_before = time.time()
        for k in range(500):
            c = enc.next()
            for m in (codec.encode(codec.Encoder(0.001 * k, 0.0, 0, c), 0),
                      codec.encode(codec.ForceCommand(1.0, c, False, False, cmd.next()), 0)):
                tx.send(m)
                sent.append(m)
            if k % 50 == 0:
                time.sleep(0.001)
        t_after = time.time()
    deadline = time.monotonic() + 10
    while rec.recorder.frames < len(sent) and time.monotonic() < deadline:
        time.sleep(0.01)
    rec.stop("test")
    th.join(10)
    bus.shutdown()
    res = box[0]
    assert res.frames == len(sent) and res.drops == 0 and res.kernel_drops_counted
    rep = report_dict(out)
    assert rep["frames"]["total"] == len(sent) and rep["rejected_frames"] == {}
    assert rep["reaction_latency_us"]["count"] == 500
    from otsm_tools.trace.mcap_io import TraceReader

    times = [m.log_time for m in TraceReader(out).messages(("/can/raw",))]
    assert times == sorted(times)
    assert t_before - 0.01 <= times[0] / NS and times[-1] / NS <= t_after + 0.01
    assert socket.AF_CAN  # the kernel path was exercised


@pytest.mark.vcan
def test_replay_over_vcan(tmp_path: Path) -> None:
    p = tmp_path / "paced.mcap"
    _paced_trace(p)
    with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as rx:
        r = subprocess.run([sys.executable, "-m", "otsm_tools.trace", "replay", str(p),
                            "--interface", "socketcan", "--channel", VCAN_CHANNEL,
                            "--speed", "5", "--json"], capture_output=True, text=True,
                           timeout=60)
        got = _collect(rx, 60, timeout=5)
    assert r.returncode == 0, r.stderr
    assert len(got) == 60


# ------------------------------------------------------------------------------- gate, configs


def test_gate_judges_like_the_codec_and_the_validator() -> None:
    """Random frames: the gate's decode verdict is the codec's, its sequence verdict the
    RxValidator's (what the controller would count)."""
    from otsm_rt.validate import RxValidator
    from otsm_tools.trace.frames import Gate

    rnd = random.Random(11)
    gate = Gate()
    ref: dict[int, RxValidator] = {}
    good = [codec.encode(codec.Encoder(0.0, 0.0, 0, c), 1) for c in range(16)]
    for _ in range(5000):
        r = rnd.random()
        if r < 0.5:
            m = good[rnd.randrange(16)]  # valid frames with random counters: sequence verdicts
            m = can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, dlc=8,
                            data=bytes(m.data))
        else:
            ext = rnd.random() < 0.1
            m = can.Message(arbitration_id=rnd.getrandbits(29 if ext else 11),
                            is_extended_id=ext, is_remote_frame=rnd.random() < 0.05,
                            is_error_frame=rnd.random() < 0.05, dlc=rnd.choice([8, 8, 8, 3]),
                            data=bytes(rnd.getrandbits(8) for _ in range(8)), check=False)
        frame, reason, _detail, stage = gate.judge(m)
        try:
            dec = codec.decode(m)
            dec_reason = None
        except codec.DecodeError as exc:
            dec, dec_reason = None, exc.reason
        if dec_reason is not None:
            assert (frame, reason, stage) == (None, dec_reason, "decode")
            continue
        assert frame == dec
        node = m.arbitration_id >> 5
        v = ref.setdefault(node, RxValidator(node, tuple(codec.MsgType)))
        accepted = v.check(m) is not None
        assert (reason is None) == accepted
        if not accepted:
            assert reason == v.last_reason and stage == "sequence"


def test_scenario_config_sets_the_derived_law_and_metadata(tmp_path: Path) -> None:
    from otsm_rt.config import scenario_path
    from otsm_rt.laws import OtsmLaw
    from otsm_tools.trace.mcap_io import TraceReader
    from otsm_tools.trace.record import (
        RecordConfigError,
        load_config_file,
        models_from_configs,
    )

    lc = load_config_file(scenario_path("twisting_alpha03"))
    assert lc.kind == "scenario"
    model = models_from_configs([lc])[0]
    assert model.law.alpha == pytest.approx(0.3)
    p = tmp_path / "s.mcap"
    write_trace(p, closed_loop(0.05), configs=[lc])
    enc = [json.loads(m.data) for m in TraceReader(p).messages(("/axis0/encoder",))]
    d = enc[10]
    assert d["s"] == pytest.approx(OtsmLaw(0.3, 0.1, 1.0).surface(d["x1"], d["x2"]))
    bad = tmp_path / "bad.yaml"
    bad.write_text("law: {kind: otsm, alpha: 0}\n")
    with pytest.raises(RecordConfigError, match=str(bad)):
        load_config_file(bad)


def test_write_error_mid_run_stops_cleanly_and_keeps_the_chunks(tmp_path: Path) -> None:
    from otsm_tools.trace.mcap_io import TraceReader
    from otsm_tools.trace.record import Recorder, SelfTestSource

    out = tmp_path / "full-disk.mcap"
    rec = Recorder(out, source=SelfTestSource(50_000, count=20_000), chunk_size=4096)
    real = rec.writer.write
    calls = [0]

    def failing(cid: int, t: int, data: bytes) -> None:
        calls[0] += 1
        if calls[0] > 3000:
            raise OSError(28, "No space left on device")
        real(cid, t, data)

    rec.writer.write = failing  # type: ignore[method-assign]
    res = rec.run()
    assert "No space left on device" in res.error and str(out) in res.error
    assert res.stop_reason == "write error"
    reader = TraceReader(out, warn=lambda s: None)
    n = sum(1 for _ in reader.messages())
    assert 0 < n <= 3000 and reader.status.truncated


@pytest.mark.vcan
def test_hardware_timestamps_fall_back_to_software_on_vcan(tmp_path: Path) -> None:
    from otsm_tools.trace.record import open_source

    bus, source = open_source("socketcan", VCAN_CHANNEL, "hardware")
    try:
        with can.Bus(interface="socketcan", channel=VCAN_CHANNEL) as tx:
            t0 = time.time_ns()
            for c in range(10):
                tx.send(codec.encode(codec.Encoder(0.0, 0.0, 0, c), 0))
            got = [source.recv(1.0) for _ in range(10)]
    finally:
        bus.shutdown()
    assert all(g is not None for g in got)
    assert source.hw_stamps == 0 and source.sw_stamps == 10  # vcan has no hardware clock
    assert all(t0 - 10_000_000 <= g[0] <= time.time_ns() for g in got)
    assert [g[1].data[1] & 0x0F for g in got] == list(range(10))

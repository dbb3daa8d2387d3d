"""benchmarks/bench_floor.py without a bus: the echoes' frames, the C echo, the gateway rule, the
pairing and the percentiles. Nothing here is timed; the figures come from the benchmark itself."""

from __future__ import annotations

import contextlib
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from otsm_rt import codec, e2e
from otsm_rt.codec import Encoder, ForceCommand, MsgType
from otsm_rt.validate import RxValidator

ROOT = Path(__file__).resolve().parent.parent
CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame: id, len, pad/res0/len8_dlc, data
IO_TIMEOUT_S = 30.0  # liveness guard for a socketpair read, not a performance limit


sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_floor as floor  # noqa: E402  (a script, not a package: benchmarks/ on the path)


def _encoder_frame(counter: int, position: float = 0.25, node: int = 0) -> bytes:
    from can.interfaces.socketcan.socketcan import build_can_frame

    return build_can_frame(codec.encode(Encoder(position=position, velocity=-0.5, counter=counter),
                                        node))


def _message(raw: bytes) -> can.Message:
    can_id, length, data = CAN_FRAME.unpack(raw)
    return can.Message(arbitration_id=can_id, is_extended_id=False, dlc=length, data=data)


@pytest.mark.parametrize("node", [0, 5, 63])
def test_echo_table_is_the_codecs_force_command_for_every_counter(node):
    table = floor.echo_table(node)
    assert len(table) == floor.TABLE_LEN * floor.CAN_MTU
    for c in range(16):
        for a in range(16):
            i = floor.table_index(c, a) * floor.CAN_MTU
            can_id, length, data = CAN_FRAME.unpack(table[i:i + floor.CAN_MTU])
            want = codec.encode(ForceCommand(force=0.0, answers=a, safe=False, fault=False,
                                             counter=c), node)
            assert can_id == want.arbitration_id == codec.frame_id(node, MsgType.FORCE_COMMAND)
            assert length == 8
            assert data == bytes(want.data)


def _check_answers(send, recv) -> None:
    """40 Encoder frames (counters from 7, wrapping): each answer is the codec's ForceCommand
    answering that counter, its own alive counter 0, 1, 2, ..., and the plant's gate takes all."""
    gate = RxValidator(0, [MsgType.FORCE_COMMAND])
    for k in range(40):
        enc = (7 + k) % 16
        send(_encoder_frame(enc, position=0.01 * k))
        msg = _message(recv())
        want = codec.encode(ForceCommand(force=0.0, answers=enc, counter=k % 16), 0)
        assert msg.arbitration_id == want.arbitration_id
        assert bytes(msg.data) == bytes(want.data)
        assert gate.check(msg) is not None, gate.last_detail
    assert gate.total_rejected == 0


def test_python_echo_answers_with_the_precomputed_frames():
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ours.settimeout(IO_TIMEOUT_S)
    th = threading.Thread(target=floor.py_echo, args=(theirs, floor.echo_table(0)), daemon=True)
    th.start()
    try:
        _check_answers(ours.send, lambda: ours.recv(64))
    finally:
        ours.shutdown(socket.SHUT_WR)  # end of input: py_echo returns
        th.join(IO_TIMEOUT_S)
        ours.close()
        theirs.close()
    assert not th.is_alive()


@contextlib.contextmanager
def _c_echo(tmp_path: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, socket.socket]]:
    """floor_echo.c compiled warning-free (-Wall -Wextra -Werror) and started on a socketpair
    (--fd) with the codec's table: it, ready, and our end; at the end, end of input must make
    it exit 0."""
    exe = tmp_path / "floor_echo"
    cc = subprocess.run(["cc", "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(exe),
                         str(floor.C_SOURCE)], capture_output=True, text=True, check=False)
    assert cc.returncode == 0, cc.stderr
    table = tmp_path / "frames.bin"
    table.write_bytes(floor.echo_table(0))
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    ours.settimeout(IO_TIMEOUT_S)
    proc = subprocess.Popen([str(exe), "--table", str(table), "--fd", str(theirs.fileno()),
                             *extra], pass_fds=(theirs.fileno(),), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    theirs.close()
    try:
        assert proc.stdout.readline().strip() == "ready"
        yield proc, ours
        ours.shutdown(socket.SHUT_WR)
        assert proc.wait(IO_TIMEOUT_S) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ours.close()


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_echo_compiles_warning_free_and_answers_with_the_table(tmp_path):
    with _c_echo(tmp_path) as (_proc, ours):
        _check_answers(ours.send, lambda: ours.recv(64))


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_echo_shaped_like_the_controller_answers_only_the_newest_of_a_queue(tmp_path):
    """--shape controller: poll, one recvmmsg drain, clock reads, write: each answer is the
    table's, and of frames queued together only the newest is answered (as the controller)."""
    with _c_echo(tmp_path, "--shape", "controller") as (proc, ours):
        _check_answers(ours.send, lambda: ours.recv(64))
        proc.send_signal(signal.SIGSTOP)  # the next frames queue up
        for enc in (3, 4, 5):
            ours.send(_encoder_frame(enc))
        proc.send_signal(signal.SIGCONT)
        msg = _message(ours.recv(64))
        assert bytes(msg.data) == bytes(codec.encode(ForceCommand(
            force=0.0, answers=5, counter=40 % 16), 0).data)
        ours.settimeout(0.2)
        with pytest.raises(TimeoutError):
            ours.recv(64)  # the two older frames were drained, not answered
        ours.settimeout(IO_TIMEOUT_S)


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_echo_refuses_an_unknown_shape(tmp_path):
    exe = tmp_path / "floor_echo"
    subprocess.run(["cc", "-O2", "-o", str(exe), str(floor.C_SOURCE)], check=True)
    table = tmp_path / "frames.bin"
    table.write_bytes(floor.echo_table(0))
    proc = subprocess.run([str(exe), "--table", str(table), "--fd", "0", "--shape", "fast"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and "--shape echo|controller" in proc.stderr


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_c_echo_refuses_a_short_table(tmp_path):
    exe = tmp_path / "floor_echo"
    subprocess.run(["cc", "-O2", "-o", str(exe), str(floor.C_SOURCE)], check=True)
    table = tmp_path / "frames.bin"
    table.write_bytes(floor.echo_table(0)[:-1])
    proc = subprocess.run([str(exe), "--table", str(table), "--fd", "0"], capture_output=True,
                          text=True, check=False)
    assert proc.returncode == 1
    assert "expected exactly 256 frames" in proc.stderr


def _gateway(rule: list[str], raw: bytes) -> can.Message:
    """What the kernel's can-gw does with *raw* under *rule* (net/can/gw.c: AND, then SET, then
    the CRC8 over data[from..to], profile 2 adding profile_data[data[1] & 0xF])."""
    opts = dict(zip(rule[::2], rule[1::2], strict=False))  # -e/-i are flags: skip them
    mods = [rule[i + 1] for i, a in enumerate(rule) if a == "-m"]
    can_id, length, data = CAN_FRAME.unpack(raw)
    d = bytearray(data)
    for m in mods:
        op, what, val = m.split(":")
        vid, _vdlc, vdata = val.split(".")
        vbytes = bytes.fromhex(vdata)
        if op == "AND" and what == "D":
            d = bytearray(x & y for x, y in zip(d, vbytes, strict=True))
        elif op == "SET" and what == "I":
            can_id = int(vid, 16)
        else:
            raise AssertionError(f"modification {m} not modelled")
    frm, to, res, init, xor, tab = rule[rule.index("-c") + 1].split(":")
    table = bytes.fromhex(tab)
    profile, pdata = rule[rule.index("-p") + 1].split(":")
    assert profile == "2" and len(bytes.fromhex(pdata)) == 16
    crc = int(init, 16)
    for i in range(int(frm), int(to) + 1):
        crc = table[crc ^ d[i]]
    crc = table[crc ^ bytes.fromhex(pdata)[d[1] & 0x0F]]
    d[int(res)] = crc ^ int(xor, 16)
    assert "-f" in opts and opts["-s"] == opts["-d"]
    return can.Message(arbitration_id=can_id, is_extended_id=False, dlc=length, data=bytes(d))


def test_gateway_rule_turns_encoder_frames_into_valid_force_commands():
    rule = floor.gateway_rule("vcan0", 0)
    assert rule[rule.index("-f") + 1] == f"{codec.frame_id(0, MsgType.ENCODER):03X}:C00007FF"
    assert bytes.fromhex(rule[rule.index("-c") + 1].split(":")[5]) == bytes(e2e.CRC8_TABLE)
    gate = RxValidator(0, [MsgType.FORCE_COMMAND])
    for k in range(40):
        msg = _gateway(rule, _encoder_frame(k % 16, position=-0.3 + 0.02 * k))
        assert codec.decode(msg) == ForceCommand(force=0.0, answers=0, safe=False, fault=False,
                                                 counter=k % 16)
        assert gate.check(msg) is not None, gate.last_detail


ENC, CMD = codec.frame_id(0, MsgType.ENCODER), codec.frame_id(0, MsgType.FORCE_COMMAND)


def _enc(t_ns: int, counter: int) -> tuple[int, int, bytes]:
    return t_ns, ENC, bytes([0, counter, 0, 0, 0, 0, 0, 0])


def _cmd(t_ns: int, answers: int, counter: int = 0) -> tuple[int, int, bytes]:
    return t_ns, CMD, bytes([0, (answers << 4) | counter, 0, 0, 0, 0, 0, 0])


def test_pairing_and_percentiles_on_a_synthetic_capture():
    # 100 ticks of 1 ms, answer k after k+1 us (1..100 us); tick 50 is never answered; a stale
    # repeat of answer 3 arrives after tick 60's answer; tick 99 is still in flight at the end.
    frames = []
    for k in range(101):
        t = 1_000_000 * k
        frames.append(_enc(t, k % 16))
        if k == 50 or k == 100:
            continue
        frames.append(_cmd(t + 1000 * (k + 1), k % 16))
        if k == 60:
            frames.append(_cmd(t + 500_000, 3))
    p = floor.pair(frames, ENC, CMD)
    want = [float(k + 1) for k in range(100) if k != 50]
    assert p.latency_us == want
    assert (p.unanswered, p.orphans, p.encoders, p.answers) == (1, 1, 101, 100)
    s = floor.summary(p.latency_us)
    # 99 values 1..100 without 51: linear interpolation at rank q/100 * 98
    assert s == {"p50": 50.0, "p99": 99.0, "p999": 99.9, "max": 100.0, "n": 99}
    assert floor.summary([]) == {"p50": None, "p99": None, "p999": None, "max": None, "n": 0}


def test_pairing_by_counter_for_the_gateway_and_window_limit():
    frames = [_enc(0, 4), _cmd(3_000, answers=0, counter=4)]
    p = floor.pair(frames, ENC, CMD, by="counter")
    assert p.latency_us == [3.0] and p.orphans == 0
    assert floor.pair(frames, ENC, CMD).orphans == 1  # by answers: names counter 0, none waiting
    # more than PAIR_WINDOW frames waiting: the oldest leave as unanswered, never pair late
    frames = [_enc(1000 * k, k) for k in range(floor.PAIR_WINDOW + 2)] + [_cmd(99_000, 0)]
    p = floor.pair(frames, ENC, CMD)
    assert p.latency_us == [] and p.unanswered == 2 and p.orphans == 1
    with pytest.raises(ValueError):
        floor.pair(frames, ENC, CMD, by="order")


def test_ratios():
    assert floor.ratio({"p50": 150.0}, {"p50": 25.0}, "p50") == 6.0
    assert floor.ratio({"p50": 150.0}, {"p50": None}, "p50") is None
    assert floor.ratio({}, {"p50": 25.0}, "p50") is None


def test_pool_pools_every_turn_that_ran_and_skips_failed_ones():
    phases = [{"responder": "controller", "round": 1},
              {"responder": "c", "round": 1},
              {"responder": "controller", "round": 2, "lost_ticks": True},
              {"responder": "c", "round": 2, "error": "no answer on the bus"}]
    samples = [[100.0, 120.0, 140.0], [20.0, 20.0, 20.0], [160.0], [999.0]]
    out = floor.pool(phases, samples)
    assert out["turns"] == 3
    assert out["pooled"]["c"] == {"p50": 20.0, "p99": 20.0, "p999": 20.0, "max": 20.0, "n": 3}
    # 100, 120, 140, 160: rank q/100 * 3
    assert out["pooled"]["controller"] == {"p50": 130.0, "p99": 159.4, "p999": 159.9,
                                           "max": 160.0, "n": 4}
    assert out["ratios"] == {"controller/c": {"p50": 6.5, "p99": 7.97}}


def test_the_controller_turn_runs_the_real_daemon():
    """The controller's command line starts otsm-controller itself (a module that is not the
    daemon's entry point would run nothing, and the turn would measure silence)."""
    args = floor._parser().parse_args([])
    run = floor.Run(args, Path("."), 0, None, Path("t"), None, {}, 1e-3)
    argv = floor._responder_argv(run, "controller")
    i = argv.index("-m")
    r = subprocess.run([sys.executable, "-m", argv[i + 1], "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "otsm-controller" in r.stdout, r.stdout + r.stderr
